"""Config validation: every bad field fails before any compilation, naming the field."""
import math
import subprocess
import sys

import pytest

from configs import debug, libero
from freqfm_jax import config as config_lib


@pytest.mark.parametrize("variant", config_lib.VARIANTS)
def test_every_variant_config_is_valid(variant):
    for backbone in ("pi0", "pi05"):
        cfg = libero.get_config(f"{variant},{backbone}")
        config_lib.validate(cfg)
        assert cfg.variant == variant and cfg.model.backbone == backbone
    config_lib.validate(debug.get_config(variant))


def test_variant_switches():
    f, t = libero.get_config("freqfm"), libero.get_config("temporal")
    assert (f.flow.coords, f.flow.source, f.flow.objective, f.sampling.guidance) == (
        "dct", "matched", "adaptive", "stb")
    assert (t.flow.coords, t.flow.source, t.flow.objective) == ("time", "white", "mse")
    assert libero.get_config("no_budget").sampling.guidance == "cfg"
    assert libero.get_config("no_source").flow.source == "white"
    assert libero.get_config("no_objective").flow.objective == "mse"
    tc = libero.get_config("time_components")
    assert (tc.flow.coords, tc.flow.source, tc.flow.objective) == ("time", "matched", "adaptive")


@pytest.mark.parametrize("field,value,needle", [
    ("sampling.beta", -1.0, "sampling.beta"),
    ("flow.rho", 1.5, "flow.rho"),
    ("flow.rho", -0.1, "flow.rho"),
    ("data.horizon", 1, "data.horizon"),
    ("sampling.lambda0", -0.5, "sampling.lambda0"),
    ("flow.coords", "wavelet", "flow.coords"),
    ("model.backbone", "pi1", "model.backbone"),
    ("data.batch_size", 0, "data.batch_size"),
    ("flow.p_drop", 1.0, "flow.p_drop"),
    ("eval.every", -1, "eval.every"),
    ("eval.episodes_per_task", 0, "eval.episodes_per_task"),
    ("eval.split", "demo", "eval.split"),
    ("eval.guidance", "pid", "eval.guidance"),
    ("eval.max_steps", -5, "eval.max_steps"),
    ("eval.final_episodes", 251, "eval.final_episodes"),
])
def test_invalid_values_name_the_field(field, value, needle):
    cfg = libero.get_config("freqfm")
    group, name = field.split(".")
    with cfg.unlocked():
        cfg[group][name] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        config_lib.validate(cfg)


def test_infinite_beta_is_valid_standard_cfg():
    cfg = libero.get_config("freqfm")
    cfg.sampling.beta = math.inf
    config_lib.validate(cfg)


def test_unknown_field_in_config_file():
    cfg = libero.get_config("freqfm")
    with cfg.unlocked():
        cfg.flow.temperature = 2.0
    with pytest.raises(ValueError, match=r"flow\.temperature.*unknown"):
        config_lib.validate(cfg)


def test_unknown_variant():
    with pytest.raises(ValueError, match="unknown variant"):
        libero.get_config("freqfm_v2")


def test_unknown_field_on_command_line_fails_before_jax():
    proc = subprocess.run(
        [sys.executable, "train.py", "--config", "configs/debug.py", "--config.train.stepz=3"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "stepz" in proc.stderr


def test_model_size_presets():
    small, paper = libero.get_config("freqfm"), libero.get_config("freqfm,pi0,paper")
    # The default model is the "small" preset, field for field.
    for field, value in config_lib.MODEL_PRESETS["small"].items():
        assert small.model[field] == value == config_lib.default_config().model[field]
    assert (paper.model.width, paper.model.mlp_dim, paper.model.depth, paper.model.num_kv_heads,
            paper.model.head_dim, paper.model.expert_width) == (2048, 16384, 18, 1, 256, 1024)
    assert small.train.workdir == "runs/libero_freqfm_pi0"
    assert paper.train.workdir == "runs/libero_freqfm_pi0_paper"
    both = libero.get_config("temporal,,base")  # an empty part keeps its default
    assert (both.variant, both.model.backbone, both.model.width) == ("temporal", "pi0", 1024)
    for size in config_lib.MODEL_PRESETS:
        for backbone in ("pi0", "pi05"):
            config_lib.validate(libero.get_config(f"freqfm,{backbone},{size}"))
    with pytest.raises(ValueError, match="unknown model size"):
        libero.get_config("freqfm,pi0,huge")
    with pytest.raises(ValueError, match="VARIANT"):
        libero.get_config("freqfm,pi0,small,extra")


@pytest.mark.parametrize("field,value,needle", [
    ("model.num_kv_heads", 3, "model.num_kv_heads"),  # does not divide 8 heads
    ("model.num_kv_heads", -1, "model.num_kv_heads"),
    ("model.remat", "everything", "model.remat"),
    ("model.head_dim", 63, "model.head_dim"),
])
def test_invalid_model_fields_name_the_field(field, value, needle):
    cfg = libero.get_config("freqfm")
    group, name = field.split(".")
    cfg[group][name] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        config_lib.validate(cfg)
