"""Shared test setup: CPU only, persistent compilation cache, float32 matmuls."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
# XLA:CPU's legacy LLVM emitters compile the MJX programs (thousands of small fusions) about 30%
# faster than its fusion emitters, with no slower rollouts (docs/decisions.md, Compilation);
# set before jax loads, and inherited by the train.py / eval.py subprocesses.
_FLAG = "--xla_cpu_use_fusion_emitters=false"
if _FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

import jax  # noqa: E402

_CACHE = os.environ.get("FREQFM_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(_CACHE))  # train.py subprocesses
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After each test module, drop JAX's in-memory compiled executables (the rollout programs
    die with the module's fixtures that own them): one long pytest process otherwise accumulates
    hundreds of XLA:CPU executables, and CI saw XLA abort late in such a run while compiling."""
    yield
    jax.clear_caches()
