"""python -m freqfm_jax.paper: the same command as scripts/paper_tables.py."""
import sys

from freqfm_jax import paper

try:
    paper.main()
except paper.UsageError as e:
    sys.exit(f"python -m freqfm_jax.paper: error: {e}")
