"""The paper's tables from this repository: `python scripts/paper_tables.py` (or
`python -m freqfm_jax.paper`), documented in cli.py.

    plan     the runs of a command line, every setting checked before anything trains
    runner   each run's training and evaluations: resumed, reused or skipped when done
    tables   the tables' numbers from the finished runs
    render   markdown, the sweep figure and results.json
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (as eval.py)

from freqfm_jax.paper.cli import main  # noqa: E402
from freqfm_jax.paper.plan import UsageError  # noqa: E402

__all__ = ["main", "UsageError"]
