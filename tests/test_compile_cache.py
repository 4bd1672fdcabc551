"""The entry points' persistent compilation cache: on by default, an existing setting wins."""
import os
import subprocess
import sys

import jax

from freqfm_jax import compile_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_an_existing_setting_wins():
    current = jax.config.jax_compilation_cache_dir  # set by conftest.py
    assert current and compile_cache.enable("/elsewhere") == current
    assert jax.config.jax_compilation_cache_dir == current


def _fresh(arg):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    code = ("import jax; from freqfm_jax import compile_cache as c; "
            f"print(c.enable({arg!r}), jax.config.jax_compilation_cache_dir)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                         text=True, check=True, timeout=120)
    return out.stdout.split()


def test_unset_cache_is_turned_on_or_left_off(tmp_path):
    d = str(tmp_path / "xla")
    assert _fresh(d) == [d, d]
    assert _fresh("") == ["None", "None"]
    assert _fresh(None) == [compile_cache.DEFAULT_DIR] * 2
