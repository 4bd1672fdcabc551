"""What produced a result: the package versions that change its numbers, the device, the code's
git commit and the date. Every results.json the project writes carries `record()`.

The simulator's contacts and the scripted experts' success rates move with mujoco / mujoco-mjx
and XLA, so a figure is only comparable to one measured on the same versions and device.
"""
import datetime
import importlib.metadata
import os
import platform
import subprocess

# Distribution names (as pip spells them) whose versions a result depends on.
PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx", "numpy",
            "tensorflow-datasets")

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def versions() -> dict:
    """{distribution: installed version, or None where it is not installed; "python": version}."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = platform.python_version()
    return out


def device() -> dict:
    """{"kind": first device's kind (e.g. "NVIDIA H100 80GB HBM3", "cpu"), "backend", "count"}."""
    import jax

    first = jax.devices()[0]
    return {"kind": getattr(first, "device_kind", first.platform), "backend": jax.default_backend(),
            "count": jax.device_count()}


def _git(*args):
    result = subprocess.run(["git", "-C", _REPO, *args], capture_output=True, text=True, timeout=10)
    return result.stdout.strip() if result.returncode == 0 else None


def git_commit():
    """The HEAD commit of the checkout this package runs from, or None (an installed copy, no
    git, or a copy of the tree without .git)."""
    try:
        # Only this package's own checkout: an installed copy may sit inside another repository.
        if _git("rev-parse", "--show-toplevel") != _REPO:
            return None
        return _git("rev-parse", "HEAD")
    except (OSError, subprocess.SubprocessError):
        return None


def record() -> dict:
    """{"versions": versions(), "device": device(), "git_commit": str or None, "git_dirty": True
    when tracked files differ from that commit (None without one), "date": UTC ISO 8601}."""
    commit = git_commit()
    dirty = None if commit is None else _git("status", "--porcelain", "--untracked-files=no") != ""
    return {"versions": versions(), "device": device(), "git_commit": commit, "git_dirty": dirty,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def describe(rec=None) -> str:
    """One line for a printed table: "jax 0.10.2, jaxlib 0.10.2, mujoco 4.0.1, mujoco-mjx
    3.17.0; 1x cpu (cpu); commit 1a2b3c4"."""
    rec = rec or record()
    v, d = rec["versions"], rec["device"]
    commit = "no commit"
    if rec["git_commit"]:
        changes = " + local changes" if rec["git_dirty"] else ""
        commit = f"commit {rec['git_commit'][:7]}{changes}"
    return (f"jax {v['jax']}, jaxlib {v['jaxlib']}, mujoco {v['mujoco']}, "
            f"mujoco-mjx {v['mujoco-mjx']}; {d['count']}x {d['kind']} ({d['backend']}); {commit}")
