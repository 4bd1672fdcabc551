"""The one documented schema of an experiment config, and its validation.

Every field is defined and documented here once; `configs/*.py` only override values. `validate`
runs before anything is compiled and names the offending field in its error; `load` reads a
config file with command-line overrides, for every entry point.

One module of ~460 lines: the schema, its checks and the parsing of overrides against it are one
contract (a field is documented, checked and typed in one place), so they stay together.
"""
import ast
import importlib.util
import math
import numbers
import os

import ml_collections
import numpy as np

from freqfm_jax import embodiment
from freqfm_jax import flow
from freqfm_jax import observation as observation_lib
from freqfm_jax import sampling
from freqfm_jax import spectrum
from freqfm_jax.model import action_expert
from freqfm_jax.model import tokenizer as tokenizer_lib
from freqfm_jax.sim import libero_states
from freqfm_jax.sim import tasks as tasks_lib

# The named variants: each fixes the three FreqFM stages (flow.coords / source / objective) and
# the guidance. `time_components` is the paper's time-domain control: time coordinates with the
# per-timestep counterparts of all three stages (power_time for P).
# `p_drop` is the condition dropout (flow.p_drop): the paper's 0.05 where the null prefix is
# sampled (guided variants), 0 for the unguided temporal baseline, which never uses it.
P_DROP = 0.05
VARIANT_SWITCHES: dict[str, dict] = {
    "freqfm": dict(coords="dct", source="matched", objective="adaptive", guidance="stb",
                   p_drop=P_DROP),
    "temporal": dict(coords="time", source="white", objective="mse", guidance="none",
                     p_drop=0.0),
    "time_components": dict(coords="time", source="matched", objective="adaptive",
                            guidance="stb", p_drop=P_DROP),
    "no_source": dict(coords="dct", source="white", objective="adaptive", guidance="stb",
                      p_drop=P_DROP),
    "no_objective": dict(coords="dct", source="matched", objective="mse", guidance="stb",
                         p_drop=P_DROP),
    "no_budget": dict(coords="dct", source="matched", objective="adaptive", guidance="cfg",
                      p_drop=P_DROP),
}
VARIANTS = tuple(VARIANT_SWITCHES)

# Named model sizes: values of the model.* shape fields (documented in default_config), selected
# by configs/libero.py:VARIANT,BACKBONE,SIZE (`apply_model_preset`). The prefix (condition) stream
# is the backbone, the expert stream the action expert; attention is shared layer by layer, so
# depth and heads are common to both. Parameters and training FLOPs per sample (flops.py) are
# those of the pi0 backbone.
MODEL_PRESETS = {
    # The default: 29.6M parameters, 5.25 GFLOP (state observations). Its vision tower (pixel
    # observations) is ViT-S/16-shaped.
    "small": {"depth": 6, "num_heads": 8, "num_kv_heads": 0, "head_dim": 64,
              "width": 512, "mlp_dim": 2048, "expert_width": 256, "expert_mlp_dim": 1024,
              "vision_width": 384, "vision_depth": 12, "vision_mlp_dim": 1536,
              "vision_heads": 6, "vision_patch": 16, "image_size": 128},
    # A Gemma-300M-shaped backbone and a half-width expert: 395M parameters, 71 GFLOP; a
    # ViT-B/16-shaped vision tower.
    "base": {"depth": 18, "num_heads": 8, "num_kv_heads": 1, "head_dim": 256,
             "width": 1024, "mlp_dim": 4096, "expert_width": 512, "expert_mlp_dim": 2048,
             "vision_width": 768, "vision_depth": 12, "vision_mlp_dim": 3072,
             "vision_heads": 12, "vision_patch": 16, "image_size": 224},
    # pi0's shapes (openpi): the PaliGemma Gemma-2B backbone (width 2048, GeGLU 16384, 18 layers,
    # 8 query heads, one KV head of 256) and the Gemma-300M action expert (width 1024, GeGLU
    # 4096). 2.19B parameters (no 257k vocabulary, no SigLIP) and, with no image tokens in our
    # prefix, 426 GFLOP. Pixel observations add PaliGemma's SigLIP So400m/14 tower (width 1152,
    # 27 layers, MLP 4304, 16 heads; 256 tokens per 224 x 224 camera). openpi's pi0 / pi05
    # checkpoints import into it (model.init_from, with PaliGemma's tokenizer).
    "paper": {"depth": 18, "num_heads": 8, "num_kv_heads": 1, "head_dim": 256,
              "width": 2048, "mlp_dim": 16384, "expert_width": 1024, "expert_mlp_dim": 4096,
              "vision_width": 1152, "vision_depth": 27, "vision_mlp_dim": 4304,
              "vision_heads": 16, "vision_patch": 14, "image_size": 224},
}
MODEL_PRESET_DEFAULT = "small"

# Each backbone's action / state normalisation (data.normalization) as its official
# configuration, which the paper follows: openpi normalises pi0 by mean / std and pi05 by the
# q01 / q99 quantiles (`use_quantile_norm = model_type != PI0`), as LeRobot's pi0 / pi05 do.
BACKBONE_NORMALIZATION = {"pi0": "zscore", "pi05": "quantile"}


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0  # one seed drives init, data order, dropout and evaluation keys (folded per use)
    c.variant = "freqfm"  # a name from VARIANTS; sets flow.* and sampling.guidance (apply_variant)
    # Continue the identical run from the newest intact checkpoint in train.workdir (the fields a
    # resume may change: RESUMABLE in freqfm_jax/train/workdir.py).
    c.resume = False

    c.data = ml_collections.ConfigDict()
    c.data.dir = "data_cache"  # TFDS data_dir holding the RLDS dataset and its cached statistics
    c.data.name = "libero_mjx"  # TFDS dataset name
    # suites whose demonstrations are trained on: LIBERO's four (sim/tasks.py SUITES; "long" is
    # LIBERO-10), 50 demonstrations a task
    c.data.suites = ("spatial", "object", "goal", "long")
    c.data.generate_if_missing = True  # build the dataset if absent (with data.generator)
    c.data.generator = "mjx"  # "mjx": scripted experts in the MJX suites; "synthetic": smooth
    #                           random trajectories (CPU debug runs and tests only)
    c.data.demos_per_task = 50  # demonstrations generated per task when building the dataset
    c.data.horizon = 10  # H: action-chunk length (LIBERO: 10)
    # "zscore" (mean / std, as pi0) or "quantile" (q01 / q99 -> [-1, 1], as pi05); configs/libero.py
    # sets the backbone's (BACKBONE_NORMALIZATION).
    c.data.normalization = "zscore"
    c.data.batch_size = 256  # global batch size, split over the data axis of the mesh
    c.data.max_tokens = 24  # language tokens per instruction (padded / truncated)
    # "sentencepiece" (subword pieces with byte fallback: no word is lost) or "words" (the word
    # vocabulary of bundles written before it; unknown words become <unk>); model/tokenizer.py.
    c.data.tokenizer = tokenizer_lib.DEFAULT_KIND
    c.data.tokenizer_path = ""  # the kind's model file ("": the packaged one), e.g. PaliGemma's

    c.model = ml_collections.ConfigDict()
    c.model.backbone = "pi0"  # "pi0" (state as suffix token, MLP time fusion) or "pi05" (adaRMSNorm)
    # Shape fields: their values are MODEL_PRESETS[MODEL_PRESET_DEFAULT] (others by name there).
    size = MODEL_PRESETS[MODEL_PRESET_DEFAULT]
    c.model.depth = size["depth"]  # layers, shared by the prefix backbone and the action expert
    c.model.num_heads = size["num_heads"]  # attention query heads (both streams)
    # Key / value heads (grouped-query attention, both streams; must divide num_heads): 1 is
    # multi-query attention as Gemma-2B's, 0 means num_heads (multi-head attention).
    c.model.num_kv_heads = size["num_kv_heads"]
    c.model.head_dim = size["head_dim"]  # per-head width (both streams: attention is shared)
    c.model.width = size["width"]  # prefix (condition) stream width
    c.model.mlp_dim = size["mlp_dim"]  # prefix stream GeGLU hidden width
    c.model.expert_width = size["expert_width"]  # action-expert stream width
    c.model.expert_mlp_dim = size["expert_mlp_dim"]  # action-expert GeGLU hidden width
    # What the policy observes (docs/design.md §4), a name from observation.MODES:
    # "state" (instruction, proprio, the simulator's object rows), "pixels" (instruction, proprio,
    # the cameras' images through the vision tower; no object state) or "pixels+state" (both).
    c.model.observation = "state"
    # Camera images (pixel observations): image_size x image_size RGB per camera, rendered on
    # device (sim/render.py); a multiple of vision_patch. The small preset's 128 (64 tokens a
    # camera) keeps rendering and the tower cheap; base and paper use openpi's / PaliGemma's 224.
    c.model.image_size = size["image_size"]
    # The SigLIP-shaped ViT vision tower (model/vision.py; pixel observations only).
    c.model.vision_width = size["vision_width"]  # token width
    c.model.vision_depth = size["vision_depth"]  # pre-LN transformer blocks
    c.model.vision_mlp_dim = size["vision_mlp_dim"]  # GELU MLP hidden width
    c.model.vision_heads = size["vision_heads"]  # attention heads (must divide vision_width)
    c.model.vision_patch = size["vision_patch"]  # P: one token per P x P patch
    c.model.compute_dtype = "bfloat16"  # activations / matmuls; parameters stay float32
    # Training memory: recompute each layer's activations in the backward pass instead of
    # keeping them. "none"; "dots" (keep matmul outputs, recompute norms, RoPE, attention,
    # activations); "full" (keep layer inputs only, ~1/3 more compute). Same function, same
    # parameters; MFU counts model FLOPs, so recomputation shows as lower MFU.
    c.model.remat = "none"
    # An openpi checkpoint whose π0 / π0.5 parameters a new run starts from ("": none): its
    # params dir (e.g. pi0_base/params) or the dir holding it. The shapes must be the
    # checkpoint's (the `paper` preset and PaliGemma's tokenizer, data.tokenizer_path, for
    # openpi's released ones); what is imported, kept and unused is printed at the start and
    # written to workdir/assets/init_from.json (model/openpi_import.py). Read only by a new run.
    c.model.init_from = ""

    c.flow = ml_collections.ConfigDict()
    # The switches of docs/design.md §3; `variant` fills them in (VARIANT_SWITCHES).
    c.flow.coords = "dct"  # "dct" (frequency coordinates on smooth dims) or "time"
    c.flow.source = "matched"  # "matched" (sqrt(P) eps, eq. colored_source) or "white"
    c.flow.objective = "adaptive"  # "adaptive" (eq. adaptive_loss) or "mse"
    c.flow.rho = 0.25  # PSD-normalisation exponent of eq. (psd_normalized_error), in [0, 1]
    c.flow.eps = 1e-6  # stabiliser epsilon of P + eps (kept well below min P)
    c.flow.time_sampling = "beta"  # "beta" (pi0's Beta(1.5, 1), mapped to t=0 source) or "uniform"
    # Probability of replacing the prefix by the learned null prefix (the variant sets it).
    c.flow.p_drop = P_DROP

    c.sampling = ml_collections.ConfigDict()
    c.sampling.guidance = "stb"  # "none" (conditional), "cfg" (standard) or "stb" (STB-CFG)
    c.sampling.lambda0 = 1.0  # CFG extrapolation lambda0 = s0 - 1 (eq. cfg_residual), >= 0
    c.sampling.beta = 1.0  # STB budget multiplier (eq. stb_projection), >= 0
    c.sampling.num_steps = 10  # Euler steps from t=0 to t=1

    c.optim = ml_collections.ConfigDict()
    c.optim.lr = 2.5e-4  # peak learning rate, > 0
    # Peak learning rate of the log-scales s[k,d] (Adam, the schedule of optim.lr scaled to it),
    # > 0: large enough that s reaches its inner optimum log E[l_bar] early in the run (eq.
    # adaptive_loss; docs/decisions.md, "Training"). optim.lr here gives s the model's rate.
    c.optim.log_scale_lr = 0.03
    c.optim.warmup_steps = 500  # linear warmup from 0 to lr; <= train.steps (ends within training)
    c.optim.end_lr_ratio = 0.1  # in [0, 1]: cosine decays to lr * end_lr_ratio at train.steps
    c.optim.weight_decay = 1e-4  # AdamW decay, >= 0; never applied to the learned log-scales s[k,d]
    c.optim.b1 = 0.9  # Adam moment decays, in [0, 1)
    c.optim.b2 = 0.95
    # Global gradient-norm clipping threshold, > 0 (0 zeroes every update, a negative one flips
    # it into gradient ascent); a large value leaves the gradients unclipped.
    c.optim.clip_norm = 1.0
    c.optim.ema_decay = 0.999  # EMA of parameters, exported for inference, in [0, 1)

    c.train = ml_collections.ConfigDict()
    c.train.steps = 10_000
    c.train.workdir = "runs/libero"  # checkpoints, metrics.jsonl, export/
    c.train.log_every = 50
    c.train.ckpt_every = 1000
    # Updates per jitted call (a lax.scan over that many batches): amortises the host's dispatch
    # of the state, which bounds a small model's step rate; cut short at log / checkpoint / eval
    # steps. Changes no number: the same updates in the same order.
    c.train.steps_per_call = 10
    c.train.keep_checkpoints = 2
    c.train.export = True  # write the inference bundle to workdir/export at the end
    # The first this many local devices (0: all of them), e.g. 1 for the one-device reference
    # run of a multi-device one at the same global batch (bench/loss_match.py).
    c.train.devices = 0
    c.train.mesh_data = -1  # devices on the data axis, >= 1 (-1: train.devices / mesh_fsdp)
    c.train.mesh_fsdp = 1  # devices on the fsdp axis (parameters sharded over it), >= 1

    c.eval = ml_collections.ConfigDict()
    # Evaluation during training (freqfm_jax/evaluation): MJX rollouts of the current EMA weights
    # on fixed initial states, logged to metrics.jsonl as eval/* next to the training metrics.
    c.eval.every = 0  # evaluate every this many steps (0: off); also after the last step if on
    c.eval.suites = ("spatial", "object", "goal", "long")  # suites evaluated (ten tasks each)
    c.eval.tasks = ()  # task ids to evaluate instead of whole suites (empty: all of eval.suites)
    c.eval.episodes_per_task = 5  # fixed initial states per task (<= 250)
    c.eval.split = "validation"  # "validation" or "test" initial states (keep test for the end)
    c.eval.guidance = ""  # "" (sampling.guidance), "none", "cfg" or "stb"; sampling.* scales
    c.eval.max_steps = 0  # control steps per episode (0: the registry's, 220 / 300)
    # Compile the evaluation's programs with XLA:GPU's deterministic ops, so that the same weights,
    # seeds and settings give the same episodes run after run, on one card and software stack
    # (evaluation/rollout.py; docs/decisions.md, "Reproducible evaluation"). No effect on a CPU.
    c.eval.deterministic = True
    # After training and export: the test evaluation of the exported bundle on eval.suites /
    # eval.tasks (as eval.py), written to workdir/eval/results.{md,json}. 0: skip.
    c.eval.final_episodes = 50  # test initial states per task (<= 250)
    # The initial states of the test evaluations (the final one, eval.py's, the paper tables'):
    # "registry", the test seeds' layouts (sim/layouts.py), or "libero", LIBERO's own 50 fixed
    # states of each task mapped onto our scenes (sim/libero_states.py; final_episodes <= 50).
    # Training's evaluations and the validation sweep keep the registry's validation states.
    c.eval.init_states = "registry"

    return c


def apply_model_preset(cfg, name: str) -> None:
    """Sets the model shape fields of `cfg` to MODEL_PRESETS[name] (in place)."""
    if name not in MODEL_PRESETS:
        raise ValueError(f"unknown model size {name!r}; choose one of {tuple(MODEL_PRESETS)}")
    for field, value in MODEL_PRESETS[name].items():
        cfg.model[field] = value


def apply_variant(config, variant: str | None = None):
    """Writes VARIANT_SWITCHES[variant] into config.flow.{coords, source, objective, p_drop} and
    config.sampling.guidance (variant defaults to config.variant; if given, config.variant is set
    too). Mutates and returns `config` (an ml_collections ConfigDict of default_config())."""
    name = config.variant if variant is None else variant
    if name not in VARIANT_SWITCHES:
        raise ValueError(f"variant {name!r} is not one of {VARIANTS}")
    switches = VARIANT_SWITCHES[name]
    config.variant = name
    config.flow.coords = switches["coords"]
    config.flow.source = switches["source"]
    config.flow.objective = switches["objective"]
    config.flow.p_drop = switches["p_drop"]
    config.sampling.guidance = switches["guidance"]
    return config


def _fail(field, msg):
    raise ValueError(f"config field '{field}': {msg}")


def _check_keys(cfg, ref, prefix=""):
    for key in cfg.keys():
        name = f"{prefix}{key}"
        if key not in ref:
            _fail(name, f"unknown field (known: {', '.join(sorted(ref.keys()))})")
        if isinstance(ref[key], ml_collections.ConfigDict):
            if not isinstance(cfg[key], (ml_collections.ConfigDict, dict)):
                _fail(name, "must be a group of fields")
            _check_keys(cfg[key], ref[key], name + ".")


def _one_of(cfg, field, options):
    value = cfg
    for part in field.split("."):
        value = value[part]
    if value not in options:
        _fail(field, f"{value!r} is not one of {options}")


# Float fields that may be infinite (every other float must be finite; NaN never is valid).
_INFINITE_ALLOWED = ("sampling.beta",)  # beta = inf is standard CFG


def _check_types(cfg, ref, prefix=""):
    """Every field of the type of its default: an int an int (not a float or a bool), a float a
    real number and finite, a bool a bool, a string a string, a tuple a tuple (or a JSON list)."""
    for key in ref.keys():
        name, default = f"{prefix}{key}", ref[key]
        if key not in cfg:
            continue  # an absent field keeps its default (older configs)
        value = cfg[key]
        if isinstance(default, ml_collections.ConfigDict):
            _check_types(value, default, name + ".")
        elif isinstance(default, bool):
            if not isinstance(value, (bool, np.bool_)):
                _fail(name, f"must be true or false, got {value!r}")
        elif isinstance(default, int):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                _fail(name, f"must be an integer, got {value!r}")
        elif isinstance(default, float):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
                _fail(name, f"must be a number, got {value!r}")
            if math.isnan(value) or (math.isinf(value) and name not in _INFINITE_ALLOWED):
                _fail(name, f"must be finite, got {value}")
        elif isinstance(default, str):
            if not isinstance(value, str):
                _fail(name, f"must be a string, got {value!r}")
        elif isinstance(default, tuple) and not isinstance(value, (tuple, list)):
            _fail(name, f"must be a tuple, got {value!r}")


def _in_range(cfg, field, low, high, *, low_open=False, high_open=False, why=""):
    group, name = field.split(".")
    value = cfg[group][name]
    if ((low is not None and (value <= low if low_open else value < low))
            or (high is not None and (value >= high if high_open else value > high))):
        interval = (f"{'(' if low_open else '['}{'-inf' if low is None else low}, "
                    f"{'inf' if high is None else high}{')' if high_open or high is None else ']'}")
        _fail(field, f"must lie in {interval}{why}, got {value}")


def validate(cfg) -> None:
    """Raises ValueError naming the first unknown or invalid field. Cheap: no JAX work."""
    _check_keys(cfg, default_config())
    _check_types(cfg, default_config())
    _one_of(cfg, "variant", VARIANTS)
    _one_of(cfg, "data.normalization", spectrum.NORMALIZATIONS)
    _one_of(cfg, "data.generator", ("mjx", "synthetic"))
    _one_of(cfg, "data.tokenizer", tuple(tokenizer_lib.KINDS))
    if cfg.data.tokenizer_path and not os.path.isfile(cfg.data.tokenizer_path):
        _fail("data.tokenizer_path", f"{cfg.data.tokenizer_path!r} is not a file")
    if cfg.model.get("init_from") and not os.path.isdir(cfg.model.init_from):
        _fail("model.init_from", f"{cfg.model.init_from!r} is not a directory (an openpi "
              "checkpoint's params dir, or the dir holding it)")
    _one_of(cfg, "model.backbone", action_expert.BACKBONES)
    _one_of(cfg, "model.observation", observation_lib.MODES)
    _one_of(cfg, "model.compute_dtype", action_expert.COMPUTE_DTYPES)
    _one_of(cfg, "model.remat", tuple(action_expert.REMAT_POLICIES))
    _one_of(cfg, "flow.coords", flow.COORDS)
    _one_of(cfg, "flow.source", flow.SOURCES)
    _one_of(cfg, "flow.objective", flow.OBJECTIVES)
    _one_of(cfg, "flow.time_sampling", flow.TIME_SAMPLINGS)
    _validate_sampling(cfg)
    if cfg.seed < 0:
        _fail("seed", f"must be >= 0 (it seeds numpy's data order too), got {cfg.seed}")
    if cfg.data.horizon < 2:
        _fail("data.horizon", f"H must be >= 2 for a DCT along the horizon, got {cfg.data.horizon}")
    for field in ("data.batch_size", "data.max_tokens", "model.depth", "model.num_heads",
                  "model.head_dim", "model.width", "model.mlp_dim", "model.expert_width",
                  "model.expert_mlp_dim", "model.image_size", "model.vision_width",
                  "model.vision_depth", "model.vision_mlp_dim", "model.vision_heads",
                  "model.vision_patch", "train.steps", "train.log_every",
                  "train.steps_per_call", "train.ckpt_every", "train.keep_checkpoints",
                  "data.demos_per_task"):
        group, name = field.split(".")
        if int(cfg[group][name]) < 1:
            _fail(field, f"must be a positive integer, got {cfg[group][name]}")
    kv_heads = int(cfg.model.num_kv_heads)
    if kv_heads < 0 or (kv_heads and int(cfg.model.num_heads) % kv_heads):
        _fail("model.num_kv_heads", f"must divide model.num_heads = {cfg.model.num_heads} "
              f"(0: num_heads), got {kv_heads}")
    if int(cfg.model.head_dim) % 2:
        _fail("model.head_dim", f"RoPE needs an even head_dim, got {cfg.model.head_dim}")
    if int(cfg.model.image_size) % int(cfg.model.vision_patch):
        _fail("model.image_size", f"must be a multiple of model.vision_patch = "
              f"{cfg.model.vision_patch}, got {cfg.model.image_size}")
    if int(cfg.model.vision_width) % int(cfg.model.vision_heads):
        _fail("model.vision_heads", f"must divide model.vision_width = "
              f"{cfg.model.vision_width}, got {cfg.model.vision_heads}")
    if not 0.0 <= cfg.flow.rho <= 1.0:
        _fail("flow.rho", f"rho must lie in [0, 1], got {cfg.flow.rho}")
    if not 0.0 <= cfg.flow.p_drop < 1.0:
        _fail("flow.p_drop", f"must lie in [0, 1), got {cfg.flow.p_drop}")
    if not cfg.flow.eps > 0:
        _fail("flow.eps", f"must be > 0, got {cfg.flow.eps}")
    _validate_optim(cfg)
    for suite in cfg.data.suites:
        if suite not in tasks_lib.SUITES:
            _fail("data.suites", f"unknown suite {suite!r} (built: {', '.join(tasks_lib.SUITES)})")
    _validate_eval(cfg)
    if int(cfg.train.devices) < 0:
        _fail("train.devices", f"must be >= 0 (0: all devices), got {cfg.train.devices}")
    if int(cfg.train.mesh_fsdp) < 1:
        _fail("train.mesh_fsdp", f"must be a positive integer (devices on the fsdp axis), got "
              f"{cfg.train.mesh_fsdp}")
    if int(cfg.train.mesh_data) != -1 and int(cfg.train.mesh_data) < 1:
        _fail("train.mesh_data", f"must be a positive integer or -1 (train.devices / "
              f"mesh_fsdp), got {cfg.train.mesh_data}")
    if embodiment.ACTION_DIM != len(embodiment.SMOOTH_DIMS):
        _fail("embodiment.SMOOTH_DIMS", "smooth mask length differs from ACTION_DIM")


def _validate_optim(cfg) -> None:
    _in_range(cfg, "optim.lr", 0.0, None, low_open=True)
    _in_range(cfg, "optim.log_scale_lr", 0.0, None, low_open=True)
    _in_range(cfg, "optim.clip_norm", 0.0, None, low_open=True,
              why=" (0 zeroes every update, a negative threshold ascends the gradient)")
    _in_range(cfg, "optim.b1", 0.0, 1.0, high_open=True)
    _in_range(cfg, "optim.b2", 0.0, 1.0, high_open=True)
    _in_range(cfg, "optim.weight_decay", 0.0, None)
    _in_range(cfg, "optim.end_lr_ratio", 0.0, 1.0)
    _in_range(cfg, "optim.ema_decay", 0.0, 1.0, high_open=True)
    if cfg.optim.warmup_steps < 0:
        _fail("optim.warmup_steps", f"must be >= 0, got {cfg.optim.warmup_steps}")
    if cfg.optim.warmup_steps > cfg.train.steps:
        _fail("optim.warmup_steps", f"{cfg.optim.warmup_steps} is longer than training "
              f"(train.steps = {cfg.train.steps}): the learning rate would never reach optim.lr")


def _validate_sampling(cfg) -> None:
    """The sampling group is a sampling.Guidance: its checks, reported field by field."""
    for field, name in (("guidance", "kind"), ("lambda0", "lambda0"), ("beta", "beta"),
                        ("num_steps", "num_steps")):
        try:
            sampling.Guidance(**{name: cfg.sampling[field]})
        except ValueError as e:
            _fail(f"sampling.{field}", str(e))


def _validate_eval(cfg) -> None:
    e = cfg.eval
    if int(e.every) < 0:
        _fail("eval.every", f"must be >= 0 (0: off), got {e.every}")
    for suite in e.suites:
        if suite not in tasks_lib.SUITES:
            _fail("eval.suites", f"unknown suite {suite!r} (built: {', '.join(tasks_lib.SUITES)})")
    if not e.suites and not e.tasks:
        _fail("eval.suites", "select at least one suite (or eval.tasks)")
    for t in e.tasks:  # the registry's range is checked by the evaluator
        if not isinstance(t, int) or isinstance(t, bool) or t < 0:
            _fail("eval.tasks", f"task ids must be integers >= 0, got {t!r}")
    if not 1 <= int(e.episodes_per_task) <= 250:
        _fail("eval.episodes_per_task", f"must be in [1, 250], got {e.episodes_per_task}")
    if not 0 <= e.final_episodes <= 250:
        _fail("eval.final_episodes", f"must be in [0, 250] (0: off), got {e.final_episodes}")
    if e.final_episodes and not cfg.train.export:
        _fail("eval.final_episodes", "the final evaluation reads the exported bundle; set "
              "train.export=True or eval.final_episodes=0")
    _one_of(cfg, "eval.split", tasks_lib.SPLITS)
    _one_of(cfg, "eval.guidance", ("",) + sampling.GUIDANCES)
    _one_of(cfg, "eval.init_states", libero_states.SOURCES)
    if e.init_states == "libero" and e.final_episodes > libero_states.NUM_INIT_STATES:
        _fail("eval.final_episodes", f"LIBERO ships {libero_states.NUM_INIT_STATES} initial "
              f"states per task (eval.init_states='libero'), got {e.final_episodes}")
    if int(e.max_steps) < 0:
        _fail("eval.max_steps", f"must be >= 0 (0: the registry's), got {e.max_steps}")


class OverrideError(ValueError):
    """A bad "field=value" override. The message starts with the field, so that a command line
    can prefix its own flag (`--set`, `--config.`)."""


_TRUE, _FALSE = ("true", "t", "yes", "1"), ("false", "f", "no", "0")
# Relative config paths not found in the working directory are looked up here, so that scripts
# run from anywhere find configs/.
_REPOSITORY = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load(path: str, arg: str | None = None, overrides=()) -> ml_collections.ConfigDict:
    """The validated, locked config of a config file's `get_config(arg)` with `overrides`.

    `path` is a file defining `get_config`, or `FILE:ARG` as on train.py's command line (then
    `arg` must be None); without an argument `get_config()` is called with none. Each override
    is "group.field=value", typed like the field's current value: bools take true/false, t/f,
    yes/no, 1/0 (any case; "False" is False), ints and floats their literals (inf, nan), strings
    the text as given, tuples a Python literal or a comma list ("0,4" -> (0, 4), "spatial,goal"
    -> ("spatial", "goal"), "" -> ()). Overrides apply in order, the last one of a field wins.
    Raises OverrideError for an unknown field or an unparsable value, ValueError for a missing
    file or an invalid config (`validate`)."""
    if ":" in path:
        if arg is not None:
            raise ValueError(f"config {path!r}: an argument both after ':' and as arg={arg!r}")
        path, arg = path.split(":", 1)
    module = _config_module(path)
    cfg = module.get_config() if arg is None else module.get_config(arg)
    for item in overrides:
        field, sep, text = item.partition("=")
        field = field.strip()
        if not sep or not field:
            raise OverrideError(f"expected FIELD=VALUE, got {item!r}")
        group, name = _field_group(cfg, field)
        value = parse_value(field, text, group[name])
        try:
            group[name] = value
        except TypeError as e:
            raise OverrideError(f"{field}={text}: {e}") from None
    validate(cfg)
    cfg.lock()  # fields can change, none can be added (a misspelt name fails)
    return cfg


def _config_module(path):
    """The config file as a module of its own (as ml_collections' config_flags loads it)."""
    full = os.path.abspath(path)
    if not os.path.exists(full) and not os.path.isabs(path):
        full = os.path.join(_REPOSITORY, path)
    if not os.path.isfile(full):
        raise ValueError(f"config file {path!r}: no such file")
    name = "_config_" + os.path.splitext(os.path.basename(full))[0]
    spec = importlib.util.spec_from_file_location(name, full)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"config file {path!r} defines no get_config(arg)")
    return module


def _field_group(cfg, field):
    """(the group holding `field`, the field's name in it); OverrideError unless it is a value."""
    *path, name = field.split(".")
    group = cfg
    for part in path:
        group = group.get(part) if isinstance(group, ml_collections.ConfigDict) else None
    if isinstance(group, ml_collections.ConfigDict) and isinstance(
            group.get(name), ml_collections.ConfigDict):
        raise OverrideError(f"{field}: a group of fields, not a value; set one of its fields "
                            f"({', '.join(sorted(group[name].keys()))})")
    if not isinstance(group, ml_collections.ConfigDict) or name not in group:
        where = ""
        if isinstance(group, ml_collections.ConfigDict):
            where = f"; {'.'.join(path) or 'the top level'} has {', '.join(sorted(group.keys()))}"
        raise OverrideError(f"{field}: unknown config field{where} (fields are documented in "
                            "freqfm_jax/config.py)")
    return group, name


def parse_value(field: str, text: str, old):
    """Override text -> a value of the type of the field's current value `old`."""
    try:
        if isinstance(old, bool):  # before int: bool is an int
            if text.strip().lower() in _TRUE:
                return True
            if text.strip().lower() in _FALSE:
                return False
            raise ValueError(f"expected true or false, got {text!r}")
        if isinstance(old, tuple):
            try:
                value = ast.literal_eval(text)
            except (ValueError, SyntaxError):
                value = text
            if isinstance(value, (list, tuple)):
                return tuple(value)
            if isinstance(value, str):
                return tuple(s.strip() for s in value.split(",") if s.strip())
            return (value,)
        if isinstance(old, int):
            return int(text)
        if isinstance(old, float):
            return float(text)
        if isinstance(old, str):
            return text
    except ValueError as e:
        raise OverrideError(f"{field}={text}: {e}") from None
    raise OverrideError(f"{field}: a {type(old).__name__} field cannot be set from text")
