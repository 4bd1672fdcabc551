"""Does data-parallel training follow the one-device run? Trains configs/libero.py twice in one
process at the same global batch, seed and data order: on all local devices, then on the first
one (train.devices=1), and compares the logged losses step by step.

    python bench/loss_match.py --out /tmp/loss_match [--steps 500] [--log_every 10]
        [--variant freqfm] [--set data.dir=... --set train.mesh_fsdp=2 ...]

Writes OUT/devices_{n}/ (each run's workdir: metrics.jsonl, checkpoints), OUT/loss_match.png (both
curves and their relative difference) and OUT/loss_match.json, and prints the table. The two runs
differ only in how XLA splits the batch and its reductions, so the curves agree to float rounding
at first; over many steps the rounding grows as in any two runs of different reduction order.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import jax_compat  # noqa: F401  (before flax)
import jax
import numpy as np

from bench import common
from freqfm_jax import compile_cache
from freqfm_jax import config as config_lib
from freqfm_jax.train import logging as log_lib, loop


def train_on(devices, args):
    """Trains on the first `devices` local devices (0: all); returns {step: loss}."""
    cfg = config_lib.load(args.config, args.variant, args.set)
    cfg.train.devices = devices
    cfg.train.steps = args.steps
    cfg.train.log_every = args.log_every
    cfg.train.ckpt_every = args.steps  # one checkpoint, at the end
    cfg.train.export = False
    cfg.eval.every = 0
    cfg.eval.final_episodes = 0
    n = devices or len(jax.devices())
    cfg.train.workdir = os.path.join(args.out, f"devices_{n}")
    if os.path.exists(cfg.train.workdir):
        raise SystemExit(f"{cfg.train.workdir} exists: choose another --out (runs are not resumed)")
    print(f"training {args.steps} steps on {n} device(s), batch {cfg.data.batch_size}",
          flush=True)
    loop.train(cfg)
    return n, {r["step"]: r["loss"] for r in log_lib.read_metrics(cfg.train.workdir) if "loss" in r}


def plot(steps, many, one, rel, n, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True,
                                      gridspec_kw={"height_ratios": [2, 1]})
    top.plot(steps, one, label="1 device", lw=2.5, alpha=0.6)
    top.plot(steps, many, label=f"{n} devices", lw=1, ls="--")
    top.set_yscale("log")
    top.set_ylabel("training loss")
    top.legend()
    bottom.plot(steps, rel)
    bottom.set_yscale("log")
    bottom.set_ylabel("|relative difference|")
    bottom.set_xlabel("step")
    fig.suptitle(f"same global batch on {n} devices and on 1 ({common.device_name()})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default="configs/libero.py")
    p.add_argument("--variant", default="freqfm", help="the config's argument, e.g. freqfm,pi05")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--log_every", type=int, default=10)
    p.add_argument("--out", required=True)
    p.add_argument("--set", action="append", default=[], help="group.field=value override")
    args = p.parse_args()
    if len(jax.devices()) < 2:
        raise SystemExit(f"one {jax.devices()[0].platform} device only: nothing to compare (on a "
                         "CPU, XLA_FLAGS=--xla_force_host_platform_device_count=8)")
    compile_cache.enable()
    n, many = train_on(0, args)
    _, one = train_on(1, args)
    steps = np.array(sorted(set(many) & set(one)))
    a, b = np.array([many[s] for s in steps]), np.array([one[s] for s in steps])
    rel = np.abs(a - b) / np.abs(b)
    plot(steps, a, b, rel, n, os.path.join(args.out, "loss_match.png"))
    every = max(1, len(steps) // 10)
    common.print_table(
        f"loss on {n} devices against 1, same global batch, {args.variant}, "
        f"{common.device_name()}, jax {jax.__version__} {' '.join(args.set)}",
        ["step", "loss, 1 device", f"loss, {n} devices", "relative difference"],
        [[str(s), f"{y:.6f}", f"{x:.6f}", f"{r:.1e}"]
         for s, x, y, r in list(zip(steps, a, b, rel))[::every]])
    summary = {"devices": n, "steps": steps.tolist(), "loss_many": a.tolist(),
               "loss_one": b.tolist(), "max_relative_difference": float(rel.max()),
               "first_step_relative_difference": float(rel[0]),
               "final_loss_ratio": float(a[-1] / b[-1])}
    common.write_json(os.path.join(args.out, "loss_match.json"), summary)
    print(f"\nmax relative difference {rel.max():.1e} (first logged step {rel[0]:.1e}); "
          f"final loss {a[-1]:.5f} on {n} devices, {b[-1]:.5f} on 1")


if __name__ == "__main__":
    main()
