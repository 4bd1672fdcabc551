"""Generate the demonstration dataset: scripted experts in MJX, success-filtered
(docs/design.md §4).

    python -m freqfm_jax.data.generate --data_dir data --demos_per_task 50 [--suites spatial,goal]

Per scene, batches of (task, demo seed) run through one compiled episode program
(`freqfm_jax.sim.experts.rollout_demos`), the scenes in threads on an accelerator (each scene's
compile, most of its wall time, overlaps the others'; the dataset is the same whatever the
number of threads); successful episodes are trimmed at their first success,
no-op steps are dropped as OpenVLA did for LIBERO (|translation, rotation| ~ 0 and the same
gripper command as the previous kept step), and failed seeds are replaced by fresh demo seeds
until every task has `demos_per_task` demonstrations. The expert's success rate per task before
filtering is printed and written to <data_dir>/<name>/expert_success.json, the dataset's gates
(data/quality.py: spectrum, low-frequency energy, expert success, and the experts' joint jerk) to
quality.json, the versions and device that produced it to provenance.json beside them.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import os
import threading
import time

import numpy as np

from freqfm_jax import files, provenance
from freqfm_jax.data import builder, quality, schema

ACCELERATOR_BATCH = 1024  # at most, envs per expert rollout on a GPU: a scene's first round (10
#                          tasks x 77 jobs for 50 demos each) fits in one
BATCH_STEP = 64  # a GPU batch is the scene's first round rounded up to this (a one-task scene of
#                  LIBERO-10 runs 128 envs, not 1024)
NOOP_EPS = 1e-3  # |a[:6]| below this (action units) is a no-op (OpenVLA's LIBERO filter)


def noop_mask(actions: np.ndarray) -> np.ndarray:
    """actions [T, 7] -> keep [T] bool: drop steps whose motion is ~0 and whose gripper command
    equals the previous step's (the first step is compared with an open gripper, -1)."""
    actions = np.asarray(actions)
    still = np.linalg.norm(actions[:, :6], axis=-1) < NOOP_EPS
    prev_grip = np.concatenate([[-1.0], actions[:-1, 6]])
    same_grip = np.isclose(actions[:, 6], prev_grip)
    return ~(still & same_grip)


def episode_dict(demos, b: int, task, seed: int) -> dict:
    """The writer's episode dict of episode b of a Demos batch (numpy), trimmed and filtered."""
    n = int(demos.length[b])
    actions = np.asarray(demos.action[b, :n])
    keep = noop_mask(actions)
    keep[-1] = True  # the step that reached success stays
    obs = {k: np.asarray(v[b, :n])[keep] for k, v in demos.obs.items()}
    return {"steps": {"observation": obs, "action": actions[keep],
                      "language_instruction": task.instruction},
            "episode_metadata": {"suite": task.suite, "task_id": int(task.id),
                                 "task_name": task.name, "seed": int(seed)}}


def _batches(items, size):
    for i in range(0, len(items), size):
        yield items[i:i + size]


def attempts(missing: int, left: int) -> int:
    """Episodes a round tries for a task `missing` demonstrations, with `left` attempts left:
    x1.5 for the expected failures, plus one."""
    return min(int(np.ceil(1.5 * missing)) + 1, left)


def scene_batch(num_tasks: int, jobs_per_task: int, accelerator: bool) -> int:
    """Episodes per compiled expert rollout of a scene of `num_tasks` tasks whose first round asks
    `jobs_per_task` each: 10 a task on the CPU; on an accelerator the first round in one batch,
    rounded up to BATCH_STEP and at most ACCELERATOR_BATCH."""
    if not accelerator:
        return 10 * num_tasks
    return min(ACCELERATOR_BATCH, BATCH_STEP * math.ceil(num_tasks * jobs_per_task / BATCH_STEP))


def generate_dataset(data_dir: str, name: str = schema.DATASET_NAME,
                     suites=None, demos_per_task: int = 50, seed: int = 0,
                     batch_size: int | None = None, max_attempts: int | None = None,
                     task_ids=None, overwrite: bool = False, progress: bool = True,
                     scene_workers: int | None = None) -> str:
    """Generate and write the dataset; returns its path (builder.dataset_path).

    suites: registry suites to include (None: all four); task_ids: optional subset of their task
    ids (tests);
    seed: offsets which demo seeds are used (seed k starts each task's block at k *
    demos_per_task, wrapping inside the task's SEEDS_PER_TASK); batch_size: episodes per
    compiled rollout (default: 10 per task of the scene on CPU; on an accelerator the scene's
    first round of jobs rounded up to BATCH_STEP, at most ACCELERATOR_BATCH);
    max_attempts: episodes tried per task before giving up (default 4 * demos_per_task, at most
    the task's SEEDS_PER_TASK demo seeds); scene_workers: scenes generated at once in threads
    (default: sim.rollout.default_scene_workers, every scene on an accelerator, one on CPU).
    """
    import jax

    from freqfm_jax.sim import env as env_lib
    from freqfm_jax.sim import experts, physics, tasks
    from freqfm_jax.sim import rollout as rollout_lib

    builder.check_name(name)
    if not isinstance(demos_per_task, int) or demos_per_task < 1:
        raise ValueError(f"demos_per_task must be a positive int, got {demos_per_task!r}")
    suites = tasks.SUITES if suites is None else tuple(suites)
    for s in suites:
        if s not in tasks.SUITES:
            raise ValueError(f"unknown suite {s!r}; known suites: {tasks.SUITES}")
    chosen = [t for s in suites for t in tasks.tasks_of_suite(s)]
    if task_ids is not None:
        wanted = {int(i) for i in task_ids}
        unknown = wanted - {t.id for t in chosen}
        if unknown:
            raise ValueError(f"task_ids {sorted(unknown)} are not tasks of suites {suites}")
        chosen = [t for t in chosen if t.id in wanted]
    if max_attempts is None:
        max_attempts = min(4 * demos_per_task, tasks.SEEDS_PER_TASK)
    if not 1 <= max_attempts <= tasks.SEEDS_PER_TASK:
        raise ValueError(f"max_attempts must be in [1, {tasks.SEEDS_PER_TASK}], "
                         f"got {max_attempts}")
    if max_attempts < demos_per_task:
        raise ValueError(f"max_attempts ({max_attempts}) < demos_per_task ({demos_per_task})")
    on_cpu = jax.default_backend() == "cpu"
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None

    kept: dict[int, list] = {t.id: [] for t in chosen}
    kept_targets: dict[int, list] = {t.id: [] for t in chosen}  # their joint targets (jerk)
    tried = {t.id: 0 for t in chosen}
    succeeded = {t.id: 0 for t in chosen}
    bar = (tqdm(total=demos_per_task * len(chosen), desc="demos", unit="ep")
           if (progress and tqdm is not None) else None)
    scenes = list(dict.fromkeys(t.scene for t in chosen))
    workers = (rollout_lib.default_scene_workers(len(scenes)) if scene_workers is None
               else scene_workers)
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"scene_workers must be a positive int, got {workers!r}")
    first_round = attempts(demos_per_task, max_attempts)  # jobs per task
    bar_lock, failed = threading.Lock(), threading.Event()
    scene_seconds = {}
    start = time.time()

    def generate_scene(scene):
        """Every demonstration of `scene`'s tasks into kept (its tasks' keys only: the scenes'
        threads share no entry)."""
        t0 = time.time()
        scene_tasks = [t for t in chosen if t.scene == scene]
        runner = rollout_lib.Runner(env_lib.Env(scene))  # its compiled program, reused below
        expert = experts.Expert(runner.env)
        max_steps = max(t.max_steps for t in scene_tasks)
        size = batch_size or scene_batch(len(scene_tasks), first_round, not on_cpu)
        all_seeds = {t.id: np.roll(tasks.seeds(t.id, "demo", tasks.SEEDS_PER_TASK),
                                   -(seed * demos_per_task) % tasks.SEEDS_PER_TASK)
                     for t in scene_tasks}
        while not failed.is_set():  # another scene's failure ends this one too
            need = [t for t in scene_tasks if len(kept[t.id]) < demos_per_task]
            if not need:
                break
            for t in need:
                if tried[t.id] >= max_attempts:
                    failed.set()
                    raise RuntimeError(
                        f"task {t.id} {t.name!r}: only {len(kept[t.id])}/{demos_per_task} "
                        f"successful demonstrations after {tried[t.id]} attempts "
                        f"(expert success {succeeded[t.id] / max(tried[t.id], 1):.0%})")
            # Fill a batch with the tasks still short, each asking for what it misses
            # (attempts), round-robin; the batch is padded to its fixed size so the one compiled
            # rollout is reused.
            jobs = []
            for t in need:
                n = attempts(demos_per_task - len(kept[t.id]), max_attempts - tried[t.id])
                jobs += [(t, int(all_seeds[t.id][tried[t.id] + i])) for i in range(n)]
                tried[t.id] += n
            for chunk in _batches(jobs, size):
                pad = size - len(chunk)
                ids = [t.id for t, _ in chunk] + [chunk[0][0].id] * pad
                sds = [s for _, s in chunk] + [chunk[0][1]] * pad
                demos = experts.rollout_demos(runner, ids, sds, max_steps, expert)
                demos = jax.tree_util.tree_map(np.asarray, demos)
                ok = demos.success.any(axis=1)
                for b, (t, s) in enumerate(chunk):
                    # an episode counts only within its own task's horizon
                    ok_b = bool(ok[b]) and int(demos.length[b]) <= t.max_steps
                    succeeded[t.id] += ok_b
                    if ok_b and len(kept[t.id]) < demos_per_task:
                        kept[t.id].append(episode_dict(demos, b, t, s))
                        kept_targets[t.id].append(demos.joint_target[b, :int(demos.length[b])])
                        if bar is not None:
                            with bar_lock:
                                bar.update(1)
        scene_seconds[scene] = time.time() - t0

    if workers == 1 or len(scenes) == 1:
        for scene in scenes:
            generate_scene(scene)
    else:
        with concurrent.futures.ThreadPoolExecutor(min(workers, len(scenes))) as pool:
            futures = [pool.submit(generate_scene, scene) for scene in scenes]
        for future in futures:  # the first failed scene's error, in scene order
            future.result()
    if bar is not None:
        bar.close()
    table = {t.id: {"task": t.name, "suite": t.suite, "attempts": tried[t.id],
                    "successes": succeeded[t.id],
                    "success_rate": succeeded[t.id] / max(tried[t.id], 1)} for t in chosen}
    print(f"expert success before filtering ({time.time() - start:.0f} s; per scene, compile "
          "included: " + ", ".join(f"{k} {scene_seconds[k]:.0f} s" for k in scenes) + "):")
    print(f"{'id':>3} {'suite':8} {'rate':>6} {'succ/tries':>10}  task")
    for tid, row in table.items():
        print(f"{tid:>3} {row['suite']:8} {row['success_rate']:6.0%} "
              f"{row['successes']:>4}/{row['attempts']:<5}  {row['task']}")
    episodes = [e for t in chosen for e in kept[t.id]]
    figures = quality.spectrum_figures([e["steps"]["action"] for e in episodes])
    gate_table = quality.gates(figures, {t: row["success_rate"] for t, row in table.items()})
    jerk_by_suite = {}
    for suite in dict.fromkeys(t.suite for t in chosen):
        targets = [q for t in chosen if t.suite == suite for q in kept_targets[t.id]]
        jerk_by_suite[suite] = quality.joint_jerk(targets, [len(q) for q in targets],
                                                  physics.CONTROL_DT)
    print(quality.format_report(gate_table, jerk_by_suite))
    path = builder.write_dataset(episodes, data_dir, name, overwrite=overwrite)
    where = os.path.join(os.fspath(data_dir), name)
    files.write_atomic(os.path.join(where, "expert_success.json"),
                       json.dumps({str(k): v for k, v in table.items()}, indent=1))
    files.write_atomic(os.path.join(where, "quality.json"), json.dumps(
        {"horizon": quality.HORIZON, "spectrum": figures,
         "gates": {k: {"passed": ok, "measured": what} for k, (ok, what) in gate_table.items()},
         "expert_joint_jerk": jerk_by_suite}, indent=1))
    # Beside the table, not in it: its keys are task ids. Expert success moves with the simulator.
    files.write_atomic(os.path.join(where, "provenance.json"),
                       json.dumps(provenance.record(), indent=1))
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data_dir", required=True)
    p.add_argument("--name", default=schema.DATASET_NAME)
    p.add_argument("--suites", default=None, help="comma list (default: all four suites)")
    p.add_argument("--demos_per_task", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch_size", type=int, default=None)
    p.add_argument("--max_attempts", type=int, default=None)
    p.add_argument("--task_ids", default=None, help="comma-separated subset of task ids")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--scene_workers", type=int, default=None,
                   help="scenes generated at once (default: all on an accelerator, 1 on CPU)")
    args = p.parse_args(argv)
    task_ids = None if not args.task_ids else [int(x) for x in args.task_ids.split(",")]
    suites = tuple(args.suites.split(",")) if args.suites else None
    path = generate_dataset(args.data_dir, args.name, suites=suites,
                            demos_per_task=args.demos_per_task, seed=args.seed,
                            batch_size=args.batch_size, max_attempts=args.max_attempts,
                            task_ids=task_ids, overwrite=args.overwrite,
                            scene_workers=args.scene_workers)
    print(path)


if __name__ == "__main__":
    main()
