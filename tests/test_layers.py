"""The layering as a test: pyproject.toml's import-linter contract holds and catches a breach."""
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def lint_imports(root):
    """Runs lint-imports on the freqfm_jax package under `root` -> (exit code, output)."""
    exe = os.path.join(os.path.dirname(sys.executable), "lint-imports")
    exe = exe if os.path.exists(exe) else shutil.which("lint-imports")
    if exe is None:
        pytest.fail("lint-imports not found: install the test extra (pip install -e '.[test]')")
    # PYTHONPATH first: the package under `root` is analysed, not an installed copy.
    path = [str(root)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(path))
    proc = subprocess.run([exe, "--no-cache"], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)
    return proc.returncode, proc.stdout + proc.stderr


def test_the_package_keeps_its_layers():
    code, out = lint_imports(ROOT)
    assert code == 0 and "0 broken" in out, out


@pytest.mark.parametrize("module, line, broken", [
    # A function-level import counts: a lowest-layer module reaching up to training.
    ("dct.py", "\n\ndef _upward():\n    from freqfm_jax.train import loop  # noqa: F401\n",
     "freqfm_jax.dct is not allowed to import freqfm_jax.train"),
    # Siblings of one layer are independent.
    ("data/__init__.py", "\nfrom freqfm_jax.evaluation import metrics  # noqa: F401,E402\n",
     "freqfm_jax.data is not allowed to import freqfm_jax.evaluation"),
])
def test_an_upward_import_breaks_the_contract(tmp_path, module, line, broken):
    shutil.copytree(os.path.join(ROOT, "freqfm_jax"), tmp_path / "freqfm_jax",
                    ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(os.path.join(ROOT, "pyproject.toml"), tmp_path)
    with open(tmp_path / "freqfm_jax" / module, "a") as f:
        f.write(line)
    code, out = lint_imports(tmp_path)
    assert code != 0 and broken in out, out
