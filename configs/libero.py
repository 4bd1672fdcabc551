"""The main experiment: a FreqFM (or paired-baseline) action expert on the LIBERO-like MJX suites.

    python train.py --config configs/libero.py            # FreqFM, pi0 backbone
    python train.py --config configs/libero.py:temporal   # the paired temporal FM baseline
    python train.py --config configs/libero.py:freqfm,pi05

The argument is `VARIANT[,BACKBONE]`; VARIANT is one of freqfm_jax.config.VARIANTS. Every field is
documented in freqfm_jax/config.py; override any on the command line (--config.train.steps=100).
"""
from freqfm_jax import config as config_lib
from freqfm_jax import flow


def get_config(arg: str = "freqfm"):
    parts = [p for p in (arg or "freqfm").split(",") if p]
    variant = parts[0]
    if variant not in config_lib.VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {config_lib.VARIANTS}")
    cfg = config_lib.default_config()
    cfg.variant = variant
    if len(parts) > 1:
        cfg.model.backbone = parts[1]
    flow.apply_variant(cfg)
    cfg.train.workdir = f"runs/libero_{variant}_{cfg.model.backbone}"
    return cfg
