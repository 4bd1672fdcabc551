"""Batching envs: vmap on accelerators, a sequential lax.map on the CPU.

XLA:CPU runs MJX's vmapped solver and collision loops pathologically slowly: on the 2-core CPU
machine one vmapped `mjx.step` of the bare arm took 137 ms for 4 envs and 646 ms for 16, while
`lax.map` over the same 16 envs took 4.3 ms (2026-12-13). On a GPU vmap is the fast path. The
choice is made at trace time from the default backend; results are identical either way.
"""
import jax


def map_envs(fn):
    """fn(*per_env_args) -> per-env outputs, lifted to a leading batch axis on every argument."""

    def mapped(*args):
        if jax.default_backend() == "cpu":
            return jax.lax.map(lambda a: fn(*a), args)
        return jax.vmap(fn)(*args)

    return mapped
