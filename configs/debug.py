"""A tiny config that trains, checkpoints, resumes and exports in about a minute on a CPU.

Same schema and code path as configs/libero.py; only sizes shrink. With data.dir pointing at an
existing dataset it trains on it; the default builds a small synthetic RLDS dataset (no MJX) so
the training path can be exercised anywhere.
"""
from configs import libero


def get_config(arg: str = "freqfm"):
    cfg = libero.get_config(arg)
    cfg.data.dir = "data_cache/debug"
    cfg.data.name = "libero_mjx_synthetic"
    cfg.data.generator = "synthetic"
    cfg.data.batch_size = 32
    cfg.model.depth = 2
    cfg.model.num_heads = 2
    cfg.model.head_dim = 16
    cfg.model.width = 64
    cfg.model.mlp_dim = 128
    cfg.model.expert_width = 32
    cfg.model.expert_mlp_dim = 64
    # Pixel modes (--config.model.observation=pixels): 32 x 32 cameras, a one-block ViT.
    cfg.model.image_size = 32
    cfg.model.vision_patch = 8
    cfg.model.vision_width = 32
    cfg.model.vision_depth = 1
    cfg.model.vision_mlp_dim = 64
    cfg.model.vision_heads = 2
    cfg.model.compute_dtype = "float32"
    cfg.optim.lr = 1e-3
    cfg.optim.warmup_steps = 20
    cfg.optim.log_scale_lr = 0.1  # s reaches log E[l_bar] within 200 steps (bench/log_scale.py)
    cfg.train.steps = 200
    cfg.train.log_every = 20
    cfg.train.ckpt_every = 100
    cfg.train.workdir = f"runs/debug_{cfg.variant}"
    cfg.eval.final_episodes = 0  # synthetic data: no MJX evaluation unless asked for
    return cfg
