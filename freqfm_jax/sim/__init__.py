"""MJX world: robot, controller, physics settings, objects, fixtures, scenes, tasks (the registry)
and what they compile into (layouts, goals), env; the scripted experts and the batched episode
program that demonstrations and evaluation share."""
import contextlib
import importlib
import io
import os
import sys

# MuJoCo picks its GL backend when it is first imported, from MUJOCO_GL: EGL renders headless
# (sim/viewer.py); a missing EGL only fails a render, not the import.
os.environ.setdefault("MUJOCO_GL", "egl")

# MJX prints (not logs) these two lines on import when its optional Warp backend (warp-lang) is
# absent; this project runs MJX's JAX implementation only, so they are noise on every run. Import
# it once here, before any module of this package, and pass anything else it prints through.
_WARP_ABSENT = ("Failed to import warp:", "Failed to import mujoco_warp:")
with contextlib.redirect_stdout(io.StringIO()) as _printed:
    importlib.import_module("mujoco.mjx")
sys.stdout.writelines(line for line in _printed.getvalue().splitlines(keepends=True)
                      if not line.startswith(_WARP_ABSENT))
del _printed
