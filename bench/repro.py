"""Run-to-run spread of an evaluation: one policy evaluated N times, with and without XLA's
deterministic ops (eval.deterministic, `rollout.compiler_options`).

    python bench/repro.py (--expert | --bundle DIR) [--runs 3] [--episodes 50]
        [--suites spatial,goal | --tasks 0,4] [--split test] [--max_steps N] [--settings on,off]
        [--processes] [--replicas R]

For each setting and run: successes, the episodes whose outcome (success or length) differs from
run 1's, and the fraction of episodes whose commanded joint-target trajectory is bit-identical to
run 1's. Without --processes the runs are repeated calls of the same compiled programs in this
process (run 1 compiles them, or loads them from $JAX_COMPILATION_CACHE_DIR if set). With
--processes each run is a fresh process with its own empty compilation cache, so that XLA
compiles, and on a GPU autotunes, again; the settings alternate,
and each run's row is printed as it finishes. The policy: --expert, the scripted experts
(`sim.experts.expert_agent`), or --bundle DIR, an exported inference bundle or a train workdir
holding export/. Wall times include compiles (run 1, or every run with --processes).

--replicas R (with --bundle): each run evaluates the policy's own guidance R times over side by
side in one batch per scene (`rollout.evaluate_scales`, as the validation sweep runs its points),
the same states, keys and scales in every replica: a row per replica, each against run 1's
replica 1, tells whether an episode's outcome depends on its place in the batch.
"""
import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench import jax_compat  # noqa: F401,E402  (before flax)
import numpy as np  # noqa: E402

from freqfm_jax.sim import tasks as tasks_lib  # noqa: E402

SETTINGS = {"on": True, "off": False}  # --settings names -> deterministic


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    policy = p.add_mutually_exclusive_group(required=True)
    policy.add_argument("--expert", action="store_true", help="the scripted experts as the agent")
    policy.add_argument("--bundle", help="export bundle dir or train workdir")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--episodes", type=int, default=50, help="fixed initial states per task")
    p.add_argument("--suites", default="", help="comma list (default: all built)")
    p.add_argument("--tasks", default="", help="comma list of task ids or bddl names")
    p.add_argument("--split", default="test", choices=tasks_lib.SPLITS)
    p.add_argument("--max_steps", type=int, default=None, help="override the registry's")
    p.add_argument("--settings", default="on,off",
                   help="deterministic settings to compare, in order: on, off or both")
    p.add_argument("--processes", action="store_true",
                   help="each run in a fresh process with an empty compilation cache")
    p.add_argument("--replicas", type=int, default=0,
                   help="with --bundle: the same settings this many times side by side in one "
                        "batch (0: one evaluation)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # one run -> this JSON
    args = p.parse_args(argv)
    if args.runs < 1:
        p.error(f"--runs must be >= 1, got {args.runs}")
    args.settings = [s.strip() for s in args.settings.split(",") if s.strip()]
    if not args.settings or any(s not in SETTINGS for s in args.settings):
        p.error(f"--settings must be a comma list of {tuple(SETTINGS)}, got {args.settings}")
    if args.max_steps is not None and args.max_steps < 1:
        p.error(f"--max_steps must be a positive integer, got {args.max_steps}")
    if args.replicas < 0 or (args.replicas and args.bundle is None):
        p.error(f"--replicas must be >= 0 and goes with --bundle, got {args.replicas}")
    try:  # before anything compiles
        args.task_ids = tasks_lib.select_tasks(_list(args.suites) or None,
                                               _list(args.tasks) or None)
        tasks_lib.check_selection(args.task_ids, args.episodes, args.split)
    except ValueError as e:
        p.error(str(e))
    if args.bundle is not None:
        from freqfm_jax import bundle as bundle_lib

        try:
            args.bundle = bundle_lib.locate(args.bundle)
        except ValueError as e:
            p.error(str(e))
    return args


def _list(text):
    return [s.strip() for s in text.split(",") if s.strip()]


class Evaluator:
    """One process's evaluations of the policy; repeated calls reuse its compiled programs."""

    def __init__(self, args):
        from freqfm_jax.evaluation import rollout

        self.args, self.envs = args, rollout.EnvCache()
        self.policy = None
        if args.bundle is not None:
            from freqfm_jax import policy as policy_lib

            self.policy = policy_lib.load(args.bundle)

    def __call__(self, setting: str) -> list:
        """One evaluation -> a record per replica (one without --replicas): per-episode
        columns (task_id, seed, success, length, jerk), a digest of each episode's joint-target
        trajectory, wall seconds, XLA options."""
        from freqfm_jax.evaluation import agents, metrics, pipeline, rollout
        from freqfm_jax.sim import experts

        a, deterministic = self.args, SETTINGS[setting]
        log = lambda m: print(m, flush=True)  # noqa: E731
        t0 = time.perf_counter()
        if self.policy is None:
            parts = [rollout.evaluate(experts.expert_agent, a.task_ids, a.episodes, a.split,
                                      a.max_steps, envs=self.envs, log=log,
                                      deterministic=deterministic)]
        elif a.replicas:
            g = self.policy.guidance
            parts = rollout.evaluate_scales(
                agents.agent_maker(self.policy, g), [(g.lambda0, g.beta)] * a.replicas,
                a.task_ids, a.episodes, a.split, max_steps=a.max_steps, envs=self.envs,
                log=log, deterministic=deterministic)
        else:
            parts = [pipeline.evaluate_policy(self.policy, a.task_ids, a.episodes, a.split,
                                              max_steps=a.max_steps, envs=self.envs, log=log,
                                              deterministic=deterministic)[1]]
        wall = time.perf_counter() - t0
        records = []
        for replica, r in enumerate(parts, 1):
            record = metrics.episode_outcomes(r)
            record["trajectory"] = [
                hashlib.sha256(np.ascontiguousarray(q).tobytes()).hexdigest()
                for q in r.joint_target]
            record.update(setting=setting, wall_s=wall, replica=replica,
                          options=rollout.compiler_options(deterministic))
            records.append(record)
        return records


def compare(record, first) -> list:
    """The table row of a run against run 1 of its setting."""
    n = len(first["success"])
    outcome = lambda r, i: (r["success"][i], r["length"][i])  # noqa: E731
    differ = sum(outcome(record, i) != outcome(first, i) for i in range(n))
    same = sum(a == b for a, b in zip(record["trajectory"], first["trajectory"]))
    return [f"{sum(record['success'])}/{n}", differ, f"{same / n:.1%}", f"{record['wall_s']:.1f}"]


def run_worker(args, setting, path):
    """One run in a fresh process with an empty compilation cache of its own."""
    cache = tempfile.mkdtemp(prefix="repro_xla_")
    command = [sys.executable, os.path.abspath(__file__), "--worker", path, "--settings", setting,
               "--runs", "1", "--episodes", str(args.episodes), "--split", args.split,
               "--tasks", ",".join(str(t) for t in args.task_ids)]
    command += ["--expert"] if args.bundle is None else ["--bundle", args.bundle]
    command += ["--replicas", str(args.replicas)]
    if args.max_steps is not None:
        command += ["--max_steps", str(args.max_steps)]
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
    try:
        subprocess.run(command, env=env, check=True, cwd=ROOT)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    with open(path) as f:
        return json.load(f)


def main(argv=None):
    args = parse_args(argv)
    if args.worker:
        records = Evaluator(args)(args.settings[0])
        with open(args.worker, "w") as f:
            json.dump(records, f)
        return
    header = ["deterministic", "run", "replica", "successes", "outcomes differing from run 1",
              "trajectories identical to run 1", "wall s"]
    records = {s: [] for s in args.settings}
    rows = []

    def add(run_records, run):  # each against run 1's first replica
        for record in run_records:
            s = record["setting"]
            records[s].append(record)
            row = [s, run, record["replica"]] + compare(record, records[s][0])
            rows.append(row)
            print("| " + " | ".join(str(c) for c in row) + " |", flush=True)

    if args.processes:
        # The parent never touches the accelerator (a child's GPU needs its memory); the
        # settings alternate, so that a run cut short still compares both.
        with tempfile.TemporaryDirectory(prefix="repro_") as tmp:
            for run in range(1, args.runs + 1):
                for s in args.settings:
                    add(run_worker(args, s, os.path.join(tmp, f"{s}_{run}.json")), run)
    else:
        evaluate = Evaluator(args)
        for s in args.settings:
            for run in range(1, args.runs + 1):
                add(evaluate(s), run)

    from bench import common

    where = "a fresh process per run" if args.processes else "one process, the same executables"
    policy = "scripted experts" if args.bundle is None else args.bundle
    common.print_table(
        f"run-to-run spread, {policy}, {len(args.task_ids)} tasks x {args.episodes} "
        f"{args.split} episodes, {where}, {common.device_name()}", header,
        sorted(rows, key=lambda row: (args.settings.index(row[0]), row[1], row[2])))
    for s in args.settings:
        succ = [sum(r["success"]) for r in records[s]]
        print(f"deterministic {s}: XLA options {records[s][0]['options']}; successes "
              f"{min(succ)}-{max(succ)} over {len(succ)} evaluations (runs x replicas)")


if __name__ == "__main__":
    main()
