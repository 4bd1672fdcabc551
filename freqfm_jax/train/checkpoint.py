"""Orbax checkpoints: train state (params, optimizer, EMA, step, RNG), data position, assets.

Orbax writes each step into a temporary directory and renames it on success, so a kill mid-save
never leaves a checkpoint that `latest_step` would pick up; the temporary directories such a kill
leaves are removed when the next run opens the workdir (it holds the workdir's lock, so none is
live). A committed checkpoint damaged afterwards (a truncated array file, an emptied metadata
file) is moved to workdir/checkpoints-damaged/ on resume, with a warning naming it, and the run
resumes from the newest intact one (`restore_newest_intact`).
"""
import datetime
import json
import os
import warnings

import orbax.checkpoint as ocp

from freqfm_jax.train.workdir import RunError

DAMAGED_DIR = "checkpoints-damaged"


class NoIntactCheckpoint(RunError):
    """Every checkpoint of the workdir is damaged."""


def config_to_json(cfg) -> dict:
    return json.loads(cfg.to_json())


def has_checkpoint(workdir: str) -> bool:
    """Whether workdir holds a committed checkpoint (a run to resume), without opening Orbax."""
    directory = os.path.join(workdir, "checkpoints")
    return os.path.isdir(directory) and any(name.isdigit() for name in os.listdir(directory))


class Checkpointer:
    """One CheckpointManager under workdir/checkpoints."""

    def __init__(self, workdir: str, keep: int):
        self.workdir = os.path.abspath(workdir)
        self.directory = os.path.join(self.workdir, "checkpoints")
        self.keep = keep
        self.manager = self._open()

    def _open(self):
        return ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=self.keep, create=True,
                                                 cleanup_tmp_directories=True))

    def latest_step(self):
        return self.manager.latest_step()

    def save(self, step: int, state, data_state: dict, cfg_dict: dict, stats_json: str) -> None:
        self.manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state),
            config=ocp.args.JsonSave(cfg_dict),
            stats=ocp.args.JsonSave(json.loads(stats_json)),
        ))

    def read_config(self, step: int) -> dict:
        return self.manager.restore(step, args=ocp.args.Composite(
            config=ocp.args.JsonRestore()))["config"]

    def restore(self, step: int, abstract_state):
        """-> (state, data position, recorded config, recorded statistics) of `step`."""
        restored = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state),
            data=ocp.args.JsonRestore(),
            config=ocp.args.JsonRestore(),
            stats=ocp.args.JsonRestore(),
        ))
        return restored["state"], restored["data"], restored["config"], restored["stats"]

    def restore_newest_intact(self, abstract_state, check_config=lambda step, config: None):
        """-> (step, state, data position, recorded config, recorded statistics) of the newest
        checkpoint that reads back whole. `check_config(step, config)` sees each candidate's
        recorded config before its arrays are read (a refusal it raises is not damage: it
        propagates). Damaged newer checkpoints are moved aside with a warning, since Orbax
        would otherwise never save their steps again; raises NoIntactCheckpoint if none is
        intact."""
        damaged = []
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                config = self.read_config(step)
            except Exception as e:  # noqa: BLE001 - any failure to read back is damage
                damaged.append((step, self._describe_damage(step, e)))
                continue
            check_config(step, config)
            try:
                restored = self.restore(step, abstract_state)
            except Exception as e:  # noqa: BLE001
                damaged.append((step, self._describe_damage(step, e)))
                continue
            self._set_aside(damaged)
            for bad, why in damaged:
                warnings.warn(f"checkpoint step {bad} is damaged ({why}); moved to "
                              f"{os.path.join(self.workdir, DAMAGED_DIR)}; resuming from the "
                              f"newest intact checkpoint, step {step}", RuntimeWarning,
                              stacklevel=2)
            return (step, *restored)
        listed = "; ".join(f"step {s}: {why}" for s, why in damaged) or "no committed step"
        raise NoIntactCheckpoint(
            f"no intact checkpoint in {self.directory} ({listed}). Nothing can be resumed: "
            "start a new run in another train.workdir (or remove the damaged step "
            "directories and run with resume=False)")

    def _describe_damage(self, step: int, error: Exception) -> str:
        """The damaged file when one can be named (empty, or JSON that does not parse), else
        the root error (TensorStore names the array that does not read back)."""
        step_dir = os.path.join(self.directory, str(step))
        for root, _, files in os.walk(step_dir):
            for name in sorted(files):
                path = os.path.join(root, name)
                if os.path.getsize(path) == 0 and name != "commit_success.txt":
                    return f"{path} is empty"
                if name in ("_CHECKPOINT_METADATA", "metadata", "_METADATA", "_sharding"):
                    try:
                        with open(path) as f:
                            json.load(f)
                    except ValueError:
                        return f"{path} is not valid JSON"
        while error.__cause__ is not None:
            error = error.__cause__
        text = str(error).strip()
        first = text.splitlines()[0][:400] if text else ""
        return f"in {step_dir}: {type(error).__name__}: {first}"

    def _set_aside(self, damaged) -> None:
        if not damaged:
            return
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%S")
        aside = os.path.join(self.workdir, DAMAGED_DIR)
        os.makedirs(aside, exist_ok=True)
        self.manager.close()
        for step, _ in damaged:
            os.replace(os.path.join(self.directory, str(step)),
                       os.path.join(aside, f"{step}-{stamp}"))
        self.manager = self._open()  # it lists the steps once, when opened

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
