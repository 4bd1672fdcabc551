"""JAX's persistent compilation cache, on by default for the entry points.

An evaluation's wall time is mostly compilation (bench/RESULTS.md), and the programs
depend on shapes and settings, not on weights: with the cache on, evaluating a second checkpoint,
resuming a run or rerunning a sweep reuses the compiled rollouts and train step.
"""
import os

DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "freqfm_jax", "xla")


def enable(directory=None):
    """Turns the cache on unless it is configured already (JAX_COMPILATION_CACHE_DIR or
    jax.config). directory: None -> DEFAULT_DIR; "" leaves it off. -> the directory in use or
    None."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    if directory == "":
        return None
    directory = os.path.abspath(directory or DEFAULT_DIR)
    jax.config.update("jax_compilation_cache_dir", directory)
    return directory
