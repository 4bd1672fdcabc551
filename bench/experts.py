"""Scripted-expert success rate per task (before filtering), batched on device, one program a scene.

    python bench/experts.py [--seeds 16] [--scenes living_room_floor] [--suites object]
                            [--opt ls_iterations=2 ...] [--init_states libero]
    python bench/experts.py --eval [--seeds 50] [--init_states libero] [--out DIR]

For each failed episode the expert's phase at the end says which skill stage it stalled in.
`--opt NAME=VALUE` replaces a MuJoCo solver option of physics.py, as in bench/env.py.
`--init_states libero` starts episode b of a task from LIBERO's own initial state b
(sim/libero_states.py; --seeds <= 50) instead of demo seed b's layout (the seed still keys the
expert's noise). `--eval` runs the evaluation protocol instead of the demonstrations' (wait
steps, a stop at the first success; the test seeds; evaluation/pipeline.run_expert), the
experts' ceiling a policy's evaluation on the same states is read against.
"""
import argparse
import collections
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import jax_compat  # noqa: F401  (before flax)
import jax
import numpy as np

from bench import common
from freqfm_jax.sim import env as env_lib
from freqfm_jax.sim import experts, libero_states, tasks
from freqfm_jax.sim import rollout


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--suites", nargs="+", default=None, choices=tasks.SUITES,
                   help="only these suites' tasks (default: every task of --scenes)")
    p.add_argument("--init_states", choices=libero_states.SOURCES, default="registry")
    p.add_argument("--eval", action="store_true", help="the evaluation protocol (test seeds)")
    p.add_argument("--out", default=None, help="--eval: write results.json / results.md here")
    args, options = common.parse_env_args(p)
    libero_states.check_episodes(args.init_states, args.seeds)
    wanted = set(tasks.select_tasks(args.suites))
    if args.eval:
        return evaluate(args, options, wanted)
    rows = []
    for scene in args.scenes:
        ids = [t.id for t in tasks.tasks_of_scene(scene) if t.id in wanted]
        if not ids:
            continue
        runner = rollout.Runner(env_lib.Env(scene, tasks=ids, physics_options=options))
        env = runner.env
        ts = [tasks.get(i) for i in env.task_ids]
        task_ids = np.repeat([t.id for t in ts], args.seeds)
        seeds = np.concatenate([tasks.seeds(t.id, "demo", args.seeds) for t in ts])
        max_steps = max(t.max_steps for t in ts)
        qpos = (libero_states.episode_qpos(env.task_ids, args.seeds)
                if args.init_states == "libero" else None)
        t0 = time.perf_counter()
        demos = jax.device_get(experts.rollout_demos(runner, task_ids, seeds, max_steps,
                                                     init_qpos=qpos))
        wall = time.perf_counter() - t0
        for t in ts:
            sel = task_ids == t.id
            ok = demos.success[sel].any(axis=1)
            stalls = collections.Counter(int(ph) for ph in demos.phase[sel][~ok, -1])
            rows.append([t.id, t.suite, t.instruction[:58], f"{100 * ok.mean():.0f}%",
                         f"{demos.length[sel][ok].mean():.0f}" if ok.any() else "-",
                         dict(stalls) or "-"])
        print(f"{scene}: {len(task_ids)} episodes x {max_steps} steps in {wall:.1f} s "
              f"(compile included)", flush=True)
    states = "" if args.init_states == "registry" else ", LIBERO's initial states"
    common.print_table(f"scripted experts, {args.seeds} demo seeds per task{states}"
                       f"{common.options_label(options)}, "
                       f"{common.device_name()}",
                       ["task", "suite", "instruction", "success", "mean length",
                        "final phase of failures"], rows)


def evaluate(args, options, wanted):
    """--eval: pipeline.run_expert on the test split of --scenes' tasks."""
    from freqfm_jax.evaluation import pipeline

    if options:
        raise SystemExit("--opt is for the demonstration protocol; --eval runs physics.py's")
    ids = [t.id for s in args.scenes for t in tasks.tasks_of_scene(s) if t.id in wanted]
    t0 = time.perf_counter()
    result = pipeline.run_expert(ids, args.seeds, "test", out=args.out,
                                 log=lambda m: print(m, flush=True),
                                 init_states=args.init_states)
    rows = [[r["task_id"], r["suite"], r["instruction"][:58],
             f"{r['successes']}/{r['episodes']}", f"{r['mean_success_length']:.0f}"
             if r["successes"] else "-"] for r in result["summary"]["tasks"]]
    for suite, r in result["summary"]["suites"].items():
        rows.append(["", suite, "(suite)", f"{r['successes']}/{r['episodes']}", ""])
    common.print_table(f"scripted experts, evaluation protocol, {result['title']}, "
                       f"{time.perf_counter() - t0:.0f} s, {common.device_name()}",
                       ["task", "suite", "instruction", "success", "mean success length"], rows)


if __name__ == "__main__":
    main()
