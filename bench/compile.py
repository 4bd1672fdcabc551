"""Where a scene's compile time goes: Python tracing, lowering, and XLA's own trace scopes.

    python bench/compile.py [--program step|eval] [--scene kitchen_goal] [--envs 500] [--top 30]
        [--option xla_gpu_autotune_level=0 ...] [--run]

`--program step` (default): the batched `Env.step` (IK, SUBSTEPS MJX steps, predicates), most of
an evaluation program (bench/RESULTS.md, "Where a scene's compile goes"). `--program eval`: the
scene's whole evaluation program (`freqfm_jax.evaluation.rollout.make_program`: the default
model's untrained bundle sampling STB-CFG chunks, the wait steps, the env step, under
`lax.scan`), as `bench/eval.py` compiles it. Each is traced, lowered and compiled for `--envs`
envs (episodes), the compile under `jax.profiler.trace`; the script prints the compiler's
host-side trace events (HLO passes, LLVM / PTX code generation, autotuning: whatever XLA
annotates) by total time. Events nest, so shares of
different rows overlap; a row's "calls" says how often the scope ran. Set XLA_FLAGS to compare
compiler settings, one fresh process per setting (no compilation cache is used here), or
`--option NAME=VALUE` to pass XLA options to this one compile (`Lowered.compile(compiler_options)`,
what an evaluation-only setting would use). `--run` then runs the compiled program once on reset
states and times it, so a setting's compile saving can be weighed against its run time.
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

    policy = policy_lib.load(untrained_bundle(tempfile.mkdtemp()))
    agent = agents.policy_agent(policy, policy.guidance.replace(kind="stb"))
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
    p.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                   help="XLA compiler option for this compile (repeatable)")
    p.add_argument("--run", action="store_true",
                   help="run the compiled program once on reset states and time it")
    args = p.parse_args()
    options = dict(common.parse_option(o) for o in args.option)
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
        compiled = lowered.compile(compiler_options=options or None)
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
    ran = ""
    if args.run:
        real = jax.block_until_ready(reset(rngs, ids))
        if args.program == "step":
            run_args, steps = (real, jnp.zeros(fn_args[1].shape, fn_args[1].dtype)), 1
        else:
            run_args, steps = (fn_args[0], real) + fn_args[2:], int(fn_args[-1].max())
        jax.block_until_ready(compiled(*run_args))  # first run: buffers, autotuned kernels loaded
        t2 = time.perf_counter()
        jax.block_until_ready(compiled(*run_args))
        run_s = time.perf_counter() - t2
        ran = (f"; run {run_s:.2f} s = {args.envs * steps / run_s:,.0f} control steps/s "
               f"({steps} steps x {args.envs} envs)")
    print(f"\n{common.device_name()}: {args.scene} {what} x {args.envs} envs, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, options {options}: trace "
          f"{trace_s:.1f} s, lower {lower_s:.1f} s, compile {compile_s:.1f} s, {hlo_lines} "
          f"optimised HLO lines{ran}; trace in {trace_dir}")


if __name__ == "__main__":
    main()
