"""Where a scene's compile time goes: Python tracing, lowering, and XLA's own trace scopes.

    python bench/compile.py [--program step|eval] [--scene kitchen_goal] [--envs 500] [--top 30]

`--program step` (default): the batched `Env.step` (IK, SUBSTEPS MJX steps, predicates), most of
an evaluation program (bench/RESULTS.md, "Where a scene's compile goes"). `--program eval`: the
scene's whole evaluation program (`freqfm_jax.evaluation.rollout.make_program`: the default
model's untrained bundle sampling STB-CFG chunks, the wait steps, the env step, under
`lax.scan`), as `bench/eval.py` compiles it. Each is traced, lowered and compiled for `--envs`
envs (episodes), the compile under `jax.profiler.trace`; the script prints the compiler's
host-side trace events (HLO passes, LLVM / PTX code generation, autotuning: whatever XLA
annotates) by total time. Events nest, so shares of
different rows overlap; a row's "calls" says how often the scope ran. Set XLA_FLAGS to compare
compiler settings, one fresh process per setting (no compilation cache is used here).
"""
import argparse
import collections
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import jax_compat  # noqa: F401  (before flax)
import jax
import jax.numpy as jnp

from bench import common
from freqfm_jax import embodiment
from freqfm_jax.sim import batching, env as env_lib


def host_events(trace_dir):
    """Host-side complete events of the newest trace under trace_dir -> [(name, us)]."""
    # "$file:line fn" events are JAX's Python frames around the call, not compiler work.
    return [(e["name"], e.get("dur", 0.0)) for e in common.trace_events(trace_dir, device=False)
            if not e["name"].startswith("$")]


def eval_program(env, states, ids, rngs):
    """The scene's evaluation program and its arguments, as rollout.rollout_scene builds them."""
    from bench.eval import untrained_bundle
    from freqfm_jax import policy as policy_lib
    from freqfm_jax.evaluation import agents, rollout

    agent = agents.policy_agent(policy_lib.load(untrained_bundle(tempfile.mkdtemp())), "stb")
    limits = rollout.episode_limits(ids, None, rollout.NUM_WAIT_STEPS)
    fn = rollout.make_program(env, agent, int(limits.max()), rollout.NUM_WAIT_STEPS, ())
    return fn, (agent.params, states, ids, rngs, jnp.asarray(limits))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--program", default="step", choices=["step", "eval"])
    p.add_argument("--scene", default="kitchen_goal")
    p.add_argument("--envs", type=int, default=500)
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--trace", default="", help="trace directory (default: a temporary one)")
    args = p.parse_args()
    env = env_lib.Env(args.scene)
    ids = jnp.resize(jnp.asarray(env.task_ids, jnp.int32), (args.envs,))
    rngs = jax.random.split(jax.random.key(0), args.envs)
    reset = jax.jit(batching.map_envs(env.reset))
    states = jax.eval_shape(reset, rngs, ids)
    if args.program == "step":
        fn = jax.jit(batching.map_envs(env.step))
        fn_args = (states, jax.ShapeDtypeStruct((args.envs, embodiment.ACTION_DIM), jnp.float32))
    else:
        fn, fn_args = eval_program(env, states, ids, rngs)
    t0 = time.perf_counter()
    traced = fn.trace(*fn_args)
    trace_s = time.perf_counter() - t0
    lowered = traced.lower()
    lower_s = time.perf_counter() - t0 - trace_s
    trace_dir = args.trace or tempfile.mkdtemp(prefix="compile_trace_")
    with jax.profiler.trace(trace_dir):
        t1 = time.perf_counter()
        compiled = lowered.compile()
        compile_s = time.perf_counter() - t1
    hlo_lines = compiled.as_text().count("\n")
    totals, counts = collections.Counter(), collections.Counter()
    for name, us in host_events(trace_dir):
        totals[name] += us
        counts[name] += 1
    rows = [[name[:80], counts[name], f"{us / 1e6:.2f}", f"{100 * us / 1e6 / compile_s:.1f}%"]
            for name, us in totals.most_common(args.top)]
    common.print_table(f"host trace scopes during the compile (nested; share of {compile_s:.1f} s)",
                       ["scope", "calls", "s", "share"], rows)
    what = "batched Env.step" if args.program == "step" else "evaluation program"
    print(f"\n{common.device_name()}: {args.scene} {what} x {args.envs} envs, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}: trace {trace_s:.1f} s, "
          f"lower {lower_s:.1f} s, compile "
          f"{compile_s:.1f} s, {hlo_lines} optimised HLO lines; trace in {trace_dir}")


if __name__ == "__main__":
    main()
