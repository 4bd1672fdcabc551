"""The inference bundle: EMA parameters + config + dataset statistics, read by policy.load."""
import json
import os
import shutil
import tempfile

import orbax.checkpoint as ocp

PARAMS_DIR = "params"
CONFIG_FILE = "config.json"
STATS_FILE = "stats.json"


def export_bundle(directory: str, ema_model_state, cfg_dict: dict, stats) -> str:
    """Writes the bundle into a sibling temp dir and renames it into place (all or nothing)."""
    directory = os.path.abspath(directory)
    parent = os.path.dirname(directory)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".export-", dir=parent)
    try:
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(os.path.join(tmp, PARAMS_DIR), ema_model_state)
        with open(os.path.join(tmp, CONFIG_FILE), "w") as f:
            json.dump(cfg_dict, f, indent=2)
        stats.save(os.path.join(tmp, STATS_FILE))
        if os.path.exists(directory):
            shutil.rmtree(directory)
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory
