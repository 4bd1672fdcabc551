"""The plan: one Run per (variant, backbone, seed), every name, override and setting checked
before anything is trained, and the settings a run on disk is matched against."""
import json
import os

from freqfm_jax import config as config_lib
from freqfm_jax.evaluation import report
from freqfm_jax.evaluation.sweep import DEFAULT_BETAS, DEFAULT_LAMBDA0S

BACKBONES = ("pi0", "pi05")
MAIN_VARIANTS = ("temporal", "freqfm")  # main.md: the paired baseline and the method
REFERENCE, METHOD = MAIN_VARIANTS
JERK_GUIDANCES = ("cfg", "stb")  # jerk.md: the METHOD policy under both, at the same lambda0
STUDY_DIR = "jerk_study"  # a METHOD run's jerk-study evaluations: <run>/jerk_study/<point>/
EXPERT_DIR = "expert"  # the scripted experts' evaluation (the jerk floor): OUT/expert/
ROBUSTNESS_DIR = "robustness"  # a main run's robustness evaluation (--perturb): <run>/robustness/
# Set by the command's own flags; --set may not touch them.
RESERVED = {"variant": "--variants", "model.backbone": "--backbones", "seed": "--seeds",
            "train.steps": "--steps", "train.workdir": "--out", "resume": "(resumed when killed)",
            "eval.final_episodes": "--episodes (this script runs the evaluations)"}
PERTURBED = MAIN_VARIANTS  # --perturb evaluates the robustness of the main pair's policies


class UsageError(ValueError):
    """A bad command line: raised before anything is trained."""


def round_trip(x):
    """The value as it reads back from a JSON file (tuples -> lists, nan -> None, inf -> "inf")."""
    return json.loads(json.dumps(report.json_plain(x)))


def read_json(path):
    with open(path) as f:
        return json.load(f)


def settings_match(saved, wanted):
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


def study_points(grids):
    """The jerk study's evaluations [(guidance, lambda0, beta)] over grids {"lambda0s", "betas"}:
    lambda0 = 0 once (w0 = 0: conditional sampling, the same at every beta; run as "cfg"), then
    per lambda0 > 0 standard CFG (beta = inf) and STB-CFG at each finite beta (STB-CFG at
    beta = inf is that CFG row). Grid order, lambda0 first."""
    betas = [float(b) for b in grids["betas"] if float(b) != float("inf")]
    points = []
    for lam in (float(x) for x in grids["lambda0s"]):
        points.append(("cfg", lam, float("inf")))
        if lam > 0:
            points += [("stb", lam, b) for b in betas]
    return points


def study_selection(selection, study):
    """The evaluation `selection` at the jerk study's episodes per task (`study`'s own under
    --study_episodes: the first of the same initial states), which the experts' floor shares."""
    episodes = (study or {}).get("episodes_per_task") or selection["episodes_per_task"]
    return {**selection, "episodes_per_task": int(episodes)}


def point_name(point):
    """The directory name of a study point: e.g. "stb_lambda1_beta0.5"."""
    guidance, lam, beta = point
    return f"{guidance}_lambda{lam:g}_beta{beta:g}"


def expert_settings(selection):
    """The settings the scripted experts' evaluation must have (pipeline.run_expert's)."""
    return round_trip({"agent": "expert", **selection})


class Run:
    def __init__(self, variant, backbone, seed, cfg, directory, selection, sweep=None,
                 study=None, perturb=None):
        self.variant, self.backbone, self.seed, self.cfg = variant, backbone, seed, cfg
        # None, or {"lambda0s", "betas"[, "episodes_per_task"]}: guidance scales chosen on
        # validation (at that many episodes per task; absent: the selection's)
        self.sweep = sweep
        self.study = study  # None, or {"lambda0s", "betas"}: the jerk study's grids (METHOD)
        # None, or {"spec": a --perturb spec, "episodes_per_task"}: its robustness evaluation
        self.perturb = perturb
        self.name = f"{variant}_{backbone}_s{seed}"
        self.dir = directory
        self.main_guidance = cfg.sampling.guidance
        guidances = [self.main_guidance] + (list(JERK_GUIDANCES) if variant == METHOD else [])
        self.guidances = tuple(dict.fromkeys(guidances))
        # task_ids, episodes, split, max_steps, deterministic (and init_states unless the
        # registry's)
        self.selection = selection
        self.trained_by = None  # an earlier Run whose training is identical (make_plan)
        from freqfm_jax.train import checkpoint as ckpt_lib

        # What fixes the trained weights. sampling.* and eval.* are read only at inference
        # (their values go to pipeline.run explicitly), so changing them re-evaluates a finished
        # run instead of refusing it.
        train_cfg = ckpt_lib.config_to_json(cfg)
        for key in ("resume", "sampling", "eval"):
            train_cfg.pop(key, None)
        train_cfg["train"].pop("workdir", None)
        self.spec = round_trip({"train_config": train_cfg})

    def eval_settings(self, guidance):
        """The settings an evaluation under `guidance` must have (its saved settings are
        compared); None while it waits for the sweep that chooses its lambda0."""
        s = self.cfg.sampling
        base = {**self.selection, "guidance": guidance, "num_steps": int(s.num_steps)}
        if self.sweep is None or guidance == "none":
            return round_trip({**base, "lambda0": float(s.lambda0), "beta": float(s.beta)})
        if guidance == "stb":  # lambda0 and beta are the sweep's outcome, not settings
            return round_trip({**base, "sweep": self.sweep})
        selected = self.selected_scales()  # cfg: STB-CFG's lambda0 (the sweep's stage 1 is CFG)
        return None if selected is None else round_trip({**base, "lambda0": selected["lambda0"]})

    def study_settings(self, point):
        """The settings a jerk-study evaluation at point (guidance, lambda0, beta) must have
        (at the study's episodes per task, --study_episodes, where it has its own)."""
        guidance, lam, beta = point
        return round_trip({**study_selection(self.selection, self.study), "guidance": guidance,
                           "num_steps": int(self.cfg.sampling.num_steps), "lambda0": lam,
                           "beta": beta})

    def robustness_settings(self):
        """The settings its robustness evaluation must have: the main guidance at the main
        evaluation's scales (under --sweep the selected ones; None before the sweep ran) on the
        plan's selection at --perturb_episodes, and the spec; None without --perturb."""
        if self.perturb is None:
            return None
        g, s = self.main_guidance, self.cfg.sampling
        scales = {"lambda0": float(s.lambda0), "beta": float(s.beta)}
        if self.sweep is not None and g != "none":
            selected = self.selected_scales()
            if selected is None:
                return None
            scales = {"lambda0": selected["lambda0"],
                      "beta": selected["beta"] if g == "stb" else float(s.beta)}
        return round_trip({**self.selection, "guidance": g, "num_steps": int(s.num_steps),
                           **scales, "perturb": self.perturb["spec"],
                           "episodes_per_task": self.perturb["episodes_per_task"]})

    def selected_scales(self):
        """{"lambda0", "beta"} the sweep of this run's policy selected, or None before it ran."""
        source = self.trained_by or self
        saved = source.path("eval_stb", "results.json")
        if not os.path.exists(saved):
            return None
        result = read_json(saved)
        if not settings_match(result["settings"], source.eval_settings("stb")):
            return None
        return result["sweep"]["selected"]

    def path(self, *parts):
        return os.path.join(self.dir, *parts)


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


def _scales(flag, text, default):
    """A --sweep grid: distinct numbers (their ranges: sampling.Guidance)."""
    if text is None:
        return [float(x) for x in default]
    return _distinct(flag, text, float, "numbers")


def _grids(args):
    """The guidance grids {"lambda0s", "betas"} (checked) of --sweep and --jerk_study -> (the
    sweep's or None, the study's or None): one pair of grids for both."""
    study = args.jerk_study
    if not (args.sweep or study) and (args.lambda0s is not None or args.betas is not None):
        raise UsageError("--lambda0s / --betas are the grids of --sweep and --jerk_study; add "
                         "one of them")
    if args.sweep_episodes is not None and not args.sweep:
        raise UsageError("--sweep_episodes sets the validation sweep's episodes per task; add "
                         "--sweep")
    if args.study_episodes is not None and not study:
        raise UsageError("--study_episodes sets the jerk study's episodes per task; add "
                         "--jerk_study")
    if not (args.sweep or study):
        return None, None
    grids = {"lambda0s": _scales("--lambda0s", args.lambda0s, DEFAULT_LAMBDA0S),
             "betas": _scales("--betas", args.betas, DEFAULT_BETAS)}
    from freqfm_jax import sampling

    try:
        for lam in grids["lambda0s"]:
            sampling.Guidance(lambda0=lam)
        for beta in grids["betas"]:
            sampling.Guidance(beta=beta)
    except ValueError as e:
        raise UsageError(f"--lambda0s / --betas: {e}") from None
    if study and not any(lam > 0 for lam in grids["lambda0s"]):
        raise UsageError("--jerk_study needs a lambda0 > 0 in --lambda0s (lambda0 = 0 is "
                         "unguided)")
    sweep = grids if args.sweep else None
    if sweep is not None and args.sweep_episodes is not None:
        sweep = {**grids, "episodes_per_task": args.sweep_episodes}  # recorded with its grids
    study = grids if study else None
    if study is not None and args.study_episodes is not None:
        study = {**grids, "episodes_per_task": args.study_episodes}  # likewise
    return sweep, study


def _load_config(args, variant, backbone, seed, run_dir):
    """The run's config: --config's, --set, then the settings this command owns."""
    for item in args.overrides:
        field = item.partition("=")[0].strip()
        if field in RESERVED:
            raise UsageError(f"--set {field}: set by {RESERVED[field]}, not by --set")
    own = [f"seed={seed}", f"train.workdir={run_dir}",
           "eval.final_episodes=0"]  # not the loop's own test run: ours, per guidance
    if args.steps is not None:
        own.append(f"train.steps={args.steps}")
    try:
        return config_lib.load(args.config, f"{variant},{backbone}", [*args.overrides, *own])
    except config_lib.OverrideError as e:
        raise UsageError(f"--set {e}") from None
    except ValueError as e:
        raise UsageError(str(e)) from None


def make_plan(args):
    """Checks every name, override, config and the evaluation selection; -> ([Run] in run order
    (the main pair first, so an interrupted job has the main table soonest), the plan's record)."""
    variants = _names("--variants", args.variants, config_lib.VARIANTS)
    backbones = _names("--backbones", args.backbones, BACKBONES)
    seeds = _distinct("--seeds", args.seeds, int, "integers")
    if args.steps is not None and args.steps < 1:
        raise UsageError(f"--steps must be a positive integer, got {args.steps}")
    if args.eval_workers < 0:
        raise UsageError(f"--eval_workers must be >= 0, got {args.eval_workers}")
    sweep, study = _grids(args)
    if args.study_seeds is not None:
        if study is None:
            raise UsageError("--study_seeds names the jerk study's seeds; add --jerk_study")
        chosen = _distinct("--study_seeds", args.study_seeds, int, "integers")
        if not set(chosen) <= set(seeds):
            raise UsageError(f"--study_seeds {args.study_seeds}: not all of them are in --seeds "
                             f"{args.seeds}")
        study = {**study, "seeds": chosen}  # recorded with its grids
    if args.perturb is None and args.perturb_episodes is not None:
        raise UsageError("--perturb_episodes sets the robustness evaluation's episodes; add "
                         "--perturb")
    if args.perturb is not None and METHOD not in variants and REFERENCE not in variants:
        raise UsageError(f"--perturb evaluates the {REFERENCE} and {METHOD} policies: add one "
                         "of them to --variants")
    from freqfm_jax.evaluation import pipeline
    from freqfm_jax.evaluation import rollout as rollout_lib
    from freqfm_jax.sim import libero_states
    from freqfm_jax.sim import tasks as tasks_lib

    out = os.path.abspath(args.out)
    selection = None

    def build(variant, backbone, seed):
        nonlocal selection
        run_dir = os.path.join(out, "runs", f"{variant}_{backbone}_s{seed}")
        cfg = _load_config(args, variant, backbone, seed, run_dir)
        try:
            suites = _list(args.suites) if args.suites is not None else list(cfg.eval.suites)
            tasks = _list(args.tasks) if args.tasks is not None else list(cfg.eval.tasks)
            task_ids = tasks_lib.select_tasks(suites or None, tasks or None)
            tasks_lib.check_selection(task_ids, args.episodes, args.split)
            if sweep is not None and "episodes_per_task" in sweep:
                tasks_lib.check_selection(task_ids, sweep["episodes_per_task"], "validation")
            if study is not None and "episodes_per_task" in study:
                tasks_lib.check_selection(task_ids, study["episodes_per_task"], args.split)
            libero_states.check_episodes(cfg.eval.init_states, args.episodes)
            pipeline.check_settings(cfg.sampling.guidance, cfg.sampling.lambda0,
                                    cfg.sampling.beta, cfg.sampling.num_steps,
                                    cfg.eval.max_steps or None, 0, rollout_lib.REPLAN_EVERY)
            if not cfg.train.export:
                raise ValueError("config field 'train.export': the evaluations read "
                                 "the exported bundle; keep it True")
            perturb = _perturb(args, cfg, task_ids)
        except ValueError as e:
            raise UsageError(str(e)) from None
        sel = {"task_ids": task_ids, "episodes_per_task": args.episodes,
               "split": args.split, "max_steps": int(cfg.eval.max_steps) or None,
               "deterministic": bool(cfg.eval.deterministic)}
        if cfg.eval.init_states != "registry":  # absent: the registry's, as before the option
            sel["init_states"] = cfg.eval.init_states
        if selection is not None and sel != selection:
            raise UsageError(f"the evaluation selection differs between runs ({sel} vs "
                             f"{selection}); give --tasks / --suites explicitly")
        selection = sel
        studied = variant == METHOD and seed in (study or {}).get("seeds", [seed])
        return Run(variant, backbone, seed, cfg, run_dir, sel, round_trip(sweep),
                   round_trip(study) if studied else None,
                   perturb if variant in PERTURBED else None)

    if study is not None and METHOD not in variants:
        raise UsageError(f"--jerk_study studies the {METHOD} policy: add {METHOD} to --variants")
    runs = [build(v, b, s) for v in variants for b in backbones for s in seeds]
    _share_training(runs, build)
    order = {v: i for i, v in enumerate(variants)}
    runs.sort(key=lambda r: (r.variant not in MAIN_VARIANTS, seeds.index(r.seed),
                             backbones.index(r.backbone), order[r.variant]))
    runs.sort(key=lambda r: r.trained_by is not None)  # stable: shared runs after their source
    perturbed = [r.perturb for r in runs if r.perturb is not None]
    return runs, {"variants": variants, "backbones": backbones, "seeds": seeds,
                  "selection": selection, "sweep": round_trip(sweep),
                  "jerk_study": round_trip(study),
                  "perturb": round_trip(perturbed[0]) if perturbed else None}


def _perturb(args, cfg, task_ids):
    """--perturb / --perturb_episodes -> None or {"spec", "episodes_per_task"}, checked against
    the selection and the config's observation (an image family needs a pixel policy; "all"
    leaves them out of a state policy's evaluation); ValueError otherwise."""
    if args.perturb is None:
        return None
    from freqfm_jax.evaluation import pipeline
    from freqfm_jax.sim import libero_states
    from freqfm_jax.sim import tasks as tasks_lib

    episodes = args.episodes if args.perturb_episodes is None else args.perturb_episodes
    try:
        tasks_lib.check_selection(task_ids, episodes, args.split)
        libero_states.check_episodes(cfg.eval.init_states, episodes)
    except ValueError as e:
        raise ValueError(f"--perturb_episodes: {e}") from None
    try:
        pipeline.check_perturb(args.perturb, task_ids, observation=cfg.model.observation)
    except ValueError as e:
        raise ValueError(f"--perturb: {e}") from None
    return {"spec": args.perturb.strip(), "episodes_per_task": int(episodes)}


def _share_training(runs, build):
    """Variants that differ only in inference switches (no_budget is freqfm sampled with plain
    CFG) train identical weights: one policy, trained in the directory of the first variant in
    config_lib.VARIANTS order that trains them, whether or not this plan names it (so plans of
    separate calls share it too), and evaluated under each guidance. Sets Run.trained_by, and
    refuses a different run already on disk under a plan's name (losing nothing)."""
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
    for run in by_name.values():
        for name in ("spec.json", "result.json"):
            if os.path.exists(run.path(name)):
                saved = read_json(run.path(name))
                saved = saved["spec"] if name == "result.json" else saved
                diffs = _diff(saved["train_config"], run.spec["train_config"])
                if diffs:
                    raise UsageError(
                        f"{run.path(name)} was trained with other settings ({'; '.join(diffs)}); "
                        "use another --out or remove that run")


def suite_of(task_id):
    from freqfm_jax.sim import tasks as tasks_lib

    return tasks_lib.get(task_id).suite


def suite_order(suite):
    from freqfm_jax.sim import tasks as tasks_lib

    return tasks_lib.SUITES.index(suite)
