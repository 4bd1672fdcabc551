"""The paper's tables from this repository: train every named variant on both backbones with the
same seeds and budget, evaluate each with its own guidance, and write the comparisons.

    python scripts/paper_tables.py --config configs/libero.py --out results \\
        [--variants temporal,freqfm,time_components,no_source,no_objective,no_budget] \\
        [--backbones pi0,pi05] [--seeds 0,1] [--steps 2000] [--episodes 50] \\
        [--suites spatial,goal | --tasks 0,4] [--set FIELD=VALUE ...] [--eval_workers 4] \\
        [--sweep [--lambda0s 0,0.5,1,2,3] [--betas 0.25,0.5,1,2,4]] [--tables_only]

For every (variant, backbone, seed) the run trains with `freqfm_jax.train.loop.train` into
OUT/runs/<variant>_<backbone>_s<seed>/ (checkpoints, export/, metrics.jsonl) and evaluates the
exported policy with `freqfm_jax.evaluation.pipeline.run` under the guidance its variant's config
sets (freqfm: stb, temporal: none, ...; config.VARIANT_SWITCHES) into eval_<guidance>/; the freqfm
policy is also evaluated with standard CFG at the same lambda0 (eval_cfg/) for the jerk table.
Variants that train identical weights share one policy: no_budget (FreqFM sampled with standard
CFG) reads freqfm's runs/freqfm_<backbone>_s<seed>/, trained there if no earlier command did.
The guidance scales are the config's sampling.lambda0 / beta, or with --sweep (the paper's
protocol) selected per guided policy on the validation split: lambda0 first, at beta = inf, then
beta (freqfm_jax/evaluation/sweep.py, inside eval_stb/); standard CFG reuses that lambda0.
A run is done when its result.json exists: a rerun of the same command skips finished runs,
resumes a killed training from its last checkpoint and re-evaluates only missing evaluations.
Training settings that differ from a run already on disk fail before anything is trained;
changed sampling.* / eval.* / selection settings re-evaluate the trained policies (replacing
their eval_<guidance>/).

Writes OUT/main.md (temporal vs FreqFM per backbone, success per suite and overall, delta over
the paired temporal baseline), OUT/ablations.md, OUT/jerk.md (standard CFG vs STB-CFG at equal
lambda0 for the FreqFM policy), with --sweep OUT/sweep.md and OUT/sweep.png (validation success
over the grids),
and OUT/results.json (every raw number, the command, the commit, seeds, steps, date); the tables
are rewritten after every finished run. --tables_only writes them from the finished runs of the
plan (e.g. made by several commands) and trains nothing.
"""
import argparse
import ast
import concurrent.futures
import datetime
import importlib.util
import json
import os
import shlex
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:  # configs/*.py import `configs.libero`
    sys.path.insert(0, ROOT)
os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (as eval.py)

from freqfm_jax import config as config_lib
from freqfm_jax.evaluation import report
from freqfm_jax.evaluation.sweep import DEFAULT_BETAS, DEFAULT_LAMBDA0S

BACKBONES = ("pi0", "pi05")
BACKBONE_LABELS = {"pi0": "π0", "pi05": "π0.5"}
MAIN_VARIANTS = ("temporal", "freqfm")  # main.md: the paired baseline and the method
REFERENCE, METHOD = MAIN_VARIANTS
JERK_GUIDANCES = ("cfg", "stb")  # jerk.md: the METHOD policy under both, at the same lambda0
# ablations.md rows in the paper's order (Table framework_ablation); {bb} is the backbone label.
ABLATION_LABELS = {
    "temporal": "{bb} (Temporal FM)",
    "time_components": "&emsp;+ Time-Domain Components",
    "freqfm": "FreqFM",
    "no_source": "&emsp;w/o Matched Source",
    "no_objective": "&emsp;w/o Adaptive Objective",
    "no_budget": "&emsp;w/o Transport Budget",
}
# Set by this script's own flags; --set may not touch them.
RESERVED = {"variant": "--variants", "model.backbone": "--backbones", "seed": "--seeds",
            "train.steps": "--steps", "train.workdir": "--out", "resume": "(always resumed)",
            "eval.final_episodes": "--episodes (this script runs the evaluations)"}


class UsageError(ValueError):
    """A bad command line: raised before anything is trained."""


# --- command line -------------------------------------------------------------------------------
def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="scripts/paper_tables.py", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/libero.py",
                   help="base config file with get_config('VARIANT,BACKBONE')")
    p.add_argument("--variants", default=",".join(config_lib.VARIANTS),
                   help=f"comma list of {', '.join(config_lib.VARIANTS)}")
    p.add_argument("--backbones", default=",".join(BACKBONES), help="comma list of pi0, pi05")
    p.add_argument("--seeds", default="0", help="training seeds, comma list (e.g. 0,1,2)")
    p.add_argument("--steps", type=int, default=None, help="train steps (default: the config's)")
    p.add_argument("--episodes", type=int, default=50, help="episodes (initial states) per task")
    p.add_argument("--suites", default=None,
                   help="suites evaluated, comma list (default: the config's eval.suites)")
    p.add_argument("--tasks", default=None,
                   help="task ids evaluated instead of whole suites (default: eval.tasks)")
    p.add_argument("--split", default="test", choices=("test", "validation"),
                   help="initial-state split of the evaluation")
    p.add_argument("--out", default="results", help="output dir; runs go under OUT/runs/")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="FIELD=VALUE", help="config override for every run (repeatable)")
    p.add_argument("--eval_workers", type=int, default=0,
                   help="evaluate in this many threads while the next runs train (0: evaluate "
                        "each run right after its training). Compilation is CPU-bound, so on a "
                        "GPU host a few workers overlap it with training")
    p.add_argument("--sweep", action="store_true",
                   help="the paper's protocol: for each guided policy select lambda0, then beta, "
                        "on the validation split (eval.py --sweep) before its test evaluations; "
                        "standard CFG uses the lambda0 STB-CFG's sweep selected")
    p.add_argument("--lambda0s", default=None,
                   help="--sweep's lambda0 grid, comma list (default: "
                        f"{','.join(f'{x:g}' for x in DEFAULT_LAMBDA0S)})")
    p.add_argument("--betas", default=None,
                   help=f"--sweep's beta grid (default: {','.join(f'{x:g}' for x in DEFAULT_BETAS)})")
    p.add_argument("--tables_only", action="store_true",
                   help="write the tables from the runs already finished under OUT/runs (of "
                        "this plan, e.g. made by several calls); train and evaluate nothing")
    p.add_argument("--jax_cache", default=None,
                   help="JAX persistent compilation cache dir (default: $JAX_COMPILATION_CACHE_"
                        "DIR or freqfm_jax.compile_cache.DEFAULT_DIR; '' disables)")
    return p.parse_args(argv)


def _names(flag, text, known):
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names:
        raise UsageError(f"{flag}: give at least one name (known: {', '.join(known)})")
    for n in names:
        if n not in known:
            raise UsageError(f"{flag}: unknown name {n!r}; choose from {', '.join(known)}")
    if len(set(names)) != len(names):
        raise UsageError(f"{flag}: names repeat: {names}")
    return names


def _list(text):
    return [x.strip() for x in text.split(",") if x.strip()]


def _distinct(flag, text, kind, what):
    """A comma list of distinct `kind` values (`what`: their name in the error)."""
    try:
        values = [kind(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{flag}: expected {what} separated by commas, got {text!r}") from None
    if not values or len(set(values)) != len(values):
        raise UsageError(f"{flag}: expected distinct {what}, got {text!r}")
    return values


def _ints(flag, text):
    return _distinct(flag, text, int, "integers")


def _scales(flag, text, default):
    """A --sweep grid: distinct numbers (their ranges: sampling.Guidance)."""
    if text is None:
        return [float(x) for x in default]
    return _distinct(flag, text, float, "numbers")


def parse_value(field, text, old):
    """--set text -> a value of the type of the config's current value `old`."""
    try:
        if isinstance(old, bool):
            if text.lower() in ("true", "1", "yes"):
                return True
            if text.lower() in ("false", "0", "no"):
                return False
            raise ValueError(f"expected true or false, got {text!r}")
        if isinstance(old, tuple):
            try:
                value = ast.literal_eval(text)
            except (ValueError, SyntaxError):
                value = text
            if isinstance(value, (list, tuple)):
                return tuple(value)
            if isinstance(value, str):
                return tuple(s.strip() for s in value.split(",") if s.strip())
            return (value,)
        if isinstance(old, int):
            return int(text)
        if isinstance(old, float):
            return float(text)
        return text
    except ValueError as e:
        raise UsageError(f"--set {field}={text}: {e}") from None


def apply_overrides(cfg, overrides):
    for item in overrides:
        field, sep, text = item.partition("=")
        field = field.strip()
        if not sep or not field:
            raise UsageError(f"--set expects FIELD=VALUE, got {item!r}")
        if field in RESERVED:
            raise UsageError(f"--set {field}: set by {RESERVED[field]}, not by --set")
        node, parts = cfg, field.split(".")
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if part not in node or (last and hasattr(node[part], "keys")) or (
                    not last and not hasattr(node[part], "keys")):
                raise UsageError(f"--set {field}: unknown config field (fields are documented "
                                 "in freqfm_jax/config.py)")
            if not last:
                node = node[part]
        try:
            node[parts[-1]] = parse_value(field, text, node[parts[-1]])
        except TypeError as e:
            raise UsageError(f"--set {field}={text}: {e}") from None
    return cfg


def load_config_module(path):
    full = path if os.path.isabs(path) else os.path.abspath(path)
    if not os.path.exists(full) and os.path.exists(os.path.join(ROOT, path)):
        full = os.path.join(ROOT, path)
    if not os.path.exists(full):
        raise UsageError(f"--config {path}: no such file")
    name = "_paper_tables_" + os.path.splitext(os.path.basename(full))[0]
    spec = importlib.util.spec_from_file_location(name, full)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise UsageError(f"--config {path}: defines no get_config(arg)")
    return module


# --- the plan: one Run per (variant, backbone, seed), all checked before training ----------------
class Run:
    def __init__(self, variant, backbone, seed, cfg, directory, selection, sweep=None):
        self.variant, self.backbone, self.seed, self.cfg = variant, backbone, seed, cfg
        self.sweep = sweep  # None, or {"lambda0s", "betas"}: guidance scales chosen on validation
        self.name = f"{variant}_{backbone}_s{seed}"
        self.dir = directory
        self.main_guidance = cfg.sampling.guidance
        guidances = [self.main_guidance] + (list(JERK_GUIDANCES) if variant == METHOD else [])
        self.guidances = tuple(dict.fromkeys(guidances))
        self.selection = selection  # task_ids, episodes, split, max_steps
        self.trained_by = None  # an earlier Run whose training is identical (make_plan)
        from freqfm_jax.train import checkpoint as ckpt_lib

        # What fixes the trained weights. sampling.* and eval.* are read only at inference
        # (their values go to pipeline.run explicitly), so changing them re-evaluates a finished
        # run instead of refusing it.
        train_cfg = ckpt_lib.config_to_json(cfg)
        for key in ("resume", "sampling", "eval"):
            train_cfg.pop(key, None)
        train_cfg["train"].pop("workdir", None)
        self.spec = _json({"train_config": train_cfg})

    def eval_settings(self, guidance):
        """The settings an evaluation under `guidance` must have (its saved settings are
        compared); None while it waits for the sweep that chooses its lambda0."""
        s = self.cfg.sampling
        base = {**self.selection, "guidance": guidance, "num_steps": int(s.num_steps)}
        if self.sweep is None or guidance == "none":
            return _json({**base, "lambda0": float(s.lambda0), "beta": float(s.beta)})
        if guidance == "stb":  # lambda0 and beta are the sweep's outcome, not settings
            return _json({**base, "sweep": self.sweep})
        selected = self.selected_scales()  # cfg: STB-CFG's lambda0 (the sweep's stage 1 is CFG)
        return None if selected is None else _json({**base, "lambda0": selected["lambda0"]})

    def selected_scales(self):
        """{"lambda0", "beta"} the sweep of this run's policy selected, or None before it ran."""
        source = self.trained_by or self
        saved = source.path("eval_stb", "results.json")
        if not os.path.exists(saved):
            return None
        result = _read(saved)
        if not _settings_match(result["settings"], source.eval_settings("stb")):
            return None
        return result["sweep"]["selected"]

    def path(self, *parts):
        return os.path.join(self.dir, *parts)


def _json(x):
    """The value as it reads back from a JSON file (tuples -> lists, nan -> None, inf -> "inf")."""
    return json.loads(json.dumps(report.json_plain(x)))


def _read(path):
    with open(path) as f:
        return json.load(f)


def _settings_match(saved, wanted):
    """An evaluation's saved settings (pipeline.run's, a superset) against the wanted ones; a
    sweep's grids must match too, so a swept evaluation never stands in for an unswept one."""
    return wanted is not None and saved.get("sweep") == wanted.get("sweep") and all(
        saved.get(k) == v for k, v in wanted.items())


def _diff(a, b, prefix=""):
    """Paths where two JSON values differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: on disk {a!r}, now {b!r}"]


def make_plan(args):
    """Checks every name, override, config and the evaluation selection; -> [Run] in run order
    (the main pair first, so an interrupted job has the main table soonest)."""
    variants = _names("--variants", args.variants, config_lib.VARIANTS)
    backbones = _names("--backbones", args.backbones, BACKBONES)
    seeds = _ints("--seeds", args.seeds)
    if args.steps is not None and args.steps < 1:
        raise UsageError(f"--steps must be a positive integer, got {args.steps}")
    if args.eval_workers < 0:
        raise UsageError(f"--eval_workers must be >= 0, got {args.eval_workers}")
    if not args.sweep and (args.lambda0s is not None or args.betas is not None):
        raise UsageError("--lambda0s / --betas are --sweep's grids; add --sweep")
    sweep = ({"lambda0s": _scales("--lambda0s", args.lambda0s, DEFAULT_LAMBDA0S),
              "betas": _scales("--betas", args.betas, DEFAULT_BETAS)} if args.sweep else None)
    if sweep:
        from freqfm_jax import sampling

        try:
            for lam in sweep["lambda0s"]:
                sampling.Guidance(lambda0=lam)
            for beta in sweep["betas"]:
                sampling.Guidance(beta=beta)
        except ValueError as e:
            raise UsageError(f"--lambda0s / --betas: {e}") from None
    module = load_config_module(args.config)
    from freqfm_jax.evaluation import pipeline
    from freqfm_jax.evaluation import rollout as rollout_lib

    out = os.path.abspath(args.out)
    selection = None

    def build(variant, backbone, seed):
        nonlocal selection
        cfg = module.get_config(f"{variant},{backbone}")
        apply_overrides(cfg, args.overrides)
        cfg.seed = seed
        if args.steps is not None:
            cfg.train.steps = args.steps
        cfg.resume = True  # start fresh, or continue a killed run from its checkpoint
        cfg.eval.final_episodes = 0  # not the loop's own test run: ours, per guidance
        run_dir = os.path.join(out, "runs", f"{variant}_{backbone}_s{seed}")
        cfg.train.workdir = run_dir
        try:
            config_lib.validate(cfg)
            suites = _list(args.suites) if args.suites is not None else list(cfg.eval.suites)
            tasks = _list(args.tasks) if args.tasks is not None else list(cfg.eval.tasks)
            task_ids = rollout_lib.select_tasks(suites or None, tasks or None)
            rollout_lib.check_selection(task_ids, args.episodes, args.split)
            pipeline.check_settings(cfg.sampling.guidance, cfg.sampling.lambda0,
                                    cfg.sampling.beta, cfg.sampling.num_steps,
                                    cfg.eval.max_steps or None, 0, rollout_lib.REPLAN_EVERY)
            if not cfg.train.export:
                raise ValueError("config field 'train.export': the evaluations read "
                                 "the exported bundle; keep it True")
        except ValueError as e:
            raise UsageError(str(e)) from None
        sel = {"task_ids": task_ids, "episodes_per_task": args.episodes,
               "split": args.split, "max_steps": int(cfg.eval.max_steps) or None}
        if selection is not None and sel != selection:
            raise UsageError(f"the evaluation selection differs between runs ({sel} vs "
                             f"{selection}); give --tasks / --suites explicitly")
        selection = sel
        return Run(variant, backbone, seed, cfg, run_dir, sel, _json(sweep))

    runs = [build(v, b, s) for v in variants for b in backbones for s in seeds]
    # Variants that differ only in inference switches (no_budget is freqfm sampled with plain
    # CFG) train identical weights: one policy, trained in the directory of the first variant in
    # config_lib.VARIANTS order that trains them, whether or not this plan names it (so plans of
    # separate calls share it too), and evaluated under each guidance.
    def training(run):
        return json.dumps({k: v for k, v in run.spec["train_config"].items() if k != "variant"},
                          sort_keys=True)
    by_name = {run.name: run for run in runs}
    for run in runs:
        for variant in config_lib.VARIANTS[:config_lib.VARIANTS.index(run.variant)]:
            name = f"{variant}_{run.backbone}_s{run.seed}"
            source = by_name.get(name) or build(variant, run.backbone, run.seed)
            if training(source) == training(run):
                run.trained_by = by_name.setdefault(name, source)
                break
    for run in by_name.values():  # a different run already on disk under the same name: refuse,
        for name in ("spec.json", "result.json"):  # lose nothing
            if os.path.exists(run.path(name)):
                saved = _read(run.path(name))
                saved = saved["spec"] if name == "result.json" else saved
                diffs = _diff(saved["train_config"], run.spec["train_config"])
                if diffs:
                    raise UsageError(
                        f"{run.path(name)} was trained with other settings ({'; '.join(diffs)}); "
                        "use another --out or remove that run")
    order = {v: i for i, v in enumerate(variants)}
    runs.sort(key=lambda r: (r.variant not in MAIN_VARIANTS, seeds.index(r.seed),
                             backbones.index(r.backbone), order[r.variant]))
    runs.sort(key=lambda r: r.trained_by is not None)  # stable: shared runs after their source
    return runs, {"variants": variants, "backbones": backbones, "seeds": seeds,
                  "selection": selection, "sweep": _json(sweep)}


# --- one run: train (or resume / skip), then its evaluations -----------------------------------
def finished_result(run):
    """The run's result.json if it matches the current evaluation settings, else None."""
    if not os.path.exists(run.path("result.json")):
        return None
    result = _read(run.path("result.json"))
    evals = result.get("evals", {})
    if all(g in evals and evals[g]["settings"] == run.eval_settings(g) for g in run.guidances):
        return result
    return None


def train_run(run, log):
    if run.trained_by is not None:
        log(f"{run.name}: trains exactly as {run.trained_by.name}; reusing its policy")
        return train_run(run.trained_by, log)
    if os.path.exists(run.path("train.json")) and os.path.exists(run.path("export")):
        log(f"{run.name}: already trained ({run.path('train.json')})")
        return _read(run.path("train.json"))
    from freqfm_jax.train import loop

    os.makedirs(run.dir, exist_ok=True)
    with open(run.path("spec.json"), "w") as f:
        json.dump(run.spec, f, indent=2)
    t0 = time.perf_counter()
    result = loop.train(run.cfg)
    record = _json({"step": result["step"], "metrics": result["metrics"],
                    "export": result.get("export"), "wall_s": time.perf_counter() - t0})
    with open(run.path("train.json"), "w") as f:
        json.dump(record, f, indent=2)
    return record


def evaluate_run(run, guidance, log):
    """One evaluation of the run's exported policy through pipeline.run; reuses eval_<g>/ when
    its settings match. -> {"dir", "settings", "summary", "wall_s"} as read back from JSON."""
    if run.trained_by is not None:  # the source's policy; its eval_<g>/ if already there
        return evaluate_run(run.trained_by, guidance, log)
    if run.sweep is not None and guidance == "cfg":
        evaluate_run(run, "stb", log)  # its sweep selects the lambda0 standard CFG runs at
    out = run.path(f"eval_{guidance}")
    wanted = run.eval_settings(guidance)
    saved = os.path.join(out, "results.json")

    def record(result):
        rec = {"dir": out, "settings": wanted, "summary": result["summary"],
               "wall_s": result["settings"].get("wall_s"),
               "scales": {k: result["settings"][k] for k in ("lambda0", "beta")}}
        if "sweep" in result:
            rec["sweep"] = result["sweep"]
        return rec

    if os.path.exists(saved):
        result = _read(saved)
        if _settings_match(result["settings"], wanted):
            log(f"{run.name}: {guidance} evaluation already done ({saved})")
            return record(result)
    from freqfm_jax.evaluation import pipeline

    sel, s = run.selection, run.cfg.sampling
    scales = ({"do_sweep": True, "lambda0s": [float(x) for x in run.sweep["lambda0s"]],
               "betas": [float(x) for x in run.sweep["betas"]]}  # "inf" as JSON writes it
              if "sweep" in wanted else
              {"lambda0": float(wanted["lambda0"]), "beta": float(s.beta)})
    pipeline.run(run.dir, tasks=sel["task_ids"], episodes=sel["episodes_per_task"],
                 guidance=guidance, num_steps=int(s.num_steps), split=sel["split"],
                 max_steps=sel["max_steps"], out=out,
                 log=lambda m: log(f"{run.name} [{guidance}] {m}"), **scales)
    return record(_read(saved))  # the summary exactly as written (nan -> None), for every reader


def submit_evaluations(pool, run, log):
    """[future of {guidance: evaluation}]: one per guidance, or under --sweep one for all of
    them in turn (standard CFG waits for STB-CFG's sweep; no two writers of one eval dir)."""
    if run.sweep is None:
        return [pool.submit(lambda g=g: {g: evaluate_run(run, g, log)}) for g in run.guidances]
    return [pool.submit(lambda: {g: evaluate_run(run, g, log) for g in run.guidances})]


def run_record(run, train, evals, made_by):
    return {"name": run.name, "variant": run.variant, "backbone": run.backbone,
            "seed": run.seed, "dir": run.dir, "main_guidance": run.main_guidance,
            "spec": run.spec, "train": train, "evals": evals, "made_by": made_by}


# --- tables ----------------------------------------------------------------------------------
def _summaries(runs, variant, backbone, seeds, guidance=None):
    """[summary] of the finished runs of (variant, backbone) in seed order, under `guidance`
    (default: each run's own), and the seeds they cover."""
    out, got = [], []
    for seed in seeds:
        r = runs.get(f"{variant}_{backbone}_s{seed}")
        if r is None:
            continue
        g = guidance or r["main_guidance"]
        if g in r["evals"]:
            out.append(r["evals"][g]["summary"])
            got.append(seed)
    return out, got


def _paired(runs, a, b, backbone, seeds, guidance_a=None, guidance_b=None):
    """Summaries of a and b on the seeds both have (so deltas pair seed by seed)."""
    sa, seeds_a = _summaries(runs, a, backbone, seeds, guidance_a)
    sb, seeds_b = _summaries(runs, b, backbone, seeds, guidance_b)
    common = [s for s in seeds_a if s in seeds_b]
    return ([sa[seeds_a.index(s)] for s in common], [sb[seeds_b.index(s)] for s in common],
            common)


def compute_tables(record):
    runs, plan = record["runs"], record["plan"]
    groups = list(dict.fromkeys(plan["suites"])) + ["overall"]
    seeds = plan["seeds"]
    tables = {"groups": groups, "main": {}, "ablations": {}, "jerk": {}}
    for bb in plan["backbones"]:
        main = {"rows": {}, "delta": {}}
        for v in MAIN_VARIANTS:
            s, got = _summaries(runs, v, bb, seeds)
            main["rows"][v] = {"seeds": got, **{g: report.seed_stats(s, g) for g in groups}}
        fa, tb, common = _paired(runs, METHOD, REFERENCE, bb, seeds)
        main["delta"] = {"seeds": common, **{g: report.paired_delta(fa, tb, g) for g in groups}}
        tables["main"][bb] = main

        abl = {}
        for v in plan["variants"]:
            s, got = _summaries(runs, v, bb, seeds)
            row = {"seeds": got, **{g: report.seed_stats(s, g) for g in groups}}
            for ref in (METHOD, REFERENCE):
                a, b, _ = _paired(runs, v, ref, bb, seeds)
                row[f"delta_vs_{ref}"] = (report.paired_delta(a, b, "overall")
                                          if v != ref else None)
            abl[v] = row
        tables["ablations"][bb] = abl

        cfg_s, stb_s, common = _paired(runs, METHOD, METHOD, bb, seeds, *JERK_GUIDANCES)
        jerk = {"seeds": common}
        for g, s in zip(JERK_GUIDANCES, (cfg_s, stb_s)):
            jerk[g] = {grp: report.seed_stats(s, grp) for grp in groups}
        c, b = jerk["cfg"]["overall"], jerk["stb"]["overall"]
        jerk["stb_vs_cfg_jerk"] = None  # relative change of the mean jerk, STB-CFG vs CFG
        if c and b and c["mean_jerk"] and b["mean_jerk"] is not None:
            jerk["stb_vs_cfg_jerk"] = b["mean_jerk"] / c["mean_jerk"] - 1
        jerk["stb_minus_cfg_success"] = report.paired_delta(stb_s, cfg_s, "overall")
        jerk["scales"] = _scales_used(record, METHOD, bb, "stb")
        tables["jerk"][bb] = jerk
    return tables


def _scales_used(record, variant, backbone, guidance):
    """[{"seed", "lambda0", "beta"}] the variant's evaluations under `guidance` ran at (chosen by
    --sweep, or the config's)."""
    out = []
    for seed in record["plan"]["seeds"]:
        r = record["runs"].get(f"{variant}_{backbone}_s{seed}")
        ev = r and r["evals"].get(guidance)
        if ev:
            scales = ev.get("scales") or record["sampling_of"][variant]  # older records: config
            out.append({"seed": seed, "lambda0": scales["lambda0"], "beta": scales["beta"]})
    return out


def _scale_text(scales, key):
    """'1' or '1, 2 (seeds 0, 1)' for one of lambda0 / beta."""
    values = [f"{s[key]:g}" if isinstance(s[key], (int, float)) else str(s[key]) for s in scales]
    if not values:
        return "?"
    if len(set(values)) == 1:
        return values[0]
    return f"{', '.join(values)} (seeds {', '.join(str(s['seed']) for s in scales)})"


def _header(record, title):
    plan, sel = record["plan"], record["plan"]["selection"]
    done = sum(1 for r in record["runs"].values() if r.get("evals"))
    git = record["git"]
    max_steps = f" (at most {sel['max_steps']} agent steps)" if sel["max_steps"] else ""
    # Runs finished by other commands (earlier calls, or all of them under --tables_only).
    others = {json.dumps(m, sort_keys=True): m for r in record["runs"].values()
              if (m := r.get("made_by")) and m["command"] != record["command"]}
    made = [f"runs made by `{m['command']}` (commit {m['commit'][:12]}, {m['date']})"
            for m in others.values()]
    if any(not r.get("made_by") for r in record["runs"].values()):
        made.append("some runs record no command (finished before runs recorded theirs)")
    lines = [f"`{record['command']}`", "", *[f"- {m}" for m in made], *([""] if made else []),
             (f"commit {git['commit'][:12]}{' (uncommitted changes)' if git['dirty'] else ''} · "
             f"{record['date']} · seeds {', '.join(map(str, plan['seeds']))} · "
             f"{plan['steps']} train steps · {sel['split']} split, "
             f"{sel['episodes_per_task']} episodes per task of tasks "
             f"{', '.join(map(str, sel['task_ids']))}{max_steps} · "
             f"{done}/{record['plan']['num_runs']} runs finished"), "", f"# {title}", "", ""]
    return "\n".join(lines)


def _group_label(g):
    return "Overall" if g == "overall" else g.capitalize()


MAIN_LEGEND = (
    "Success rate (%) [95% Wilson interval of the pooled episodes]; with several training seeds "
    "the mean ± sample sd over seeds. Δ: {method} − {ref} in percentage points, paired seed by "
    "seed, [95% Newcombe interval of the pooled episodes]. † the paired temporal Flow Matching "
    "baseline: same architecture, data, optimizer, training budget and evaluation protocol. "
    "Each policy is evaluated with its variant's own guidance (in parentheses); {scales}.\n")


def _scales_legend(record):
    if record["plan"].get("sweep"):
        return ("guided policies at the λ0, then β, each selected on the validation split "
                "(sweep.md)")
    s = record["sampling_of"].get(METHOD) or next(iter(record["sampling_of"].values()))
    return f"guidance scales λ0 = {s['lambda0']:g}, β = {s['beta']:g} as configured (no sweep)"


def main_markdown(record, tables):
    text = _header(record, "Success rate per suite: temporal Flow Matching vs FreqFM")
    groups = tables["groups"]
    for bb in record["plan"]["backbones"]:
        m, label = tables["main"][bb], BACKBONE_LABELS[bb]
        g_ref = record["guidance_of"].get(REFERENCE, "?")
        g_met = record["guidance_of"].get(METHOD, "?")
        rows = [[f"{label}† (temporal FM, {g_ref})"] + [report.rate_cell(m["rows"][REFERENCE][g])
                                                          for g in groups],
                [f"FreqFM ({label}, {g_met})"] + [report.rate_cell(m["rows"][METHOD][g])
                                                   for g in groups],
                ["**Δ**"] + [report.delta_cell(m["delta"][g]) for g in groups]]
        text += f"## {label}\n\n" + report.markdown_table(
            ["Method"] + [_group_label(g) for g in groups], rows) + "\n"
    return text + MAIN_LEGEND.format(method=METHOD, ref=REFERENCE, scales=_scales_legend(record))


def ablations_markdown(record, tables):
    text = _header(record, "Ablations")
    groups = tables["groups"]
    for bb in record["plan"]["backbones"]:
        label = BACKBONE_LABELS[bb]
        rows = []
        for v in sorted(record["plan"]["variants"],
                        key=lambda v: list(ABLATION_LABELS).index(v) if v in ABLATION_LABELS
                        else len(ABLATION_LABELS)):
            row = tables["ablations"][bb][v]
            deltas = [("—" if v == ref else report.delta_cell(row[f"delta_vs_{ref}"]))
                      for ref in (METHOD, REFERENCE)]
            rows.append([ABLATION_LABELS.get(v, v).format(bb=label),
                         record["guidance_of"].get(v, "?")]
                        + [report.rate_cell(row[g]) for g in groups] + deltas)
        text += f"## {label}\n\n" + report.markdown_table(
            ["Variant", "guidance"] + [_group_label(g) for g in groups]
            + ["Δ vs FreqFM (overall)", "Δ vs temporal (overall)"], rows) + "\n"
    return text + (
        "Success rate (%) [95% Wilson interval]; mean ± sd over seeds when several. Δ columns: "
        "percentage points of overall success, paired by seed, [95% Newcombe interval]. "
        "Time-Domain Components: time coordinates with the per-timestep counterparts of all "
        "three stages; each w/o variant removes one component from FreqFM "
        "(config.VARIANT_SWITCHES);"
        " w/o Transport Budget is standard CFG, the β → ∞ limit of STB-CFG at the same λ0.\n")


def jerk_markdown(record, tables):
    text = _header(record, "Trajectory smoothness: standard CFG vs STB-CFG at the same λ0 "
                           "(the FreqFM policy)")
    groups = tables["groups"]
    for bb in record["plan"]["backbones"]:
        j, label = tables["jerk"][bb], BACKBONE_LABELS[bb]
        lam, beta = _scale_text(j["scales"], "lambda0"), _scale_text(j["scales"], "beta")
        chosen = " (selected on the validation split)" if record["plan"].get("sweep") else ""
        rel = j["stb_vs_cfg_jerk"]
        rows = [["Standard CFG (β → ∞)"] + [report.rate_cell(j["cfg"][g]) for g in groups]
                + [report.jerk_cell(j["cfg"]["overall"]), "—"],
                [f"STB-CFG (β = {beta})"]
                + [report.rate_cell(j["stb"][g]) for g in groups]
                + [report.jerk_cell(j["stb"]["overall"]),
                   "-" if rel is None else f"{100 * rel:+.1f}%"]]
        text += (f"## FreqFM ({label}), λ0 = {lam}{chosen}\n\n" + report.markdown_table(
            ["Guidance"] + [f"{_group_label(g)} success %" for g in groups]
            + ["Mean abs. jerk (rad/s³)", "Jerk vs CFG"], rows) + "\n")
    return text + (
        "One trained FreqFM policy per seed, evaluated twice on the same initial states. Jerk: "
        "per episode the time average of ||Δ³q|| / dt³ over the commanded arm joint targets of "
        "the executed agent steps, averaged over episodes (freqfm_jax/evaluation/metrics.py); "
        "mean ± sd over seeds when several. Success: % [95% Wilson interval].\n")


def _swept_policies(record, backbone):
    """(variant, seed, sweep) of every finished swept policy of one backbone, in plan order."""
    for v in record["plan"]["variants"]:
        for seed in record["plan"]["seeds"]:
            r = record["runs"].get(f"{v}_{backbone}_s{seed}")
            ev = r and r["evals"].get("stb")
            if ev and "sweep" in ev:
                yield v, seed, ev["sweep"]


def _variant_label(variant, backbone):
    return (ABLATION_LABELS.get(variant, variant).format(bb=BACKBONE_LABELS[backbone])
            .replace("&emsp;", ""))


def sweep_markdown(record, tables):
    """Validation success (%) of every swept policy at each lambda0 (stage 1, beta = inf) and
    each beta (stage 2, at the chosen lambda0); * marks the choice."""
    grids = record["plan"]["sweep"]
    text = _header(record, "Guidance scales selected on the validation split")
    head = (["Variant", "seed"] + [f"λ0 = {x:g}" for x in grids["lambda0s"]]
            + [f"β = {x}" if isinstance(x, str) else f"β = {x:g}" for x in grids["betas"]])
    for bb in record["plan"]["backbones"]:
        rows = []
        for v, seed, sw in _swept_policies(record, bb):
            cells = []
            for stage, key in (("lambda0", "lambda0"), ("beta", "beta")):
                for row in sw[stage]:
                    mark = "*" if row[key] == sw["selected"][key] else ""
                    cells.append(f"{100 * row['success_rate']:.1f}{mark}")
            rows.append([_variant_label(v, bb), str(seed)] + cells)
        text += f"## {BACKBONE_LABELS[bb]}\n\n" + (
            report.markdown_table(head, rows) if rows else "no swept run finished yet\n") + "\n"
    return text + (
        "Stage 1 runs STB-CFG at β = ∞ (standard CFG) over the λ0 grid; stage 2 freezes the best "
        "λ0 and runs the β grid (freqfm_jax/evaluation/sweep.py; ties go to the smaller value). "
        "Standard CFG evaluations (jerk.md, w/o Transport Budget) use the same λ0. "
        f"Validation split, {record['plan']['selection']['episodes_per_task']} episodes per "
        "task.\n")


def _scale_order(scale):
    return float("inf") if scale == "inf" else float(scale)  # beta = inf (standard CFG) last


def sweep_figure(record, path):
    """sweep.md as a PNG: validation success against lambda0 (stage 1, beta = inf) and against
    beta at the chosen lambda0 (stage 2), one line per swept policy, each choice ringed. Returns
    the matplotlib Figure, or None when no swept policy has finished. The two stages of a backbone
    share their y axis, so a flat beta row looks flat."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    backbones = [bb for bb in record["plan"]["backbones"] if any(_swept_policies(record, bb))]
    if not backbones:
        return None
    betas = sorted({r["beta"] for bb in backbones for _, _, sw in _swept_policies(record, bb)
                    for r in sw["beta"]}, key=_scale_order)
    several_seeds = len(record["plan"]["seeds"]) > 1
    fig = Figure(figsize=(11.0, 3.8 * len(backbones)))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(backbones), 2, squeeze=False, sharey="row")
    for (lam_ax, beta_ax), bb in zip(axes, backbones):
        for i, (v, seed, sw) in enumerate(_swept_policies(record, bb)):
            style = {"color": f"C{i % 10}"}
            label = _variant_label(v, bb) + (f", seed {seed}" if several_seeds else "")
            for ax, stage, x_of in ((lam_ax, "lambda0", float),
                                    (beta_ax, "beta", betas.index)):
                rows = sorted(sw[stage], key=lambda r: _scale_order(r[stage]))
                ax.plot([x_of(r[stage]) for r in rows], [100 * r["success_rate"] for r in rows],
                        "o-", label=label, **style)
                chosen = next(r for r in rows if r[stage] == sw["selected"][stage])
                ax.plot([x_of(chosen[stage])], [100 * chosen["success_rate"]], "o", ms=13,
                        mfc="none", mew=1.5, **style)
        lam_ax.set(xlabel="λ0 (stage 1, β = ∞)", ylabel="validation success %",
                   title=f"{BACKBONE_LABELS[bb]}: guidance strength")
        beta_ax.set(xlabel="β (stage 2, at the chosen λ0)", ylabel="validation success %",
                    title=f"{BACKBONE_LABELS[bb]}: transport budget")
        beta_ax.set_xticks(range(len(betas)),
                           ["∞ (CFG)" if b == "inf" else f"{b:g}" for b in betas])
        beta_ax.legend(fontsize=7)
        for ax in (lam_ax, beta_ax):
            ax.grid(True, alpha=0.3)
    fig.suptitle(f"Guidance scales selected on the validation split (ringed; "
                 f"{record['plan']['selection']['episodes_per_task']} episodes per task)")
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png", dpi=100)
    return fig


def write_outputs(out, record):
    record["tables"] = compute_tables(record)
    os.makedirs(out, exist_ok=True)
    writers = [("main.md", main_markdown), ("ablations.md", ablations_markdown),
               ("jerk.md", jerk_markdown)]
    if record["plan"].get("sweep"):
        writers.append(("sweep.md", sweep_markdown))
    for name, fn in writers:
        with open(os.path.join(out, name), "w") as f:
            f.write(fn(record, record["tables"]))
    if record["plan"].get("sweep"):
        try:
            sweep_figure(record, os.path.join(out, "sweep.png"))
        except ImportError:
            print("[paper_tables] no matplotlib: sweep.png not drawn "
                  "(pip install 'freqfm-jax[plot]')", flush=True)
    tmp = os.path.join(out, ".results.json.tmp")
    with open(tmp, "w") as f:
        json.dump(report.json_plain(record), f, indent=2)
    os.replace(tmp, os.path.join(out, "results.json"))


# --- main ------------------------------------------------------------------------------------
def git_state():
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                    cwd=ROOT, capture_output=True, text=True,
                                    check=False).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown (no git checkout)", False
    return {"commit": commit, "dirty": dirty}


def _fmt_s(s):
    s = round(s)
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _setup_jax(cache):
    from absl import logging

    from freqfm_jax import compile_cache

    compile_cache.enable(cache)

    logging.set_verbosity(logging.WARNING)  # orbax / tfds log every file at INFO (as train.py)


def main(argv=None) -> dict:
    """Runs the plan; returns the record written to OUT/results.json."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    runs, plan = make_plan(args)  # every check before any training
    out = os.path.abspath(args.out)
    _setup_jax(args.jax_cache)

    def log(message):
        print(f"[paper_tables] {message}", flush=True)

    first = runs[0].cfg
    record = {
        "command": shlex.join(["python", "scripts/paper_tables.py"] + argv), "argv": argv,
        "python": sys.executable, "cwd": os.getcwd(), "git": git_state(),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "plan": {**plan, "config": args.config, "overrides": args.overrides,
                 "steps": int(first.train.steps), "suites": sorted(
                     {_suite(t) for t in plan["selection"]["task_ids"]}, key=_suite_order),
                 "num_runs": len(runs), "eval_workers": args.eval_workers},
        "guidance_of": {r.variant: r.main_guidance for r in runs},
        "sampling_of": {r.variant: {"lambda0": float(r.cfg.sampling.lambda0),
                                    "beta": float(r.cfg.sampling.beta),
                                    "num_steps": int(r.cfg.sampling.num_steps)} for r in runs},
        "runs": {}, "skipped": [],
    }
    finished = {r.name: finished_result(r) for r in runs}
    todo = [r for r in runs if finished[r.name] is None]
    log(f"{len(runs)} runs ({len(runs) - len(todo)} finished already, {len(todo)} to do) "
        f"under {os.path.join(out, 'runs')}")
    for r in runs:
        if finished[r.name] is not None:
            record["runs"][r.name] = finished[r.name]
            record["skipped"].append(r.name)
    write_outputs(out, record)
    if args.tables_only:
        missing = [r.name for r in todo]
        log(f"tables of {len(runs) - len(todo)} finished runs written to {out}"
            + (f"; not finished (left out): {', '.join(missing)}" if missing else ""))
        return record
    made_by = {"command": record["command"], "commit": record["git"]["commit"],
               "date": record["date"]}

    pool = (concurrent.futures.ThreadPoolExecutor(args.eval_workers)
            if args.eval_workers and todo else None)
    pending = {}  # name -> (run, train record, [future of {guidance: evaluation}], t0)
    t_start, done = time.perf_counter(), 0

    def finish(run, train, evals, t0):
        result = run_record(run, train, evals, made_by)
        result["wall_s"] = time.perf_counter() - t0
        with open(run.path("result.json"), "w") as f:
            json.dump(report.json_plain(result), f, indent=2)
        record["runs"][run.name] = _json(result)
        write_outputs(out, record)
        log(f"{run.name}: done in {_fmt_s(result['wall_s'])}; tables updated in {out}")

    def collect(wait=False):
        for name in list(pending):
            run, train, futures, t0 = pending[name]
            if wait or all(f.done() for f in futures):
                evals = {}
                for f in futures:
                    evals.update(f.result())  # re-raises a failure
                evals = {g: evals[g] for g in run.guidances}
                del pending[name]
                finish(run, train, evals, t0)

    try:
        for i, run in enumerate(todo):
            elapsed = time.perf_counter() - t_start
            eta = (f"ETA ~{_fmt_s(elapsed / done * (len(todo) - done))}" if done
                   else "ETA after the first run")
            log(f"run {i + 1}/{len(todo)} {run.name}: train {run.cfg.train.steps} steps, "
                f"evaluate {', '.join(run.guidances)} | elapsed {_fmt_s(elapsed)} | {eta}")
            t0 = time.perf_counter()
            if run.trained_by is not None:  # its source's evaluations first (no two writers)
                collect(wait=True)
            os.makedirs(run.dir, exist_ok=True)
            train = train_run(run, log)
            if pool is None or run.trained_by is not None:
                evals = {g: evaluate_run(run, g, log) for g in run.guidances}
                finish(run, train, evals, t0)
            else:
                pending[run.name] = (run, train, submit_evaluations(pool, run, log), t0)
                collect()
            done += 1
        collect(wait=True)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    log(f"all {len(runs)} runs finished in {_fmt_s(time.perf_counter() - t_start)}: "
        f"{', '.join(os.path.join(out, n) for n in ('main.md', 'ablations.md', 'jerk.md', 'results.json'))}")
    return record


def _suite(task_id):
    from freqfm_jax.sim import tasks as tasks_lib

    return tasks_lib.get(task_id).suite


def _suite_order(suite):
    from freqfm_jax.sim import tasks as tasks_lib

    return tasks_lib.SUITES.index(suite)


if __name__ == "__main__":
    try:
        main()
    except UsageError as e:
        sys.exit(f"scripts/paper_tables.py: error: {e}")
