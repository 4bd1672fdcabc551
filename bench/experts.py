"""Scripted-expert success rate per task (before filtering), batched on device, one program a scene.

    python bench/experts.py [--seeds 16] [--scenes living_room_floor] [--suites object]
                            [--opt ls_iterations=2 ...]

For each failed episode the expert's phase at the end says which skill stage it stalled in.
`--opt NAME=VALUE` replaces a MuJoCo solver option of physics.py, as in bench/env.py.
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
from freqfm_jax.sim import experts, tasks
from freqfm_jax.sim import rollout


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--suites", nargs="+", default=None, choices=tasks.SUITES,
                   help="only these suites' tasks (default: every task of --scenes)")
    args, options = common.parse_env_args(p)
    rows = []
    wanted = set(tasks.select_tasks(args.suites))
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
        t0 = time.perf_counter()
        demos = jax.device_get(experts.rollout_demos(runner, task_ids, seeds, max_steps))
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
    common.print_table(f"scripted experts, {args.seeds} demo seeds per task"
                       f"{common.options_label(options)}, "
                       f"{common.device_name()}",
                       ["task", "suite", "instruction", "success", "mean length",
                        "final phase of failures"], rows)


if __name__ == "__main__":
    main()
