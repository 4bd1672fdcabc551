"""Orbax checkpoints: train state (params, optimizer, EMA, step, RNG), data position, assets.

Orbax writes each step into a temporary directory and renames it on success, so a kill mid-save
never leaves a checkpoint that `latest_step` would pick up.
"""
import json
import os

import orbax.checkpoint as ocp

# The config fields that fix the parameter shapes and the meaning of the learned function: a
# checkpoint whose values differ cannot be resumed or exported under this config.
MODEL_FIELDS = ("model", "data.horizon", "data.max_tokens", "flow.coords")


def config_to_json(cfg) -> dict:
    return json.loads(cfg.to_json())


def model_signature(cfg_dict: dict) -> dict:
    out = {}
    for field in MODEL_FIELDS:
        value = cfg_dict
        for part in field.split("."):
            value = value[part]
        out[field] = value
    return out


def check_model_config(saved_cfg: dict, cfg_dict: dict, where: str) -> None:
    saved, current = model_signature(saved_cfg), model_signature(cfg_dict)
    diffs = []
    for field in MODEL_FIELDS:
        a, b = saved[field], current[field]
        if isinstance(a, dict):
            diffs += [f"{field}.{k}: checkpoint {a.get(k)!r} vs config {b.get(k)!r}"
                      for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif a != b:
            diffs.append(f"{field}: checkpoint {a!r} vs config {b!r}")
    if diffs:
        raise ValueError(f"checkpoint at {where} does not match the model config: "
                         + "; ".join(diffs))


class Checkpointer:
    """One CheckpointManager under workdir/checkpoints."""

    def __init__(self, workdir: str, keep: int):
        self.directory = os.path.abspath(os.path.join(workdir, "checkpoints"))
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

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
        restored = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state),
            data=ocp.args.JsonRestore(),
        ))
        return restored["state"], restored["data"]

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
