"""The run's claim on its workdir: an exclusive lock for the run's life, and strict resume.

Lock. `WorkdirLock` holds fcntl.flock on workdir/.lock while the run lives, so a second run on
the same workdir fails at once, naming the holder (the file holds its pid, host, start time and
command as JSON). The kernel releases a flock when its process dies, however it dies, so a lock
file left by a killed run never blocks; the file itself is never deleted (unlinking a lock file
races with a process that has it open). flock is per host: a workdir on a network file system
shared by several hosts may not be protected.

Strict resume. A resumed run must be the run that was interrupted: `check_resume` compares the
config recorded with the checkpoint against the given one and refuses any difference outside
RESUMABLE, listing each as "field: recorded vs given"; the dataset's statistics must equal the
recorded ones too. The recorded workdir/assets/config.json (the first config) is never rewritten,
only restored from the checkpoint when missing or unreadable, and must agree with the
checkpoint's; each resume that changes an allowed field appends what changed to
workdir/assets/resumes.jsonl.
"""
import datetime
import fcntl
import json
import os
import socket
import sys
import warnings

from freqfm_jax import files


class RunError(RuntimeError):
    """A run that cannot safely go on; the message names what is wrong and the remedy (train.py
    prints it without a traceback)."""


class WorkdirBusy(RunError):
    """Another live process holds the workdir's lock."""


class ResumeRefused(RunError, ValueError):
    """A resume whose config or data differs from the recorded run's (a config error)."""


LOCK_FILE = ".lock"
RESUMES_FILE = "resumes.jsonl"  # under workdir/assets

# Fields a resume may change, because none of them changes a number of the training run:
RESUMABLE = (
    "resume",
    "train.steps",  # extends (or shortens) the run; the cosine schedule then decays to the new
    #                 length from the restored step on, so later steps follow the new schedule
    "train.log_every", "train.ckpt_every", "train.keep_checkpoints",  # what is written, when
    "train.steps_per_call",  # the same updates in the same order, fewer or more per call
    "train.export",  # whether the bundle is written at the end
    "train.workdir",  # the directory may have moved
    "train.devices", "train.mesh_data", "train.mesh_fsdp",  # the loss is the same on any mesh
    #                                                         (up to floating-point reduction order)
    "data.dir",  # the dataset may have moved; its statistics must equal the recorded ones
    "data.generate_if_missing",  # read only when the dataset is absent
    "model.init_from",  # read only by a new run: a resume restores its own weights
    "eval",  # evaluation only: never changes the trained weights
    "sampling",  # inference defaults only; the exported bundle carries the given values
)


def _flatten(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def is_resumable(field: str) -> bool:
    return any(field == f or field.startswith(f + ".") for f in RESUMABLE)


def config_differences(recorded: dict, given: dict) -> dict:
    """{field: (recorded, given)} for every leaf field whose values differ (absent: None)."""
    a, b = _flatten(recorded), _flatten(given)
    return {f: (a.get(f), b.get(f)) for f in sorted(set(a) | set(b)) if a.get(f) != b.get(f)}


def check_resume(recorded: dict, given: dict, where: str, restored_step: int) -> dict:
    """Raises ResumeRefused listing every difference outside RESUMABLE; -> the allowed ones."""
    diffs = config_differences(recorded, given)
    refused = {f: d for f, d in diffs.items() if not is_resumable(f)}
    if refused:
        listed = "; ".join(f"{f}: recorded {a!r} vs given {b!r}" for f, (a, b) in refused.items())
        raise ResumeRefused(
            f"cannot resume {where}: the config differs from the recorded run's in fields that "
            f"change the run: {listed}. Resume with the recorded values (assets/config.json), "
            "or start a new run in another train.workdir")
    steps = given["train"]["steps"]
    if steps < restored_step:
        raise ResumeRefused(
            f"cannot resume {where}: train.steps={steps} is below the restored checkpoint's "
            f"step {restored_step}; pass train.steps >= {restored_step}")
    return {f: d for f, d in diffs.items() if f != "resume"}


def record_resume(workdir: str, step: int, changed: dict) -> None:
    """Appends the allowed changes of this resume to assets/resumes.jsonl (none: nothing)."""
    if not changed:
        return
    record = {"step": int(step), "time": _now(),
              "changed": {f: {"recorded": a, "given": b} for f, (a, b) in changed.items()}}
    with open(os.path.join(workdir, "assets", RESUMES_FILE), "a") as f:
        f.write(json.dumps(record) + "\n")


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def write_json(path, value) -> None:
    """Atomic: a reader (or a kill) never sees half a file."""
    files.write_atomic(path, json.dumps(value, indent=2))


def check_recorded_config(path, recorded: dict) -> None:
    """assets/config.json, the run's first config, must agree with the checkpoint's on every
    field that changes the run; a missing or unreadable one is rewritten from the checkpoint."""
    try:
        with open(path) as f:
            on_disk = json.load(f)
    except (OSError, ValueError) as e:
        warnings.warn(f"{path} is missing or damaged ({type(e).__name__}); rewriting it from "
                      "the restored checkpoint's config", RuntimeWarning, stacklevel=4)
        write_json(path, recorded)
        return
    diffs = {f: d for f, d in config_differences(on_disk, recorded).items()
             if not is_resumable(f)}
    if diffs:
        listed = "; ".join(f"{f}: file {a!r} vs checkpoint {b!r}" for f, (a, b) in diffs.items())
        raise ResumeRefused(
            f"{path} disagrees with the restored checkpoint's config: {listed}. Restore the "
            "file, or delete it to have it rewritten from the checkpoint")


# Locks this process holds: {realpath: [file, depth]}. Reentrant, so experiment.run can hold the
# lock across training and the final evaluation while loop.train takes it too (a second flock on
# a new file description would block on our own lock).
_HELD = {}


class WorkdirLock:
    """`with WorkdirLock(workdir):` the workdir is this process's until the block exits."""

    def __init__(self, workdir: str):
        self.workdir = os.path.abspath(os.fspath(workdir))
        self.path = os.path.join(self.workdir, LOCK_FILE)

    def __enter__(self):
        os.makedirs(self.workdir, exist_ok=True)
        key = os.path.realpath(self.path)
        if key in _HELD:
            _HELD[key][1] += 1
            return self
        try:
            f = open(self.path, "a+")
        except OSError as e:  # e.g. a directory in its place, or a read-only workdir
            raise RunError(f"cannot take the workdir lock {self.path} ({e.strerror}); remove "
                           "whatever is in its place, or choose another train.workdir") from None
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = _describe(f.read())
            f.close()
            raise WorkdirBusy(
                f"train.workdir {self.workdir} is in use by {holder} (lock: {self.path}); wait "
                "for that run to finish or stop it, or choose another train.workdir") from None
        f.seek(0)
        f.truncate()
        json.dump({"pid": os.getpid(), "host": socket.gethostname(), "start": _now(),
                   "command": " ".join(sys.argv)}, f)
        f.flush()
        _HELD[key] = [f, 1]
        return self

    def __exit__(self, *exc):
        key = os.path.realpath(self.path)
        held = _HELD[key]
        held[1] -= 1
        if held[1] == 0:
            del _HELD[key]
            fcntl.flock(held[0], fcntl.LOCK_UN)
            held[0].close()
        return False


def _describe(text: str) -> str:
    try:
        h = json.loads(text)
        return f"pid {h['pid']} on {h['host']} (started {h['start']}: {h['command']})"
    except (ValueError, KeyError, TypeError):  # a holder that has not written its record yet
        return "another process (its lock file names no holder)"
