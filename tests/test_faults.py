"""Fault injection: kills at random points, damaged files, a second run, a diverging run.

Every case is held to one uninterrupted reference run (a module fixture): a killed and resumed
run must log the same values and export bit-identical parameters; a damaged file must give a
correct fallback or a message naming the file and the remedy.
"""
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from configs import debug
from freqfm_jax import bundle
from freqfm_jax.train import checkpoint as ckpt_lib
from freqfm_jax.train import logging as log_lib
from freqfm_jax.train import loop
from freqfm_jax.train import workdir as workdir_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS, LOG_EVERY, CKPT_EVERY = 40, 5, 10  # checkpoints 10..40, the last two kept
ENV = dict(os.environ, JAX_PLATFORMS="cpu")


def config(data_dir, workdir, resume=False):
    cfg = debug.get_config("freqfm")
    cfg.data.dir, cfg.train.workdir, cfg.resume = data_dir, workdir, resume
    cfg.train.steps, cfg.train.log_every, cfg.train.ckpt_every = STEPS, LOG_EVERY, CKPT_EVERY
    return cfg


def command(cfg, *extra):
    return [sys.executable, "train.py", "--config", "configs/debug.py",
            f"--config.data.dir={cfg.data.dir}", f"--config.train.workdir={cfg.train.workdir}",
            f"--config.train.steps={STEPS}", f"--config.train.log_every={LOG_EVERY}",
            f"--config.train.ckpt_every={CKPT_EVERY}", *extra]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp("faults"))
    cfg = config(os.path.join(tmp, "data"), os.path.join(tmp, "reference"))
    loop.train(cfg)
    return cfg


def copy_run(reference, tmp_path, name="run"):
    """A copy of the finished reference workdir, to damage; -> its resume config."""
    workdir = str(tmp_path / name)
    shutil.copytree(reference.train.workdir, workdir)
    shutil.rmtree(os.path.join(workdir, "export"))
    return config(reference.data.dir, workdir, resume=True)


def without_timing(records):
    return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in records]


def assert_same_run(cfg, reference):
    """The same logged values and bit-identical exported parameters as the reference."""
    assert without_timing(log_lib.read_metrics(cfg.train.workdir)) == without_timing(
        log_lib.read_metrics(reference.train.workdir))
    got, want = (ocp.StandardCheckpointer().restore(
        os.path.join(c.train.workdir, "export", bundle.PARAMS_DIR)) for c in (cfg, reference))
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not [n for n in os.listdir(cfg.train.workdir) if n.startswith(".bundle-")]
    checkpoints = os.listdir(os.path.join(cfg.train.workdir, "checkpoints"))
    assert all(n.isdigit() for n in checkpoints), checkpoints  # no temp dir of a killed save


# --- kills -----------------------------------------------------------------------------------

def kill_point(workdir, kind, n):
    """True once the run reached the point to kill it at."""
    if kind == "metrics":  # mid-step: n records logged
        path = os.path.join(workdir, "metrics.jsonl")
        return os.path.exists(path) and open(path).read().count("\n") >= n
    if kind == "save":  # mid-save: Orbax's temp dir of checkpoint step n (or, missed, step n)
        directory = os.path.join(workdir, "checkpoints")
        return os.path.isdir(directory) and any(
            name == str(n) or name.startswith(f"{n}.") for name in os.listdir(directory))
    # mid-export: the bundle's temp dir exists
    return os.path.isdir(workdir) and any(n.startswith(".bundle-") for n in os.listdir(workdir))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kill_at_a_random_point_then_resume_is_the_same_run(reference, tmp_path, seed):
    rng = random.Random(seed)
    kind = ("metrics", "save", "export")[seed % 3]
    n = {"metrics": rng.randint(2, STEPS // LOG_EVERY - 1),
         "save": rng.choice(range(2 * CKPT_EVERY, STEPS, CKPT_EVERY)), "export": None}[kind]
    cfg = config(reference.data.dir, str(tmp_path / "killed"))
    proc = subprocess.Popen(command(cfg), cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    while not kill_point(cfg.train.workdir, kind, n):  # the run ends by itself if it never comes
        assert proc.poll() is None, f"ended before the kill point: {proc.stderr.read()[-2000:]}"
        time.sleep(0.001)
    time.sleep(rng.uniform(0.0, 0.05) if kind != "export" else 0.0)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL  # killed, not finished
    resume = ckpt_lib.has_checkpoint(cfg.train.workdir)  # a kill before the first one: afresh
    resumed = subprocess.run(command(cfg, f"--config.resume={resume}"), cwd=ROOT, env=ENV,
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert_same_run(cfg, reference)


# --- damaged checkpoints ---------------------------------------------------------------------

def truncate(path):
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)


def largest_array_file(step_dir):
    files = [os.path.join(root, name) for root, _, names in os.walk(os.path.join(step_dir, "state"))
             for name in names if os.sep + "d" + os.sep in os.path.join(root, name) + os.sep]
    return max(files, key=os.path.getsize)


@pytest.mark.parametrize("damage", ["truncated array file", "emptied state metadata",
                                    "emptied config json"])
def test_damaged_latest_checkpoint_falls_back_to_the_newest_intact(reference, tmp_path,
                                                                    damage):
    cfg = copy_run(reference, tmp_path)
    latest = os.path.join(cfg.train.workdir, "checkpoints", str(STEPS))
    if damage == "truncated array file":
        truncate(largest_array_file(latest))
        named = r"does not read back|OUT_OF_RANGE|DATA_LOSS"
    else:
        rel = "state/_METADATA" if damage == "emptied state metadata" else "config/metadata"
        open(os.path.join(latest, rel), "w").close()
        named = f"{rel} is empty"
    with pytest.warns(RuntimeWarning, match=rf"checkpoint step {STEPS} is damaged \(.*"
                      rf"({named}).*resuming from the newest intact checkpoint, step "
                      rf"{STEPS - CKPT_EVERY}"):
        loop.train(cfg)
    assert_same_run(cfg, reference)  # retrained from the step before: the same numbers
    aside = os.listdir(os.path.join(cfg.train.workdir, ckpt_lib.DAMAGED_DIR))
    assert [n.split("-")[0] for n in aside] == [str(STEPS)]


def test_no_intact_checkpoint_names_each_file_and_the_remedy(reference, tmp_path):
    cfg = copy_run(reference, tmp_path)
    checkpoints = os.path.join(cfg.train.workdir, "checkpoints")
    for step in os.listdir(checkpoints):
        open(os.path.join(checkpoints, step, "state", "_METADATA"), "w").close()
    with pytest.raises(ckpt_lib.NoIntactCheckpoint,
                       match=rf"step {STEPS}: .*/{STEPS}/state/_METADATA is empty; step "
                       rf"{STEPS - CKPT_EVERY}: .*is empty\).*start a new run"):
        loop.train(cfg)
    assert sorted(os.listdir(checkpoints)) == [str(STEPS - CKPT_EVERY), str(STEPS)]  # kept


# --- metrics.jsonl ---------------------------------------------------------------------------

def test_torn_metrics_tail_is_repaired_on_resume(reference, tmp_path):
    """Killed while writing the last record, before that step's checkpoint: the resumed file
    holds no torn line and reads as the uninterrupted run."""
    cfg = copy_run(reference, tmp_path)
    shutil.rmtree(os.path.join(cfg.train.workdir, "checkpoints", str(STEPS)))
    path = os.path.join(cfg.train.workdir, "metrics.jsonl")
    text = open(path).read()
    last = text.rstrip("\n").rfind("\n") + 1
    with open(path, "w") as f:
        f.write(text[:last + (len(text) - last) // 2])  # half the last record, no newline
    with pytest.warns(RuntimeWarning, match="torn last line"):
        assert [r["step"] for r in log_lib.read_metrics(cfg.train.workdir)][-1] == STEPS - 5
    with pytest.warns(RuntimeWarning, match="torn last line"):  # dropped on resume
        loop.train(cfg)
    assert_same_run(cfg, reference)
    assert open(path).read().endswith("}\n")


def test_a_bad_line_before_the_last_is_an_error(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 5}\n{"st\n{"step": 10}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl, line 2: not a JSON record"):
        log_lib.read_metrics(str(tmp_path))


def test_non_finite_metrics_are_strict_json_and_read_back(tmp_path):
    logger = log_lib.MetricsLogger(str(tmp_path))
    logger.log(5, {"loss": float("nan"), "grad_norm": np.float32(np.inf),
                   "per_freq_loss": np.array([1.0, -np.inf], np.float32)})
    logger.close()
    text = (tmp_path / "metrics.jsonl").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c}")) == {
        "step": 5, "loss": "nan", "grad_norm": "inf", "per_freq_loss": [1.0, "-inf"]}
    (record,) = log_lib.read_metrics(str(tmp_path))
    assert np.isnan(record["loss"]) and record["grad_norm"] == np.inf
    assert record["per_freq_loss"] == [1.0, -np.inf]


# --- the recorded config ---------------------------------------------------------------------

def test_resume_refuses_changes_that_alter_the_run_and_lists_them(reference, tmp_path):
    cfg = copy_run(reference, tmp_path)
    recorded = open(os.path.join(cfg.train.workdir, "assets", "config.json")).read()
    cfg.seed, cfg.data.batch_size, cfg.optim.lr = 1, 16, 1e-4
    with pytest.raises(workdir_lib.ResumeRefused,
                       match=r"data.batch_size: recorded 32 vs given 16; optim.lr: recorded "
                       r"0.001 vs given 0.0001; seed: recorded 0 vs given 1\. Resume with"):
        loop.train(cfg)
    assert open(os.path.join(cfg.train.workdir, "assets", "config.json")).read() == recorded


def test_resume_allows_the_documented_fields_and_keeps_the_recorded_config(reference,
                                                                            tmp_path):
    cfg = copy_run(reference, tmp_path)
    assets = os.path.join(cfg.train.workdir, "assets")
    recorded = open(os.path.join(assets, "config.json")).read()
    moved = str(tmp_path / "moved_data")  # the dataset moved: the same statistics
    shutil.copytree(reference.data.dir, moved)
    cfg.data.dir, cfg.train.steps, cfg.train.log_every = moved, STEPS + 10, 10
    cfg.train.steps_per_call = LOG_EVERY
    cfg.eval.episodes_per_task, cfg.sampling.num_steps = 3, 4
    loop.train(cfg)
    assert log_lib.read_metrics(cfg.train.workdir)[-1]["step"] == STEPS + 10
    assert open(os.path.join(assets, "config.json")).read() == recorded
    with open(os.path.join(assets, "resumes.jsonl")) as f:
        (record,) = [json.loads(line) for line in f]
    assert record["step"] == STEPS and sorted(record["changed"]) == [
        "data.dir", "eval.episodes_per_task", "sampling.num_steps", "train.log_every",
        "train.steps", "train.steps_per_call", "train.workdir"]
    assert record["changed"]["train.steps"] == {"recorded": STEPS, "given": STEPS + 10}
    cfg.train.steps = STEPS  # below the checkpoint it would resume from
    with pytest.raises(workdir_lib.ResumeRefused, match=rf"train.steps={STEPS} is below"):
        loop.train(cfg)


def test_resume_refuses_another_dataset_under_the_same_fields(reference, tmp_path):
    from freqfm_jax import data as data_lib

    cfg = copy_run(reference, tmp_path)
    cfg.data.dir = str(tmp_path / "other_data")
    data_lib.write_dataset(data_lib.synthetic_episodes(16, seed=7), cfg.data.dir, cfg.data.name)
    with pytest.raises(workdir_lib.ResumeRefused, match=r"is not the recorded run's \(its "
                       r"statistics differ in .*action"):
        loop.train(cfg)


def test_resume_needs_a_run_to_resume(tmp_path, reference):
    missing = config(reference.data.dir, str(tmp_path / "mistyped"), resume=True)
    with pytest.raises(workdir_lib.ResumeRefused, match=r"mistyped does not exist, so there "
                       r"is no run to resume.*resume=False"):
        loop.train(missing)
    assert not os.path.exists(missing.train.workdir)
    (tmp_path / "empty").mkdir()
    empty = config(reference.data.dir, str(tmp_path / "empty"), resume=True)
    with pytest.raises(workdir_lib.ResumeRefused, match="holds no checkpoint"):
        loop.train(empty)


@pytest.mark.parametrize("damage", ["emptied", "tampered"])
def test_damaged_recorded_config(reference, tmp_path, damage):
    cfg = copy_run(reference, tmp_path)
    path = os.path.join(cfg.train.workdir, "assets", "config.json")
    original = json.load(open(path))
    if damage == "emptied":  # rewritten from the checkpoint, with a warning
        open(path, "w").close()
        with pytest.warns(RuntimeWarning, match=r"config.json is missing or damaged"):
            loop.train(cfg)
        assert json.load(open(path)) == original  # the checkpoint recorded the same config
    else:
        json.dump({**original, "seed": 3}, open(path, "w"))
        with pytest.raises(workdir_lib.ResumeRefused, match=r"config.json disagrees with the "
                           r"restored checkpoint's config: seed: file 3 vs checkpoint 0"):
            loop.train(cfg)


# --- the lock --------------------------------------------------------------------------------

HOLD = ("import sys, time; sys.path.insert(0, {root!r}); "
        "from freqfm_jax.train.workdir import WorkdirLock\n"
        "with WorkdirLock({workdir!r}):\n    print('held', flush=True); time.sleep(600)")


def hold_lock(workdir):
    """A second process holding the workdir's lock (the caller kills it)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD.format(root=ROOT, workdir=workdir)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_on_a_locked_workdir_fails_at_once(reference, tmp_path):
    cfg = copy_run(reference, tmp_path)
    holder = hold_lock(cfg.train.workdir)
    try:
        with pytest.raises(workdir_lib.WorkdirBusy,
                           match=rf"in use by pid {holder.pid} on {socket.gethostname()}"):
            loop.train(cfg)
    finally:
        holder.kill()
        holder.wait()
    # The killed holder's lock file stays behind; the kernel released its flock.
    assert json.load(open(os.path.join(cfg.train.workdir, ".lock")))["pid"] == holder.pid
    loop.train(cfg)
    assert_same_run(cfg, reference)


@pytest.mark.slow
def test_train_py_on_a_locked_workdir_names_the_holder(reference, tmp_path):
    cfg = config(reference.data.dir, str(tmp_path / "busy"))
    with workdir_lib.WorkdirLock(cfg.train.workdir):
        proc = subprocess.run(command(cfg), cwd=ROOT, env=ENV, capture_output=True, text=True,
                              timeout=300)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith(
        f"FATAL train.workdir {cfg.train.workdir} is in use by pid {os.getpid()} on "
        f"{socket.gethostname()}")
    assert "Traceback" not in proc.stderr
    assert sorted(os.listdir(cfg.train.workdir)) == [".lock"]  # nothing else was written


def test_a_directory_in_place_of_the_lock_file_is_named(tmp_path):
    (tmp_path / ".lock").mkdir()
    with pytest.raises(workdir_lib.RunError, match=r"cannot take the workdir lock .*\.lock \(Is "
                       r"a directory\); remove whatever is in its place"):
        with workdir_lib.WorkdirLock(str(tmp_path)):
            pass


def test_a_garbage_lock_file_of_no_live_holder_does_not_block(reference, tmp_path):
    cfg = copy_run(reference, tmp_path)
    with open(os.path.join(cfg.train.workdir, ".lock"), "w") as f:
        f.write("\x00garbage{")
    loop.train(cfg)
    holder = json.load(open(os.path.join(cfg.train.workdir, ".lock")))
    assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()


# --- non-finite values -----------------------------------------------------------------------

def diverging(tmp_path, reference, lr):
    cfg = config(reference.data.dir, str(tmp_path / "diverged"))
    cfg.optim.lr, cfg.optim.warmup_steps = lr, 2
    cfg.train.steps, cfg.train.steps_per_call = 8, 1
    cfg.train.log_every, cfg.train.ckpt_every = 3, 2
    return cfg


def test_a_diverging_run_stops_naming_the_step_and_keeps_the_last_good_checkpoint(
        reference, tmp_path):
    """lr=1e30 (finite, but every update explodes): the loss turns nan at step 3, a log step;
    the checkpoint of step 2 stays, nothing is exported."""
    cfg = diverging(tmp_path, reference, 1e30)
    with pytest.raises(loop.NonFiniteError, match=r"diverged at step 3: loss is nan, grad_norm "
                       r"is nan.*the last good checkpoint is step 2 in .*Lower optim.lr"):
        loop.train(cfg)
    workdir = cfg.train.workdir
    assert os.listdir(os.path.join(workdir, "checkpoints")) == ["2"]
    assert not os.path.exists(os.path.join(workdir, "export"))
    (record,) = log_lib.read_metrics(workdir)  # the step that diverged, logged as strict JSON
    assert record["step"] == 3 and np.isnan(record["loss"])
    assert '"loss": "nan"' in open(os.path.join(workdir, "metrics.jsonl")).read()
    with workdir_lib.WorkdirLock(workdir):  # released although the run raised
        pass
    resumed = cfg.copy_and_resolve_references()
    resumed.resume = True  # the last good checkpoint restores, and diverges the same way
    with pytest.raises(loop.NonFiniteError, match="diverged at step 3"):
        loop.train(resumed)


def test_a_non_finite_state_is_never_checkpointed(reference, tmp_path):
    """lr=1e300 is inf in float32: the first update makes the parameters nan while the loss and
    gradient norm it reports (of the parameters before it) are finite."""
    cfg = diverging(tmp_path, reference, 1e300)
    cfg.train.ckpt_every = 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NumPy's overflow in the float32 cast of 1e300
        with pytest.raises(loop.NonFiniteError, match=r"diverged at step 1: the train state "
                           r"holds non-finite values \(in .*params.*no checkpoint was written"):
            loop.train(cfg)
    assert os.listdir(os.path.join(cfg.train.workdir, "checkpoints")) == []


# --- a kill during export --------------------------------------------------------------------

KILLED_EXPORT = r"""
import os, signal, sys
sys.path.insert(0, {root!r})
import tests.conftest
import jax.numpy as jnp
from freqfm_jax import bundle, spectrum

class Stats:  # killed while writing the bundle, as a SIGKILL mid-export
    def save(self, path):
        os.kill(os.getpid(), signal.SIGKILL)

bundle.write({directory!r}, {{"w": jnp.ones(3)}}, {{}}, Stats())
"""


def test_a_killed_exports_temp_dir_is_removed_by_the_next_export(reference, tmp_path):
    directory = str(tmp_path / "export")
    proc = subprocess.run([sys.executable, "-c", KILLED_EXPORT.format(root=ROOT,
                                                                      directory=directory)],
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    (stale,) = [n for n in os.listdir(tmp_path) if n.startswith(".bundle-")]
    live = tmp_path / f".bundle-{os.getpid()}-{socket.gethostname()}-abcd1234"  # ours: live
    live.mkdir()
    other_host = tmp_path / ".bundle-1-elsewhere-abcd1234"  # another host's: unknowable
    other_host.mkdir()
    stats = bundle.read_stats(os.path.join(reference.train.workdir, "export"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bundle.write(directory, {"w": np.ones(3, np.float32)}, {}, stats)
    assert sorted(n for n in os.listdir(tmp_path) if n.startswith(".bundle-")) == sorted(
        [live.name, other_host.name])
    assert stale not in os.listdir(tmp_path)
