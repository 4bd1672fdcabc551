"""Shared test setup: CPU only, persistent compilation cache, float32 matmuls."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

_CACHE = os.environ.get("FREQFM_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(_CACHE))  # train.py subprocesses
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After each test module, drop its compiled executables (JAX's in-memory caches and the
    rollout / expert program caches): one long pytest process otherwise accumulates hundreds of
    XLA:CPU executables, and CI saw XLA abort late in the session while compiling."""
    yield
    from freqfm_jax.evaluation import rollout
    from freqfm_jax.sim import experts

    for cache in (rollout._RESETS, rollout._PROGRAMS, rollout._COMPILED, experts._ROLLOUTS):
        cache.clear()
    jax.clear_caches()
