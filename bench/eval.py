"""Evaluation wall time: every built task (or --suites) x N episodes, policy in the loop, compile
included.

    python bench/eval.py [--episodes 50] [--suites spatial,goal] [--guidance stb] [--bundle DIR]
        [--set model.observation=pixels ...] [--perturb all] [--compile_cache DIR]
        [--option NAME=VALUE ... | --option none] [--nondeterministic]

Without --bundle, the default model of configs/libero.py (with --set) is exported at its
initialisation with the synthetic dataset's statistics, so the figure is the evaluation's, not a
policy's: an untrained policy succeeds nowhere, every episode runs its full horizon (the slowest
case). `--perturb` adds the robustness levels (eval.py's option) after the plain evaluation, as
eval.py runs them. Reports per scene the
reset + compile time and the rollout time, and control steps per second with the policy sampling
a 10-step chunk every 5 steps (executed env steps / rollout seconds). Without --compile_cache
every program compiles (the cold figure); run twice with the same --compile_cache DIR for the
figure a user sees from the second evaluation on (eval.py keeps the cache by default).
`--option` compiles the rollout programs with these XLA options instead of the backend's
`rollout.COMPILER_OPTIONS` (`none`: with none); `rollout.DETERMINISTIC_OPTIONS` are added unless
--nondeterministic (eval.deterministic=False, as figures measured before that option).
"""
import argparse
import os
import re
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import jax_compat  # noqa: F401  (before flax)
import jax
from bench import common
from freqfm_jax import config as config_lib
from freqfm_jax import sampling


def untrained_bundle(workdir: str, overrides=()) -> str:
    """The default model at its initialisation, exported with the synthetic dataset's statistics:
    no train step is compiled (for the pixel model, most of a minute on the GPU)."""
    from freqfm_jax import bundle
    from freqfm_jax.train import checkpoint, loop

    cfg = config_lib.load("configs/libero.py", "freqfm", overrides)
    cfg.data.dir = os.path.join(workdir, "data")
    cfg.data.generator = "synthetic"
    cfg.data.name = "libero_mjx_synthetic"
    cfg.data.batch_size = 8
    cfg.eval.final_episodes = 0
    run = loop.prepare_run(cfg)
    return bundle.write(os.path.join(workdir, "export"), run["state"].ema["model"],
                        checkpoint.config_to_json(cfg), run["data"].stats,
                        run["tokenizer"].files)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--guidance", default="stb", choices=sampling.GUIDANCES)
    p.add_argument("--bundle", default=None)
    p.add_argument("--suites", default=None, help="comma list (default: every built suite)")
    p.add_argument("--set", action="append", default=[],
                   help="group.field=value for the untrained bundle's config")
    p.add_argument("--perturb", default=None, help="robustness levels FAMILY[:LEVEL] or all")
    p.add_argument("--compile_cache", default="",
                   help="JAX persistent compilation cache directory ('' : off, a cold run)")
    p.add_argument("--option", action="append", default=None, metavar="NAME=VALUE",
                   help="XLA option for the rollout programs instead of rollout.COMPILER_OPTIONS "
                        "(repeatable; 'none': no options)")
    p.add_argument("--nondeterministic", action="store_true",
                   help="compile without rollout.DETERMINISTIC_OPTIONS (eval.deterministic=False)")
    args = p.parse_args()
    deterministic = not args.nondeterministic
    if args.compile_cache:
        from freqfm_jax import compile_cache

        compile_cache.enable(args.compile_cache)
    from freqfm_jax.evaluation import pipeline, rollout

    if args.option is not None:
        rollout.COMPILER_OPTIONS[jax.default_backend()] = dict(
            common.parse_option(o) for o in args.option if o != "none")
    print(f"rollout compiler options: {rollout.compiler_options(deterministic)}")

    if args.bundle and args.set:
        raise ValueError("--set configures the untrained bundle: leave it out with --bundle")
    bundle = args.bundle or untrained_bundle(tempfile.mkdtemp(), args.set)
    events = []

    def log(message):
        events.append((time.perf_counter(), message))
        print(message, flush=True)

    t0 = time.perf_counter()
    suites = tuple(args.suites.split(",")) if args.suites else None
    result = pipeline.run(bundle, suites=suites, episodes=args.episodes, guidance=args.guidance,
                          log=log, deterministic=deterministic, perturb=args.perturb)
    wall = time.perf_counter() - t0
    rows = []  # the plain evaluation's scenes, in the order they became ready
    for t, m in events:
        found = re.match(r"\[eval\] (\w+): reset ", m)
        if found and found.group(1) not in [scene for scene, _ in rows]:
            scene = found.group(1)
            at = {key: next(t for t, m in events if m.startswith(f"[eval] {scene}: {key}"))
                  for key in ("reset", "ready", "running", "done")}
            rows.append((scene, at))
    summary = result["summary"]
    executed = sum(r["episodes"] * r["mean_length"] for r in summary["tasks"])
    # The time any rollout was running: scenes run in threads on a GPU, so their rollout
    # intervals may overlap and a plain sum would count the overlap twice.
    rollout_s, covered_to = 0.0, float("-inf")
    for start, end in sorted((at["running"], at["done"]) for _, at in rows):
        rollout_s += max(0.0, end - max(start, covered_to))
        covered_to = max(covered_to, end)
    def seconds(scene, pattern):  # a figure rollout's log line states, or "-"
        for _, m in events:
            found = m.startswith(f"[eval] {scene}:") and re.search(pattern, m)
            if found:
                return found.group(1)
        return "-"
    common.print_table(
        "evaluation by scene (trace + lower and XLA compile run in a thread while the reset runs)",
        ["scene", "env build s", "reset + compile s", "waited to trace s", "trace + lower s",
         "XLA compile s", "reset s", "rollout s"],
        [[scene, seconds(scene, r"env built in ([\d.]+) s"), f"{at['ready'] - at['reset']:.1f}",
          seconds(scene, r"waited ([\d.]+) s to trace"),
          seconds(scene, r"trace \+ lower ([\d.]+) s"),
          seconds(scene, r"XLA compile ([\d.]+) s"),
          seconds(scene, r"reset ([\d.]+) s alongside"), f"{at['done'] - at['running']:.1f}"]
         for scene, at in rows])
    if args.perturb:
        from freqfm_jax.evaluation import robustness

        print("\n" + robustness.markdown(result["robustness"]))
    print(f"\n{common.device_name()}: {len(summary['tasks'])} tasks x {args.episodes} episodes "
          f"({args.guidance}{', perturbations ' + args.perturb if args.perturb else ''}), "
          f"wall {wall:.1f} s including bundle load, compile and reports; "
          f"{executed:.0f} env steps executed (plain evaluation), "
          f"{executed / rollout_s:,.0f} control steps/s "
          f"with the policy in the loop; success {summary['overall']['success_rate']:.1%}")


if __name__ == "__main__":
    main()
