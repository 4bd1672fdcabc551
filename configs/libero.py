"""The main experiment: a FreqFM (or paired-baseline) action expert on the LIBERO-like MJX suites.

    python train.py --config configs/libero.py            # FreqFM, pi0 backbone, small model
    python train.py --config configs/libero.py:temporal   # the paired temporal FM baseline
    python train.py --config configs/libero.py:freqfm,pi05
    python train.py --config configs/libero.py:freqfm,pi0,paper   # pi0's Gemma-2B + 300M shapes

The argument is `VARIANT[,BACKBONE[,SIZE]]` (an empty part keeps its default, e.g. `freqfm,,base`):
VARIANT is one of freqfm_jax.config.VARIANTS, BACKBONE `pi0` or `pi05`, SIZE a model size of
freqfm_jax.config.MODEL_PRESETS (`small`, the default; `base`; `paper`). Every field is documented
in freqfm_jax/config.py; override any on the command line (--config.train.steps=100).
"""
from freqfm_jax import config as config_lib


def get_config(arg: str = "freqfm"):
    parts = (arg or "freqfm").split(",")
    if len(parts) > 3:
        raise ValueError(f"config argument {arg!r}: expected VARIANT[,BACKBONE[,SIZE]]")
    variant, backbone, size = (parts + ["", ""])[:3]
    variant = variant or "freqfm"
    if variant not in config_lib.VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {config_lib.VARIANTS}")
    cfg = config_lib.default_config()
    cfg.variant = variant
    if backbone:
        cfg.model.backbone = backbone
    # the backbone's official normalisation, as the paper follows (docs/design.md §4)
    cfg.data.normalization = config_lib.BACKBONE_NORMALIZATION.get(cfg.model.backbone,
                                                                   cfg.data.normalization)
    size = size or config_lib.MODEL_PRESET_DEFAULT
    config_lib.apply_model_preset(cfg, size)
    config_lib.apply_variant(cfg)
    suffix = "" if size == config_lib.MODEL_PRESET_DEFAULT else f"_{size}"
    cfg.train.workdir = f"runs/libero_{variant}_{cfg.model.backbone}{suffix}"
    return cfg
