"""Where the MJX env step's GPU time goes: one batched control step traced, kernels aggregated by
the innermost MJX stage (jax.named_scope) of their HLO instruction: collision, solve, crb, ...

    python bench/profile_env.py [--envs 4096] [--scene kitchen_table] [--calls 3]

Times the jitted vmapped `Env.step` (one 20 Hz control step = SUBSTEPS physics steps, IK
included) from states a few stand-in-policy steps after reset, then traces `--calls` of it.
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import jax_compat  # noqa: F401  (before flax)
import jax
import jax.numpy as jnp
from mujoco.mjx._src import collision_driver, constraint, smooth

from bench import common
from freqfm_jax import embodiment
from freqfm_jax.sim import batching, env as env_lib, physics

# MJX names its forward stages (fwd_position, ..., solve); name the costly parts of fwd_position
# too, so the table splits collision from kinematics and the mass matrix.
_NAMED = [(collision_driver, "collision"), (constraint, "make_constraint"),
          (smooth, "kinematics"), (smooth, "com_pos"), (smooth, "crb"), (smooth, "factor_m"),
          (smooth, "transmission")]
SCOPES = ("step", "forward", "fwd_position", "fwd_velocity", "fwd_actuation",
          "fwd_acceleration", "solve", "implicit", "euler") + tuple(n for _, n in _NAMED)


def _name_mjx_stages():
    for module, name in _NAMED:
        fn = getattr(module, name)

        def named(*a, _fn=fn, _name=name, **k):
            with jax.named_scope(_name):
                return _fn(*a, **k)
        setattr(module, name, named)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--envs", type=int, default=4096)
    p.add_argument("--scene", default="kitchen_table")
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--top", type=int, default=20)
    p.add_argument("--out", default="/tmp/freqfm_env_trace")
    args = p.parse_args()
    _name_mjx_stages()
    env = env_lib.Env(args.scene)
    task_ids = jnp.resize(jnp.asarray(env.task_ids, jnp.int32), (args.envs,))
    reset = jax.jit(batching.map_envs(env.reset))
    step = jax.jit(batching.map_envs(env.step))
    state = reset(jax.random.split(jax.random.key(0), args.envs), task_ids)
    action = 0.3 * jax.random.normal(jax.random.key(1), (args.envs, embodiment.ACTION_DIM))
    t0 = time.perf_counter()
    lowered = step.lower(state, action)
    compiled = lowered.compile()
    print(f"step compile {time.perf_counter() - t0:.1f} s", flush=True)
    for _ in range(5):  # leave the reset pose: contacts and gripper motion as in a rollout
        state = compiled(state, action)
    med, _ = common.time_fn(compiled, state, action, warmup=2, repeats=10)
    print(f"{common.device_name()}: {args.scene}, {args.envs} envs, {physics.SUBSTEPS} substeps "
          f"of {physics.TIMESTEP} s: {med * 1e3:.2f} ms per control step = "
          f"{args.envs / med:,.0f} control steps/s", flush=True)
    jax.profiler.start_trace(args.out, create_perfetto_trace=True)
    s = state
    for _ in range(args.calls):
        s = compiled(s, action)
    jax.block_until_ready(s)
    jax.profiler.stop_trace()
    hlo = compiled.as_text()
    with open(os.path.join(args.out, "step.hlo.txt"), "w") as f:  # to re-map kernels offline
        f.write(hlo)
    common.kernel_table(args.out, args.top, hlo, SCOPES)


if __name__ == "__main__":
    main()
