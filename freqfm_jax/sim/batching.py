"""Batching envs: vmap on accelerators, a sequential lax.map on the CPU.

XLA:CPU runs MJX's vmapped solver and collision loops about 150x slower than a sequential
`lax.map` over the same envs (bench/RESULTS.md, "MJX batching on the CPU"); on a GPU vmap is the
fast path. The choice is made at trace time from the default backend; results are identical
either way.
"""
import jax


def map_envs(fn):
    """fn(*per_env_args) -> per-env outputs, lifted to a leading batch axis on every argument."""

    def mapped(*args):
        if jax.default_backend() == "cpu":
            return jax.lax.map(lambda a: fn(*a), args)
        return jax.vmap(fn)(*args)

    return mapped
