"""Config validation: every bad field fails before any compilation, naming the field."""
import dataclasses
import math
import subprocess
import sys

import ml_collections
import pytest

from configs import debug, libero
from freqfm_jax import config as config_lib
from freqfm_jax import flow, sampling
from freqfm_jax.sim import tasks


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


@pytest.mark.parametrize("variant", list(config_lib.VARIANT_SWITCHES))
def test_apply_variant(variant):
    cfg = config_lib.default_config()
    cfg.variant = variant
    config_lib.apply_variant(cfg)
    config_lib.validate(cfg)
    want = config_lib.VARIANT_SWITCHES[variant]
    assert (cfg.flow.coords, cfg.flow.source, cfg.flow.objective, cfg.sampling.guidance) == (
        want["coords"], want["source"], want["objective"], want["guidance"])
    # the null prefix is trained exactly where guidance samples it (the paper's p_drop = 0.05)
    assert cfg.flow.p_drop == (0.0 if want["guidance"] == "none" else 0.05)
    assert flow.FlowSpec.from_config(cfg.flow).p_drop == cfg.flow.p_drop
    spec = flow.FlowSpec.from_config(cfg.flow)
    assert hash(spec) == hash(flow.FlowSpec.from_config(cfg.flow))
    assert spec.coords == want["coords"] and spec.rho == 0.25
    assert sampling.Guidance.from_config(cfg.sampling).kind == want["guidance"]


def test_variant_table():
    assert config_lib.VARIANTS == tuple(config_lib.VARIANT_SWITCHES)
    assert config_lib.VARIANTS[:2] == ("freqfm", "temporal")  # the paper tables' run order
    assert config_lib.VARIANT_SWITCHES["temporal"] == dict(coords="time", source="white",
                                                           objective="mse", guidance="none",
                                                           p_drop=0.0)
    assert config_lib.VARIANT_SWITCHES["no_budget"]["guidance"] == "cfg"
    for switches in config_lib.VARIANT_SWITCHES.values():  # every switch a valid option
        flow.FlowSpec(coords=switches["coords"], source=switches["source"],
                      objective=switches["objective"])
        sampling.Guidance(kind=switches["guidance"])
    with pytest.raises(ValueError, match="variant"):
        config_lib.apply_variant(config_lib.default_config(), "nope")


@pytest.mark.parametrize("field,value,needle", [
    ("sampling.beta", -1.0, "sampling.beta"),
    ("sampling.beta", math.nan, "sampling.beta"),
    ("sampling.lambda0", math.inf, "sampling.lambda0"),
    ("sampling.guidance", "pid", "sampling.guidance"),
    ("sampling.num_steps", 0, "sampling.num_steps"),
    ("flow.time_sampling", "logit", "flow.time_sampling"),
    ("data.suites", ("spatial", "libero_10"), "data.suites"),
    ("eval.suites", ("libero_10",), "eval.suites"),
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
    ("data.tokenizer", "bpe", "data.tokenizer"),
    ("data.tokenizer_path", "/no/such/tokenizer.model", "data.tokenizer_path"),
    ("model.init_from", "/no/such/pi0_base/params", "model.init_from"),
])
def test_invalid_values_name_the_field(field, value, needle):
    cfg = libero.get_config("freqfm")
    group, name = field.split(".")
    with cfg.unlocked():
        cfg[group][name] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        config_lib.validate(cfg)


def test_option_lists_have_one_source():
    """The config accepts exactly the options the modules that read them define."""
    cfg = libero.get_config("freqfm")
    for split in tasks.SPLITS:
        cfg.eval.split = split
        config_lib.validate(cfg)
    for guidance in sampling.GUIDANCES:
        cfg.sampling.guidance = cfg.eval.guidance = guidance
        config_lib.validate(cfg)
    for coords in flow.COORDS:
        cfg.flow.coords = coords
        config_lib.validate(cfg)
    cfg.data.suites = cfg.eval.suites = tasks.SUITES
    config_lib.validate(cfg)


def test_guidance_checks_once():
    g = sampling.Guidance.from_config(libero.get_config("no_budget").sampling)
    assert g == sampling.Guidance(kind="cfg", lambda0=1.0, beta=1.0, num_steps=10)
    assert g.replace(lambda0=None, beta=math.inf) == sampling.Guidance("cfg", 1.0, math.inf, 10)
    assert g.replace(num_steps=4).num_steps == 4 and hash(g) == hash(g.replace())
    assert isinstance(sampling.Guidance(lambda0=2).lambda0, float)
    for kwargs, needle in [(dict(kind="pid"), "guidance"), (dict(lambda0=-0.5), "lambda0"),
                           (dict(lambda0=math.inf), "lambda0"), (dict(beta=-1.0), "beta"),
                           (dict(beta=math.nan), "beta"), (dict(num_steps=0), "num_steps"),
                           (dict(num_steps=2.5), "num_steps"), (dict(lambda0="1"), "lambda0")]:
        with pytest.raises(ValueError, match=needle):
            sampling.Guidance(**kwargs)
        with pytest.raises(ValueError, match=needle):
            g.replace(**kwargs)
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.lambda0 = 2.0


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
    assert small.model.observation == "state"  # the default observation mode
    for mode in ("state", "pixels", "pixels+state"):
        small.model.observation = mode
        config_lib.validate(small)
    assert (paper.model.vision_width, paper.model.vision_depth, paper.model.vision_mlp_dim,
            paper.model.vision_heads, paper.model.vision_patch) == (1152, 27, 4304, 16, 14)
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
    ("model.observation", "images", "model.observation"),
    ("model.image_size", 100, "model.image_size"),  # not a multiple of the 16-pixel patch
    ("model.vision_heads", 5, "model.vision_heads"),  # does not divide 384
    ("model.vision_depth", 0, "model.vision_depth"),
])
def test_invalid_model_fields_name_the_field(field, value, needle):
    cfg = libero.get_config("freqfm")
    group, name = field.split(".")
    cfg[group][name] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        config_lib.validate(cfg)


@pytest.mark.parametrize("field,value,needle", [
    ("optim.lr", math.nan, r"'optim\.lr': must be finite, got nan"),
    ("optim.lr", math.inf, r"'optim\.lr': must be finite, got inf"),
    ("optim.lr", 0.0, r"'optim\.lr': must lie in \(0\.0, inf\)"),
    ("optim.clip_norm", -1.0, r"'optim\.clip_norm': must lie in \(0\.0, inf\).*ascends"),
    ("optim.clip_norm", 0.0, r"'optim\.clip_norm'"),
    ("optim.b1", 1.0, r"'optim\.b1': must lie in \[0\.0, 1\.0\)"),
    ("optim.b2", 1.5, r"'optim\.b2': must lie in \[0\.0, 1\.0\), got 1\.5"),
    ("optim.b2", -0.1, r"'optim\.b2'"),
    ("optim.weight_decay", -1e-4, r"'optim\.weight_decay': must lie in \[0\.0, inf\)"),
    ("optim.end_lr_ratio", -0.1, r"'optim\.end_lr_ratio': must lie in \[0\.0, 1\.0\]"),
    ("optim.end_lr_ratio", 1.5, r"'optim\.end_lr_ratio'"),
    ("optim.ema_decay", math.nan, r"'optim\.ema_decay': must be finite"),
    ("optim.warmup_steps", 10_001, r"'optim\.warmup_steps': 10001 is longer than training "
                                   r"\(train\.steps = 10000\)"),
    ("optim.warmup_steps", 20.5, r"'optim\.warmup_steps': must be an integer, got 20\.5"),
    ("flow.eps", math.inf, r"'flow\.eps': must be finite"),
    ("flow.rho", math.nan, r"'flow\.rho': must be finite"),
    ("flow.p_drop", math.nan, r"'flow\.p_drop'"),
    ("sampling.lambda0", math.nan, r"'sampling\.lambda0': must be finite"),
    ("sampling.num_steps", 2.0, r"'sampling\.num_steps': must be an integer"),
    ("train.steps", 1e4, r"'train\.steps': must be an integer, got 10000\.0"),
    ("train.steps", True, r"'train\.steps': must be an integer, got True"),
    ("train.export", 1, r"'train\.export': must be true or false, got 1"),
    ("train.mesh_fsdp", 0, r"'train\.mesh_fsdp': must be a positive integer"),
    ("train.mesh_fsdp", -2, r"'train\.mesh_fsdp'"),
    ("train.mesh_data", 0, r"'train\.mesh_data': must be a positive integer or -1"),
    ("train.mesh_data", -3, r"'train\.mesh_data'"),
    ("data.batch_size", 32.0, r"'data\.batch_size': must be an integer"),
    ("data.dir", 3, r"'data\.dir': must be a string"),
    ("data.suites", "spatial", r"'data\.suites': must be a tuple"),
    ("eval.every", 0.5, r"'eval\.every': must be an integer"),
    ("eval.final_episodes", -1, r"'eval\.final_episodes'"),
    ("eval.tasks", (True,), r"'eval\.tasks'"),
    ("eval.deterministic", 1, r"'eval\.deterministic': must be true or false, got 1"),
    ("eval.deterministic", "false", r"'eval\.deterministic': must be true or false, got 'false'"),
    ("seed", -1, r"'seed': must be >= 0"),
])
def test_numeric_fields_are_finite_typed_and_in_range(field, value, needle):
    # Built from a dict, as a bundle's config.json is read: a ConfigDict's own type safety does
    # not stand between a wrong type and validate then.
    fields = libero.get_config("freqfm").to_dict()
    *group, name = field.split(".")
    (fields[group[0]] if group else fields)[name] = value
    cfg = ml_collections.ConfigDict(fields)
    with pytest.raises(ValueError, match=needle):
        config_lib.validate(cfg)


def test_range_edges_that_are_valid():
    cfg = libero.get_config("freqfm")
    cfg.optim.warmup_steps = cfg.train.steps  # the warmup may end with the last step
    cfg.optim.end_lr_ratio, cfg.optim.weight_decay, cfg.optim.b1 = 1.0, 0.0, 0.0
    cfg.optim.lr = 1  # an int where a float is expected is a number
    cfg.train.mesh_data, cfg.train.mesh_fsdp = 1, 1
    config_lib.validate(cfg)


def test_bad_values_on_the_command_line_give_one_line():
    """An unknown field or a NaN learning rate on train.py's command line is one FATAL line,
    not a traceback."""
    for flag, needle in (("--config.train.stepz=3", "--config.train.stepz: unknown config field"),
                         ("--config.optim.lr=nan", "'optim.lr': must be finite, got nan")):
        proc = subprocess.run([sys.executable, "train.py", "--config", "configs/debug.py", flag],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0
        assert needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) <= 2, proc.stderr


@pytest.mark.parametrize("backbone,normalization", [("pi0", "zscore"), ("pi05", "quantile")])
def test_each_backbone_normalises_as_its_official_config(backbone, normalization):
    assert libero.get_config(f"freqfm,{backbone}").data.normalization == normalization
    assert libero.get_config(f"temporal,{backbone}").data.normalization == normalization


def test_log_scale_lr_is_a_positive_field():
    assert config_lib.default_config().optim.log_scale_lr == 0.03
    cfg = config_lib.default_config()
    cfg.optim.log_scale_lr = 0.0
    with pytest.raises(ValueError, match="optim.log_scale_lr"):
        config_lib.validate(cfg)
