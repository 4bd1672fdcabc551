"""Does s[k,d] reach its inner optimum s* = log E[l_bar] (eq. adaptive_loss)? A fixed velocity
field (a fixed error distribution per coefficient, E[l_bar] log-spaced over 1e-3..1) fed through
flow.flow_loss and the real optimizer for the debug (200 steps) and the LIBERO (10,000 steps)
schedules, at several optim.log_scale_lr; and the closed form s = log EMA(l_bar) beside it.

    python bench/log_scale.py [--lrs 2.5e-4,1e-3,0.01,0.03,0.1] [--batch 32]

Prints, per schedule and lr: the first step where max |s - s*| over the smooth (k, d) is below
0.25 (exp(-s) within 28% of 1 / E[l_bar] everywhere), the final max |s - s*|, and the rms of
s - s* over the last 20% of the run.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import jax.numpy as jnp
import numpy as np

from freqfm_jax import config as config_lib
from freqfm_jax import embodiment, flow
from freqfm_jax.train import optimizer as optimizer_lib

H, D = 10, embodiment.ACTION_DIM
SPEC = flow.FlowSpec()
MASK = np.asarray(embodiment.SMOOTH_DIMS, bool)


def target_mean_lbar():
    """E[l_bar] [H, D]: log-spaced over 1e-3..1 across the smooth coefficients."""
    return np.logspace(-3, 0, H * D).reshape(H, D).astype(np.float32)


def fixed_field(power):
    """err(key, batch) [B, H, D]: Gaussian errors with E[l_bar] = target_mean_lbar(), each example
    scaled by a random factor (as the error varies with t) so a batch mean is noisy."""
    denom = (power + SPEC.eps) ** SPEC.rho
    sigma = np.sqrt(target_mean_lbar() * np.where(MASK, denom, 1.0))

    def err(key, batch):
        k1, k2 = jax.random.split(key)
        scale = jnp.sqrt(jax.random.exponential(k1, (batch, 1, 1)))  # E[scale²] = 1
        return sigma * scale * jax.random.normal(k2, (batch, H, D))

    return err


def run(optim_cfg, steps, batch, seed=0):
    """s after each step of the real optimizer on a fixed field: [steps, H, D]."""
    power = np.logspace(0, -4, H)[:, None] * np.ones((1, D), np.float32)
    err = fixed_field(power)
    tx = optimizer_lib.make_optimizer(optim_cfg, steps)
    params = {"model": {"w": jnp.zeros((2, 2))}, optimizer_lib.LOG_SCALE_KEY: jnp.zeros((H, D))}

    def step(carry, key):
        params, opt_state = carry
        e = err(key, batch)

        def loss(p):
            return flow.flow_loss(e, jnp.zeros_like(e), power, p[optimizer_lib.LOG_SCALE_KEY],
                                  SPEC, MASK)[0] + jnp.sum(p["model"]["w"] ** 2)

        grads = jax.grad(loss)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = jax.tree.map(lambda a, b: a + b, params, updates)
        return (params, opt_state), params[optimizer_lib.LOG_SCALE_KEY]

    keys = jax.random.split(jax.random.key(seed), steps)
    _, s = jax.jit(lambda c, k: jax.lax.scan(step, c, k))((params, tx.init(params)), keys)
    return np.asarray(s)


def ema_closed_form(steps, batch, decay, seed=0):
    """s = log of a bias-corrected EMA of the batch mean of l_bar: [steps, H, D]."""
    power = np.logspace(0, -4, H)[:, None] * np.ones((1, D), np.float32)
    err = fixed_field(power)
    denom = np.where(MASK, (power + SPEC.eps) ** SPEC.rho, 1.0)
    out, ema = [], np.zeros((H, D))
    for i, key in enumerate(jax.random.split(jax.random.key(seed), steps)):
        lbar = np.asarray((err(key, batch) ** 2).mean(0)) / denom
        ema = decay * ema + (1 - decay) * lbar
        out.append(np.log(ema / (1 - decay ** (i + 1))))
    return np.asarray(out)


def summary(s):
    dev = np.abs(s - np.log(target_mean_lbar()))[:, :, MASK].reshape(len(s), -1)
    worst = dev.max(axis=1)
    hit = np.flatnonzero(worst < 0.25)
    tail = s[int(0.8 * len(s)):] - np.log(target_mean_lbar())
    return (int(hit[0]) + 1 if hit.size else None, float(worst[-1]),
            float(np.sqrt(np.mean(tail[:, :, MASK] ** 2))))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--lrs", default="2.5e-4,1e-3,0.01,0.03,0.1")
    p.add_argument("--batch", type=int, default=32)
    args = p.parse_args()
    schedules = {"debug": (200, 20, 1e-3), "libero": (10_000, 500, 2.5e-4)}
    print(f"batch {args.batch}; s* over [{np.log(1e-3):.2f}, 0]")
    print("schedule  log_scale_lr  first step max|s-s*|<0.25 final max|s-s*|  tail rms")
    for name, (steps, warmup, lr) in schedules.items():
        for lr_s in [float(x) for x in args.lrs.split(",")]:
            cfg = config_lib.default_config().optim
            cfg.lr, cfg.warmup_steps, cfg.log_scale_lr = lr, warmup, lr_s
            hit, final, rms = summary(run(cfg, steps, args.batch))
            print(f"{name:8s}  {lr_s:12.4g}  {str(hit):>25s}  {final:15.3f}  {rms:8.3f}")
        for decay in (0.9, 0.99):
            hit, final, rms = summary(ema_closed_form(min(steps, 2000), args.batch, decay))
            print(f"{name:8s}  EMA {decay:<8g}  {str(hit):>25s}  {final:15.3f}  {rms:8.3f}")


if __name__ == "__main__":
    main()
