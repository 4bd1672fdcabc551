"""Running the plan: each run trains (or resumes a killed training, or reuses a finished one),
then its evaluations run (with --perturb the main pair's robustness evaluation too), in this
thread or in a pool while the next runs train. A run is done when its result.json exists;
evaluations whose saved settings match are not repeated."""
import concurrent.futures
import json
import os
import shutil
import time

from freqfm_jax.evaluation import report
from freqfm_jax.paper import plan as plan_lib
from freqfm_jax.paper.plan import read_json, round_trip, settings_match
from freqfm_jax.paper.render import write_outputs


def finished_result(run):
    """The run's result.json if it matches the current evaluation settings (and jerk study),
    else None."""
    if not os.path.exists(run.path("result.json")):
        return None
    result = read_json(run.path("result.json"))
    evals = result.get("evals", {})
    if not all(g in evals and evals[g]["settings"] == run.eval_settings(g)
               for g in run.guidances):
        return None
    if run.study is not None:
        points = plan_lib.study_points(run.study)
        study = result.get("study") or []
        if [p["settings"] for p in study] != [run.study_settings(p) for p in points]:
            return None
    if run.perturb is not None and (result.get("robustness") or {}).get(
            "settings") != run.robustness_settings():
        return None
    return result


def _record(out, wanted, result):
    """What the run records of one evaluation (its results.json, as read back)."""
    rec = {"dir": out, "settings": wanted, "summary": result["summary"],
           "wall_s": result["settings"].get("wall_s"),
           "scales": {k: result["settings"][k] for k in ("lambda0", "beta")}}
    for key in ("sweep", "episodes", "sampler"):  # episodes: the tables pair on them
        if key in result:
            rec[key] = result[key]
    return rec


def train_run(run, log):
    """The run's train.json record: trained now, resumed, or read back (trained before, or by
    the run it shares its training with). Training afresh removes the run's evaluations on disk
    (of a run restored without its weights), so that none of them is reused for new weights."""
    if run.trained_by is not None:
        log(f"{run.name}: trains exactly as {run.trained_by.name}; reusing its policy")
        return train_run(run.trained_by, log)
    if os.path.exists(run.path("train.json")) and os.path.exists(run.path("export")):
        log(f"{run.name}: already trained ({run.path('train.json')})")
        return read_json(run.path("train.json"))
    from freqfm_jax import experiment
    from freqfm_jax.train import checkpoint as ckpt_lib

    # Continue a killed training from its checkpoint, else start afresh (resume=True on a
    # workdir without one is refused).
    run.cfg.resume = ckpt_lib.has_checkpoint(run.cfg.train.workdir)
    os.makedirs(run.dir, exist_ok=True)
    if not run.cfg.resume:  # new weights: evaluations on disk (e.g. restored) are of others
        stale = [n for n in sorted(os.listdir(run.dir)) if n.startswith("eval_")
                 or n in (plan_lib.STUDY_DIR, plan_lib.ROBUSTNESS_DIR, "result.json")]
        for name in stale:
            path = run.path(name)
            if os.path.isdir(path):
                shutil.rmtree(path)
            else:
                os.remove(path)
        if stale:
            log(f"{run.name}: trains afresh; removed the evaluations of earlier weights "
                f"({', '.join(stale)})")
    with open(run.path("spec.json"), "w") as f:
        json.dump(run.spec, f, indent=2)
    t0 = time.perf_counter()
    result = experiment.run(run.cfg)  # trains and exports; eval.final_episodes is 0 here
    record = round_trip({"step": result["step"], "metrics": result["metrics"],
                         "export": result.get("export"), "wall_s": time.perf_counter() - t0})
    with open(run.path("train.json"), "w") as f:
        json.dump(record, f, indent=2)
    return record


def evaluate_run(run, guidance, log, envs=None):
    """One evaluation of the run's exported policy through pipeline.run (in `envs`, an
    evaluation.rollout.EnvCache: the runs of one architecture share its compiled programs; None:
    a new one); reuses eval_<g>/ when its settings match. -> {"dir", "settings", "summary",
    "wall_s"} as read back from JSON."""
    if run.trained_by is not None:  # the source's policy; its eval_<g>/ if already there
        return evaluate_run(run.trained_by, guidance, log, envs)
    if run.sweep is not None and guidance == "cfg":
        evaluate_run(run, "stb", log, envs)  # its sweep selects the lambda0 standard CFG runs at
    out = run.path(f"eval_{guidance}")
    wanted = run.eval_settings(guidance)
    saved = os.path.join(out, "results.json")
    if os.path.exists(saved):
        result = read_json(saved)
        if settings_match(result["settings"], wanted):
            log(f"{run.name}: {guidance} evaluation already done ({saved})")
            return _record(out, wanted, result)
    from freqfm_jax.evaluation import pipeline

    sel, s = run.selection, run.cfg.sampling
    scales = ({"do_sweep": True, "lambda0s": [float(x) for x in run.sweep["lambda0s"]],
               "betas": [float(x) for x in run.sweep["betas"]],  # "inf" as JSON writes it
               "sweep_episodes": run.sweep.get("episodes_per_task")}
              if "sweep" in wanted else
              {"lambda0": float(wanted["lambda0"]), "beta": float(s.beta)})
    pipeline.run(run.dir, tasks=sel["task_ids"], episodes=sel["episodes_per_task"],
                 guidance=guidance, num_steps=int(s.num_steps), split=sel["split"],
                 max_steps=sel["max_steps"], deterministic=sel["deterministic"], out=out,
                 init_states=sel.get("init_states", "registry"),
                 log=lambda m: log(f"{run.name} [{guidance}] {m}"), envs=envs, **scales)
    return _record(out, wanted, read_json(saved))  # as written (nan -> None), as read back


def _saved(out, wanted):
    """results.json under `out` if its settings match `wanted`, else None."""
    path = os.path.join(out, "results.json")
    if os.path.exists(path):
        result = read_json(path)
        if settings_match(result["settings"], wanted):
            return result
    return None


def evaluate_study(run, log, envs=None):
    """The jerk study of the run's policy (plan.study_points of run.study) on the plan's
    selection at the study's episodes per task (plan.study_selection), one evaluation per
    point under <run>/jerk_study/<point>/ (pipeline.run_grid: a guidance kind's points side by
    side; a killed study keeps its finished chunks, and points whose settings match are not
    repeated), in `envs` as evaluate_run. -> [{"guidance",
    "lambda0", "beta", **evaluation record}] in point order."""
    source = run.trained_by or run  # the policy's own directory
    points = plan_lib.study_points(run.study)
    outs = [source.path(plan_lib.STUDY_DIR, plan_lib.point_name(p)) for p in points]
    todo = [(*p, out) for p, out in zip(points, outs)
            if _saved(out, run.study_settings(p)) is None]
    if todo:
        from freqfm_jax.evaluation import pipeline

        sel, s = plan_lib.study_selection(run.selection, run.study), run.cfg.sampling
        log(f"{run.name}: jerk study, {len(todo)} of {len(points)} evaluations to run")
        pipeline.run_grid(source.dir, todo, tasks=sel["task_ids"],
                          episodes=sel["episodes_per_task"], num_steps=int(s.num_steps),
                          split=sel["split"], max_steps=sel["max_steps"],
                          log=lambda m: log(f"{run.name} [study] {m}"),
                          deterministic=sel["deterministic"],
                          init_states=sel.get("init_states", "registry"), envs=envs)
    records = []
    for p, out in zip(points, outs):
        wanted = run.study_settings(p)
        result = _saved(out, wanted)
        if result is None:
            raise RuntimeError(f"{out}: the jerk-study evaluation {p} left no results.json "
                               "with its settings")
        records.append({"guidance": p[0], "lambda0": p[1], "beta": round_trip(p[2]),
                        **_record(out, wanted, result)})
    return records


def evaluate_robustness(run, log, envs=None):
    """The robustness evaluation of the run's policy (--perturb: evaluation/robustness.py via
    pipeline.run, in `envs` as evaluate_run) at its main guidance and scales, into
    <run>/robustness/; reused when its
    settings match. -> {"dir", "settings", "summary" and "episodes" (level 0's), "robustness"
    {family: {"task_ids", "left_out", "levels"}}, "families_left_out", "wall_s"}, as read
    back."""
    source = run.trained_by or run  # the policy's own bundle
    if run.sweep is not None and run.main_guidance != "none":
        evaluate_run(run, run.main_guidance, log, envs)  # its sweep selects the scales
    out = run.path(plan_lib.ROBUSTNESS_DIR)
    wanted = run.robustness_settings()
    result = _saved(out, wanted)
    if result is None:
        from freqfm_jax.evaluation import pipeline

        sel = run.selection
        log(f"{run.name}: robustness evaluation {run.perturb['spec']}")
        pipeline.run(source.dir, tasks=sel["task_ids"], episodes=wanted["episodes_per_task"],
                     guidance=wanted["guidance"], lambda0=float(wanted["lambda0"]),
                     beta=float(wanted["beta"]), num_steps=wanted["num_steps"],
                     split=sel["split"], max_steps=sel["max_steps"],
                     deterministic=sel["deterministic"], out=out,
                     init_states=sel.get("init_states", "registry"), perturb=wanted["perturb"],
                     log=lambda m: log(f"{run.name} [robustness] {m}"), envs=envs)
        result = _saved(out, wanted)
        if result is None:
            raise RuntimeError(f"{out}: the robustness evaluation left no results.json with its "
                               "settings")
    return {"dir": out, "settings": wanted, "summary": result["summary"],
            "episodes": result["episodes"], "robustness": result["robustness"],
            "families_left_out": result.get("families_left_out", []),
            "wall_s": result["settings"].get("wall_s")}


def expert_floor(selection, out, log, evaluate=True):
    """The scripted experts on the plan's selection (OUT/expert/): {"dir", "settings",
    "summary", "episodes"}, evaluated now unless done with these settings (or `evaluate` is
    False: then None)."""
    directory = os.path.join(out, plan_lib.EXPERT_DIR)
    wanted = plan_lib.expert_settings(selection)
    result = _saved(directory, wanted)
    if result is None and evaluate:
        from freqfm_jax.evaluation import pipeline

        log("scripted experts: evaluating the jerk floor")
        pipeline.run_expert(selection["task_ids"], selection["episodes_per_task"],
                            selection["split"], selection["max_steps"], directory,
                            log=lambda m: log(f"expert {m}"),
                            deterministic=selection["deterministic"],
                            init_states=selection.get("init_states", "registry"))
        result = _saved(directory, wanted)
    if result is None:
        return None
    return {"dir": directory, "settings": wanted, "summary": result["summary"],
            "episodes": result["episodes"]}


STUDY = "study"  # submit_evaluations' key of the jerk study (no guidance is named so)
ROBUSTNESS = "robustness"  # and of the robustness evaluation


def submit_evaluations(pool, run, log, envs=None):
    """[future of {guidance: evaluation}]: one per guidance, or under --sweep one for all of
    them in turn (standard CFG waits for STB-CFG's sweep; no two writers of one eval dir), the
    robustness evaluation (its scales are the sweep's) last in it; with a jerk study one more,
    {STUDY: evaluate_study's records}, and without --sweep one more for the robustness
    evaluation, {ROBUSTNESS: evaluate_robustness's record}."""
    robust = run.perturb is not None
    if run.sweep is None:
        futures = [pool.submit(lambda g=g: {g: evaluate_run(run, g, log, envs)})
                   for g in run.guidances]
        if robust:
            futures.append(pool.submit(lambda: {ROBUSTNESS: evaluate_robustness(run, log, envs)}))
    else:
        def in_turn():
            done = {g: evaluate_run(run, g, log, envs) for g in run.guidances}
            return ({**done, ROBUSTNESS: evaluate_robustness(run, log, envs)} if robust
                    else done)
        futures = [pool.submit(in_turn)]
    if run.study is not None:
        futures.append(pool.submit(lambda: {STUDY: evaluate_study(run, log, envs)}))
    return futures


def run_record(run, train, evals, made_by, study=None, robustness=None):
    record = {"name": run.name, "variant": run.variant, "backbone": run.backbone,
              "seed": run.seed, "dir": run.dir, "main_guidance": run.main_guidance,
              "spec": run.spec, "train": train, "evals": evals, "made_by": made_by}
    if study is not None:
        record["study"] = study
    if robustness is not None:
        record["robustness"] = robustness
    return record


def execute(todo, record, out, eval_workers, log, envs=None):
    """Trains and evaluates the runs of `todo` in order, adding each finished one to
    record["runs"] and rewriting the outputs; with eval_workers, evaluations run in that many
    threads while the next runs train (at most eval_workers runs trained and not yet
    evaluated); all of them in one evaluation.rollout.EnvCache, `envs` (None: a new one), so
    that the runs of one architecture compile their programs once."""
    made_by = {"command": record["command"], "commit": record["git"]["commit"],
               "date": record["date"]}
    if envs is None and todo:
        from freqfm_jax.evaluation import rollout as rollout_lib

        envs = rollout_lib.EnvCache()
    pool = (concurrent.futures.ThreadPoolExecutor(eval_workers)
            if eval_workers and todo else None)
    pending = {}  # name -> (run, train record, [future of {guidance: evaluation}], t0)
    t_start, done = time.perf_counter(), 0

    def finish(run, train, evals, t0, study=None, robustness=None):
        result = run_record(run, train, evals, made_by, study, robustness)
        result["wall_s"] = time.perf_counter() - t0
        with open(run.path("result.json"), "w") as f:
            f.write(report.dumps(result))
        record["runs"][run.name] = round_trip(result)
        write_outputs(out, record)
        log(f"{run.name}: done in {format_duration(result['wall_s'])}; tables updated in {out}")

    def collect(wait=False):
        for name in list(pending):
            run, train, futures, t0 = pending[name]
            if wait or all(f.done() for f in futures):
                evals = {}
                for f in futures:
                    evals.update(f.result())  # re-raises a failure
                study, robustness = evals.get(STUDY), evals.get(ROBUSTNESS)
                evals = {g: evals[g] for g in run.guidances}
                del pending[name]
                finish(run, train, evals, t0, study, robustness)

    try:
        for i, run in enumerate(todo):
            elapsed = time.perf_counter() - t_start
            eta = (f"ETA ~{format_duration(elapsed / done * (len(todo) - done))}" if done
                   else "ETA after the first run")
            robust = f", robustness {run.perturb['spec']}" if run.perturb else ""
            log(f"run {i + 1}/{len(todo)} {run.name}: train {run.cfg.train.steps} steps, "
                f"evaluate {', '.join(run.guidances)}{robust} | elapsed "
                f"{format_duration(elapsed)} | {eta}")
            t0 = time.perf_counter()
            if run.trained_by is not None:  # its source's evaluations first (no two writers)
                collect(wait=True)
            if pool is not None:  # train no further ahead than the workers evaluate: a run
                while len(pending) >= eval_workers:  # cut off mid-way is lost with its machine
                    concurrent.futures.wait(
                        [f for _, _, fs, _ in pending.values() for f in fs if not f.done()],
                        return_when=concurrent.futures.FIRST_COMPLETED)
                    collect()
            os.makedirs(run.dir, exist_ok=True)
            train = train_run(run, log)
            if pool is None or run.trained_by is not None:
                evals = {g: evaluate_run(run, g, log, envs) for g in run.guidances}
                study = evaluate_study(run, log, envs) if run.study is not None else None
                robustness = (evaluate_robustness(run, log, envs) if run.perturb is not None
                              else None)
                finish(run, train, evals, t0, study, robustness)
            else:
                pending[run.name] = (run, train, submit_evaluations(pool, run, log, envs), t0)
                collect()
            done += 1
        collect(wait=True)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def format_duration(s):
    s = round(s)
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
