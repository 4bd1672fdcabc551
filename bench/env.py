"""MJX env throughput with a stand-in policy, and the compile time of a batched episode rollout.

    python bench/env.py [--envs 1024 4096] [--steps 100] [--scenes kitchen_table kitchen_goal]
        [--opt ls_iterations=2 ...] [--compile_workers 1]

The stand-in policy is a fixed random linear map of the proprio state plus noise (no network),
so the figure is the simulator's: control steps/s = envs x steps / wall time, each control step
being SUBSTEPS physics steps, IK included. `--opt NAME=VALUE` replaces a MuJoCo solver option
of physics.py (a field of mujoco.MjOption) for the run: with `bench/experts.py --opt` the same
setting's expert success, to weigh a solver setting's speed against its grasps. The programs
(one per scene and env count) compile in `--compile_workers` threads (default: all at once, so
that every scene fits one device call; the compile column is then each one's wall time among
the others), and are timed one at a time.
"""
import argparse
import concurrent.futures
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import jax_compat  # noqa: F401  (before flax)
import jax
import jax.numpy as jnp

from bench import common
from freqfm_jax import embodiment
from freqfm_jax.sim import batching, env as env_lib
from freqfm_jax.sim import physics
from freqfm_jax.sim import rollout as sim_rollout


def make_rollout(env, num_steps):
    weights = 0.3 * jax.random.normal(jax.random.key(7), (embodiment.STATE_DIM,
                                                           embodiment.ACTION_DIM))

    def rollout(rng, task_ids):
        n = task_ids.shape[0]
        state = batching.map_envs(env.reset)(jax.random.split(rng, n), task_ids)

        def body(state, key):
            noise = 0.3 * jax.random.normal(key, (n, embodiment.ACTION_DIM))
            action = jnp.tanh(state.obs["state"] @ weights + noise)
            return batching.map_envs(env.step)(state, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(rng, num_steps))
        return state.success.mean(), state.info["diverged"].mean()

    return jax.jit(rollout)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--envs", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--compile_workers", type=int, default=None,
                   help="programs compiled at once (default: all)")
    args, options = common.parse_env_args(p)
    envs = {scene: env_lib.Env(scene, physics_options=options) for scene in args.scenes}
    jobs = [(scene, n) for scene in args.scenes for n in args.envs]

    def build(job):
        scene, n = job
        env = envs[scene]
        task_ids = jnp.resize(jnp.asarray(env.task_ids, jnp.int32), (n,))
        t0 = time.perf_counter()
        with sim_rollout.TRACE_LOCK:  # tracing takes turns; the XLA compiles overlap
            lowered = make_rollout(env, args.steps).lower(jax.random.key(0), task_ids)
        return task_ids, lowered.compile(), time.perf_counter() - t0
    with concurrent.futures.ThreadPoolExecutor(args.compile_workers or len(jobs)) as pool:
        built = list(pool.map(build, jobs))
    rows = []
    for (scene, n), (task_ids, compiled, compile_s) in zip(jobs, built):
        jax.block_until_ready(compiled(jax.random.key(1), task_ids))
        med, _ = common.time_fn(compiled, jax.random.key(2), task_ids, warmup=0, repeats=3)
        _, diverged = compiled(jax.random.key(3), task_ids)
        rows.append([scene, envs[scene].model.nv, n, args.steps, f"{compile_s:.1f}",
                     f"{med:.2f}", f"{n * args.steps / med:,.0f}", f"{float(diverged):.3f}"])
        print(rows[-1], flush=True)
    common.print_table(
        f"MJX env, stand-in linear policy, {physics.SUBSTEPS} substeps of {physics.TIMESTEP} s"
        f"{common.options_label(options)}, {common.device_name()}",
        ["scene", "nv", "envs", "steps", "compile s", "rollout s", "control steps/s",
         "diverged"], rows)


if __name__ == "__main__":
    main()
