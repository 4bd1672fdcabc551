"""The paper's tables from this repository: train every named variant on both backbones with the
same seeds and budget, evaluate each with its own guidance, and write the comparisons.

    python scripts/paper_tables.py --config configs/libero.py --out results \\
        [--variants temporal,freqfm,time_components,no_source,no_objective,no_budget] \\
        [--backbones pi0,pi05] [--seeds 0,1] [--steps 2000] [--episodes 50] \\
        [--suites spatial,goal | --tasks 0,4] [--set FIELD=VALUE ...] [--eval_workers 4] \\
        [--sweep [--sweep_episodes 10]] [--jerk_study [--study_seeds 0] [--study_episodes 10]] \\
        [--lambda0s 0,0.25,0.5,1,2,3] \\
        [--betas 0.03125,0.0625,0.125,0.25,0.5,1] \\
        [--perturb all [--perturb_episodes 10]] [--tables_only]

For every (variant, backbone, seed) the run trains with `freqfm_jax.experiment.run` into
OUT/runs/<variant>_<backbone>_s<seed>/ (checkpoints, export/, metrics.jsonl) and evaluates the
exported policy with `freqfm_jax.evaluation.pipeline.run` under the guidance its variant's config
sets (freqfm: stb, temporal: none, ...; config.VARIANT_SWITCHES) into eval_<guidance>/; the freqfm
policy is also evaluated with standard CFG at the same lambda0 (eval_cfg/) for the jerk table.
Variants that train identical weights share one policy: no_budget (FreqFM sampled with standard
CFG) reads freqfm's runs/freqfm_<backbone>_s<seed>/, trained there if no earlier command did.
The guidance scales are the config's sampling.lambda0 / beta, or with --sweep (the paper's
protocol) selected per guided policy on the validation split: lambda0 first, at beta = inf, then
beta (freqfm_jax/evaluation/sweep.py, inside eval_stb/); standard CFG reuses that lambda0.
With --jerk_study the freqfm policy is also evaluated over the grids themselves, on the
evaluation split (standard CFG at every lambda0, STB-CFG at every lambda0 > 0 and finite beta,
lambda0 = 0 once: paper.plan.study_points) into jerk_study/<point>/, and the scripted experts
on the same initial states into OUT/expert/: the floors of jerk.md's study.
With --perturb SPEC (eval.py's: FAMILY[:LEVEL] or all) the temporal and freqfm policies are
also evaluated under LIBERO-Plus-style perturbations (freqfm_jax/evaluation/robustness.py, each
at its main evaluation's guidance and scales) into robustness/, on --perturb_episodes per task
(default --episodes); the image families are left out of state policies' "all".
A run is done when its result.json exists: a rerun of the same command skips finished runs,
resumes a killed training from its last checkpoint and re-evaluates only missing evaluations.
Training settings that differ from a run already on disk fail before anything is trained;
changed sampling.* / eval.* / selection settings re-evaluate the trained policies (replacing
their eval_<guidance>/).

Writes OUT/main.md (temporal vs FreqFM per backbone, success per suite in LIBERO's order, Spatial,
Object, Goal, Long, with several suites LIBERO's average Avg (the mean of the suites' rates), and
overall (the pooled episodes), delta over the paired temporal baseline), OUT/ablations.md,
OUT/jerk.md (standard CFG vs STB-CFG at equal lambda0 for the FreqFM policy: jerk of the actions
and of the joints, the clip rate; with --jerk_study the grid, its rows of comparable success and
the floors), with --sweep OUT/sweep.md and OUT/sweep.png (validation success over the grids), with
--perturb OUT/robustness.md (success per family and in total, temporal vs FreqFM per backbone
paired on identical perturbed instances, the correlation of the gain with the baseline's success)
and OUT/robustness.png (success against level per family, a line per policy), and OUT/results.json
(every raw number, the command, the commit, seeds, steps, date); the tables are rewritten after
every finished run. --tables_only writes them from the finished runs of the plan (e.g. made by
several commands) and trains nothing.
"""
import argparse
import datetime
import os
import shlex
import sys
import time

from freqfm_jax import config as config_lib
from freqfm_jax import provenance
from freqfm_jax.evaluation.sweep import DEFAULT_BETAS, DEFAULT_LAMBDA0S
from freqfm_jax.paper import plan as plan_lib
from freqfm_jax.paper import runner
from freqfm_jax.paper.render import write_outputs


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="scripts/paper_tables.py", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/libero.py",
                   help="base config file with get_config('VARIANT,BACKBONE')")
    p.add_argument("--variants", default=",".join(config_lib.VARIANTS),
                   help=f"comma list of {', '.join(config_lib.VARIANTS)}")
    p.add_argument("--backbones", default=",".join(plan_lib.BACKBONES),
                   help=f"comma list of {', '.join(plan_lib.BACKBONES)}")
    p.add_argument("--seeds", default="0", help="training seeds, comma list (e.g. 0,1,2)")
    p.add_argument("--steps", type=int, default=None, help="train steps (default: the config's)")
    p.add_argument("--episodes", type=int, default=50, help="episodes (initial states) per task")
    p.add_argument("--suites", default=None,
                   help="suites evaluated, comma list (default: the config's eval.suites; "
                        "configs/libero.py's: LIBERO's four)")
    p.add_argument("--tasks", default=None,
                   help="task ids evaluated instead of whole suites (default: eval.tasks)")
    p.add_argument("--split", default="test", choices=("test", "validation"),
                   help="initial-state split of the evaluation")
    p.add_argument("--out", default="results", help="output dir; runs go under OUT/runs/")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="FIELD=VALUE", help="config override for every run, typed like the "
                   "field (freqfm_jax.config.load; repeatable)")
    p.add_argument("--eval_workers", type=int, default=0,
                   help="evaluate in this many threads while the next runs train, no more runs "
                        "trained ahead than this (0: evaluate each run right after its "
                        "training). Compilation is CPU-bound, so on a "
                        "GPU host a few workers overlap it with training")
    p.add_argument("--sweep", action="store_true",
                   help="the paper's protocol: for each guided policy select lambda0, then beta, "
                        "on the validation split (eval.py --sweep) before its test evaluations; "
                        "standard CFG uses the lambda0 STB-CFG's sweep selected")
    p.add_argument("--sweep_episodes", type=int, default=None,
                   help="validation episodes per task of --sweep's evaluations (default: "
                        "--episodes)")
    p.add_argument("--jerk_study", action="store_true",
                   help="evaluate the freqfm policy over the lambda0 x beta grids (standard CFG "
                        "and STB-CFG at each lambda0) and the scripted experts on the same "
                        "initial states: jerk.md's study")
    p.add_argument("--study_seeds", default=None,
                   help="the training seeds whose freqfm policy --jerk_study evaluates, comma "
                        "list (default: every seed of --seeds)")
    p.add_argument("--study_episodes", type=int, default=None,
                   help="episodes per task of --jerk_study's evaluations and its expert floor, "
                        "the first of the test's initial states (default: --episodes)")
    p.add_argument("--lambda0s", default=None,
                   help="lambda0 grid of --sweep and --jerk_study, comma list (default: "
                        f"{','.join(f'{x:g}' for x in DEFAULT_LAMBDA0S)})")
    p.add_argument("--betas", default=None, help="beta grid of --sweep and --jerk_study "
                   f"(default: {','.join(f'{x:g}' for x in DEFAULT_BETAS)})")
    p.add_argument("--perturb", default=None, metavar="FAMILY[:LEVEL]",
                   help="also evaluate the temporal and freqfm policies under robustness "
                        "perturbations (eval.py --perturb: a family of freqfm_jax/sim/perturb.py "
                        "or all, levels 1-5 unless one is given): robustness.md")
    p.add_argument("--perturb_episodes", type=int, default=None,
                   help="episodes per task of the robustness evaluation (default: --episodes)")
    p.add_argument("--tables_only", action="store_true",
                   help="write the tables from the runs already finished under OUT/runs (of "
                        "this plan, e.g. made by several calls); train and evaluate nothing")
    p.add_argument("--jax_cache", default=None,
                   help="JAX persistent compilation cache dir (default: $JAX_COMPILATION_CACHE_"
                        "DIR or freqfm_jax.compile_cache.DEFAULT_DIR; '' disables)")
    return p.parse_args(argv)


def git_state(prov):
    """The repository's commit, and whether tracked files differ from it (the tables' header)."""
    return {"commit": prov["git_commit"] or "unknown (no git checkout)",
            "dirty": bool(prov["git_dirty"])}


def _setup_jax(cache):
    from absl import logging

    from freqfm_jax import compile_cache

    compile_cache.enable(cache)

    logging.set_verbosity(logging.WARNING)  # orbax / tfds log every file at INFO (as train.py)


def main(argv=None) -> dict:
    """Runs the plan; returns the record written to OUT/results.json."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    runs, plan = plan_lib.make_plan(args)  # every check before any training
    out = os.path.abspath(args.out)
    _setup_jax(args.jax_cache)

    def log(message):
        print(f"[paper_tables] {message}", flush=True)

    first = runs[0].cfg
    prov = provenance.record()
    record = {
        "command": shlex.join(["python", "scripts/paper_tables.py"] + argv), "argv": argv,
        "python": sys.executable, "cwd": os.getcwd(), "git": git_state(prov),
        "provenance": prov,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "plan": {**plan, "config": args.config, "overrides": args.overrides,
                 "steps": int(first.train.steps), "suites": sorted(
                     {plan_lib.suite_of(t) for t in plan["selection"]["task_ids"]},
                     key=plan_lib.suite_order),
                 "num_runs": len(runs), "eval_workers": args.eval_workers},
        "guidance_of": {r.variant: r.main_guidance for r in runs},
        "sampling_of": {r.variant: {"lambda0": float(r.cfg.sampling.lambda0),
                                    "beta": float(r.cfg.sampling.beta),
                                    "num_steps": int(r.cfg.sampling.num_steps)} for r in runs},
        "runs": {}, "skipped": [],
    }
    finished = {r.name: runner.finished_result(r) for r in runs}
    todo = [r for r in runs if finished[r.name] is None]
    log(f"{len(runs)} runs ({len(runs) - len(todo)} finished already, {len(todo)} to do) "
        f"under {os.path.join(out, 'runs')}")
    for r in runs:
        if finished[r.name] is not None:
            record["runs"][r.name] = finished[r.name]
            record["skipped"].append(r.name)
    if plan["jerk_study"] is not None:  # the floor, before the runs: it needs no training
        record["expert"] = runner.expert_floor(
            plan_lib.study_selection(plan["selection"], plan["jerk_study"]), out, log,
                                               evaluate=not args.tables_only)
    write_outputs(out, record)
    if args.tables_only:
        missing = [r.name for r in todo]
        log(f"tables of {len(runs) - len(todo)} finished runs written to {out}"
            + (f"; not finished (left out): {', '.join(missing)}" if missing else ""))
        return record
    t_start = time.perf_counter()
    runner.execute(todo, record, out, args.eval_workers, log)
    names = ("main.md", "ablations.md", "jerk.md") + (
        ("robustness.md",) if plan["perturb"] else ()) + ("results.json",)
    outputs = ", ".join(os.path.join(out, n) for n in names)
    log(f"all {len(runs)} runs finished in "
        f"{runner.format_duration(time.perf_counter() - t_start)}: {outputs}")
    return record
