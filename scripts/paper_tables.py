"""The paper's tables: every named variant trained on both backbones with the same seeds and
budget, each evaluated with its own guidance, and the comparisons written.

    python scripts/paper_tables.py --config configs/libero.py --out results [--help for the rest]

The command is freqfm_jax.paper (documented in freqfm_jax/paper/cli.py).
"""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:  # configs/*.py import `configs.libero`; the package is in ROOT too
    sys.path.insert(0, ROOT)

from freqfm_jax import paper  # noqa: E402

if __name__ == "__main__":
    try:
        paper.main()
    except paper.UsageError as e:
        sys.exit(f"scripts/paper_tables.py: error: {e}")
