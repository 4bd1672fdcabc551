"""Dependencies: pins that cannot drift from constraints.txt, the provenance record every
results.json carries, and a quiet console (no MJX warp-absent lines, no TFDS temporary paths)."""
import datetime
import importlib.metadata
import json
import os
import re
import subprocess
import sys
import types
import tomllib

import jax
import mujoco
import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from freqfm_jax import provenance
from freqfm_jax.data import builder, synthetic
from freqfm_jax.evaluation import report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _requirements():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)["project"]
    extras = project["optional-dependencies"]
    return [Requirement(r) for r in project["dependencies"] + extras["test"]
            + extras["real-data"]]


def _constraints():
    pins = {}
    with open(os.path.join(ROOT, "constraints.txt")) as f:
        for line in f:
            line = line.split("#", 1)[0].strip()
            if line:
                name, sep, version = line.partition("==")
                assert sep and version, f"constraints.txt: {line!r} is not NAME==VERSION"
                pins[canonicalize_name(name)] = version
    return pins


def test_pyproject_pins_agree_with_constraints():
    pins = _constraints()
    for req in _requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} (pyproject.toml) is missing from constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"constraints.txt pins {req.name}=={pins[name]}, outside pyproject's {req.specifier}")
    exact = {canonicalize_name(r.name): str(r.specifier) for r in _requirements()}
    for name in ("mujoco", "mujoco-mjx", "jax", "jaxlib"):  # the versions the results depend on
        assert exact[name] == f"=={pins[name]}", f"{name}: pyproject.toml pins {exact[name]!r}"
    assert "import-linter" in pins  # CI runs lint-imports from the same install
    assert "freqfm-jax" not in pins  # the package itself is installed editable, not pinned


def test_record_names_the_real_versions_device_and_commit(monkeypatch):
    made = datetime.datetime(2026, 12, 24, 9, 30, 15, 123456, tzinfo=datetime.timezone.utc)

    class Clock(datetime.datetime):  # the moment record() is made, fixed
        @classmethod
        def now(cls, tz=None):
            return made.astimezone(tz)
    monkeypatch.setattr(provenance, "datetime", types.SimpleNamespace(
        datetime=Clock, timezone=datetime.timezone))
    rec = provenance.record()
    assert set(rec) == {"versions", "device", "git_commit", "git_dirty", "date"}
    v = rec["versions"]
    assert set(v) == set(provenance.PACKAGES) | {"python"}
    assert v["jax"] == jax.__version__ and v["mujoco"] == mujoco.__version__
    assert v["mujoco-mjx"] == importlib.metadata.version("mujoco-mjx")
    assert v["python"] == ".".join(map(str, sys.version_info[:3]))
    assert all(re.fullmatch(r"\d+(\.\d+)+\S*", x) for x in v.values()), v  # every one installed
    assert rec["device"] == {"kind": jax.devices()[0].device_kind,
                             "backend": jax.default_backend(), "count": jax.device_count()}
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a checkout: the record names its commit
        assert rec["git_commit"] == head.stdout.strip() and isinstance(rec["git_dirty"], bool)
    else:
        assert rec["git_commit"] is None and rec["git_dirty"] is None
    assert rec["date"] == "2026-12-24T09:30:15+00:00"  # UTC, ISO 8601 to the second
    line = provenance.describe(rec)
    assert f"mujoco {v['mujoco']}" in line and f"mujoco-mjx {v['mujoco-mjx']}" in line
    assert rec["device"]["kind"] in line


def _result():
    row = {"episodes": 2, "successes": 1, "success_rate": 0.5, "ci95": [0.09, 0.91],
           "mean_jerk": 3.0, "mean_length": 12.0}
    summary = {"tasks": [{"task_id": 0, "suite": "spatial", "instruction": "pick it", **row}],
               "suites": {"spatial": row}, "overall": row}
    return {"summary": summary, "settings": {"split": "test"}}


def test_results_json_carries_the_provenance(tmp_path):
    paths = report.write(str(tmp_path), _result())
    with open(paths["json"]) as f:
        saved = json.load(f)
    assert saved["summary"]["overall"]["successes"] == 1
    assert saved["provenance"]["versions"] == provenance.versions()
    assert saved["provenance"]["device"] == provenance.device()
    # A record the caller took (when its run began) is the one written.
    taken = {**provenance.record(), "date": "2000-01-01T00:00:00+00:00"}
    paths = report.write(str(tmp_path), {**_result(), "provenance": taken}, name="again")
    with open(paths["json"]) as f:
        assert json.load(f)["provenance"]["date"] == taken["date"]


def test_importing_the_simulator_prints_nothing():
    out = subprocess.run([sys.executable, "-c", "import freqfm_jax.sim.env"], cwd=ROOT,
                         capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr
    assert "warp" not in out.stdout + out.stderr


def test_writing_a_dataset_prints_no_temporary_path(tmp_path, capfd):
    import tensorflow_datasets as tfds

    path = builder.write_dataset(synthetic.synthetic_episodes(2, min_len=5, max_len=8),
                                 str(tmp_path))
    printed = "".join(capfd.readouterr())
    assert os.path.isdir(path)
    assert "-writing-" not in printed and "Downloading and preparing" not in printed, printed
    assert tfds.core.utils.tqdm_utils._active  # TFDS's progress bars are back on afterwards
