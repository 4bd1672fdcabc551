"""Evaluate an exported policy end to end: check settings, (sweep,) roll out, report, videos.

`run(...)` is eval.py's body; `train_evaluator(cfg)` builds what training calls every
`eval.every` steps.
"""
import os
import time

from freqfm_jax import bundle as bundle_lib
from freqfm_jax import observation as observation_lib
from freqfm_jax import policy as policy_lib
from freqfm_jax import sampling as sampling_lib
from freqfm_jax.evaluation import agents as agents_lib
from freqfm_jax.evaluation import metrics
from freqfm_jax.evaluation import report
from freqfm_jax.evaluation import robustness
from freqfm_jax.evaluation import rollout as rollout_lib
from freqfm_jax.evaluation import sweep as sweep_lib
from freqfm_jax.sim import experts
from freqfm_jax.sim import libero_states
from freqfm_jax.sim import tasks as tasks_lib

# In an evaluation's output directory: the sweep's finished stages, so that a killed sweep
# resumes (sweep.sweep's progress).
SWEEP_PROGRESS = "sweep_progress.json"
EXPERT_OBSERVATION = "state"  # the scripted expert plans from the simulator's state, no image


class RequestError(ValueError):
    """A request the loaded bundle cannot serve (found once it is read, before any compile)."""


def check_settings(guidance, lambda0, beta, num_steps, max_steps, videos, replan_every,
                   deterministic=True, init_states="registry"):
    """Checks the overrides (None: the bundle's) before the bundle is even read."""
    rollout_lib.check_deterministic(deterministic)
    libero_states.check_source(init_states)
    sampling_lib.Guidance().replace(kind=guidance, lambda0=lambda0, beta=beta,
                                    num_steps=num_steps)
    if max_steps is not None and int(max_steps) < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    if int(videos) < 0:
        raise ValueError(f"videos must be >= 0, got {videos}")
    if int(replan_every) < 1:
        raise ValueError(f"replan_every must be >= 1, got {replan_every}")


def check_request(checkpoint, suites=None, tasks=None, episodes=50, guidance=None, lambda0=None,
                  beta=None, num_steps=None, split="test", do_sweep=False, videos=0,
                  max_steps=None, replan_every=rollout_lib.REPLAN_EVERY, deterministic=True,
                  init_states="registry", perturb=None, sweep_episodes=None):
    """run's checks, without JAX: -> (the bundle dir, the task ids); ValueError otherwise."""
    task_ids = tasks_lib.select_tasks(suites, tasks)
    tasks_lib.check_selection(task_ids, episodes, split)
    if sweep_episodes is not None:
        if not do_sweep:
            raise ValueError("--sweep_episodes sets the validation sweep's episodes per task: "
                             "add --sweep")
        tasks_lib.check_selection(task_ids, sweep_episodes, "validation")
    check_settings(guidance, lambda0, beta, num_steps, max_steps, videos, replan_every,
                   deterministic, init_states)
    libero_states.check_episodes(init_states, episodes)
    check_perturb(perturb, task_ids, do_sweep, videos)
    if do_sweep and guidance not in (None, "stb"):
        raise ValueError(f"--sweep selects STB-CFG's lambda0 then beta; guidance must be 'stb', "
                         f"got {guidance!r}")
    return bundle_lib.locate(checkpoint), task_ids


def check_perturb(perturb, task_ids, do_sweep=False, videos=0, observation=None):
    """A --perturb spec (None: none) against the rest of the request and the agent's
    observation mode (None: not known yet); ValueError otherwise."""
    if perturb is None:
        return None
    specs = robustness.check(perturb, task_ids, observation)
    if do_sweep:
        raise ValueError("--perturb evaluates given guidance scales: run the sweep (--sweep) "
                         "without it first")
    if int(videos):
        raise ValueError("--perturb renders no videos: leave --videos at 0")
    return specs


def observation_mode(policy) -> str:
    return policy.config.model.get("observation", "state")


def evaluate_policy(policy, task_ids, episodes, split="test", guidance=None, lambda0=None,
                    beta=None, num_steps=None, max_steps=None, videos=0, model_state=None,
                    replan_every=rollout_lib.REPLAN_EVERY, envs=None, log=None,
                    deterministic=True, init_states="registry"):
    """-> (summary (metrics.summarize), Rollouts). guidance, lambda0, beta, num_steps: None keeps
    the bundle's. model_state: weights other than the bundle's (training's current EMA), traced,
    so repeated calls reuse the compiled rollout. deterministic: rollout.compiler_options'.
    init_states: rollout.evaluate's ("registry" or "libero")."""
    spec = policy.guidance.replace(kind=guidance, lambda0=lambda0, beta=beta, num_steps=num_steps)
    make_agent = agents_lib.agent_maker(policy, spec, replan_every, model_state)
    rollouts = rollout_lib.evaluate(make_agent, task_ids, episodes, split, max_steps,
                                    videos=videos, envs=envs, log=log,
                                    deterministic=deterministic, init_states=init_states)
    return metrics.summarize(rollouts), rollouts


def _evaluate_and_write(policy, bundle, task_ids, episodes, split, guidance, lambda0, beta,
                        num_steps, max_steps, videos, replan_every, envs, out, log, t0,
                        result=None, sweep_grids=None, deterministic=True,
                        init_states="registry", perturb=None) -> dict:
    """One test-style evaluation of a loaded policy -> its result dict (summary, settings,
    episodes, title; "sampler" for guided kinds: metrics.sampler_diagnostics), written to `out`
    as JSON + markdown (+ GIFs) when given. result: entries to keep (a sweep)."""
    result = dict(result or {})
    spec = policy.guidance.replace(kind=guidance, lambda0=lambda0, beta=beta, num_steps=num_steps)
    settings, title = _settings(policy, bundle, task_ids, episodes, split, spec, max_steps,
                                replan_every, deterministic, init_states, sweep_grids, perturb)
    if perturb:
        mode = observation_mode(policy)
        result.update(robustness.evaluate(
            agents_lib.agent_maker(policy, spec, replan_every), task_ids, episodes,
            check_perturb(perturb, task_ids, observation=mode), split, max_steps, envs, log,
            deterministic, init_states, observation=mode))
        settings["wall_s"] = time.perf_counter() - t0
        result.update(settings=settings, title=f"{title}, perturbations {perturb}")
        if out:
            result["paths"] = robustness.write(out, result)
        return result
    summary, rollouts = evaluate_policy(
        policy, task_ids, episodes, split, spec.kind, spec.lambda0, spec.beta, spec.num_steps,
        max_steps, videos, replan_every=replan_every, envs=envs, log=log,
        deterministic=deterministic, init_states=init_states)
    settings["wall_s"] = time.perf_counter() - t0
    return _write_result(policy, rollouts, result, settings, title, out, init_states, videos)


def _write_result(policy, rollouts, result, settings, title, out, init_states, videos=0):
    """An evaluation's result dict from its Rollouts (summary, per-episode outcomes, sampler
    diagnostics of guided kinds), written to `out` as JSON + markdown (+ GIFs) when given."""
    result.update(summary=metrics.summarize(rollouts), settings=settings,
                  episodes=metrics.episode_outcomes(rollouts, init_states=init_states),
                  title=title)
    sampler = metrics.sampler_diagnostics(rollouts, policy.sampler_stats.radius_sq)
    if sampler is not None:
        result["sampler"] = sampler
    if out:
        result["paths"] = report.write(out, result)
        if videos:
            size = (policy.config.model.image_size if observation_lib.uses_pixels(
                policy.config.model.get("observation", "state")) else report.VIDEO_IMAGE_SIZE)
            result["paths"]["videos"] = report.write_videos(os.path.join(out, "videos"),
                                                            rollouts, size)
    return result


def _settings(policy, bundle, task_ids, episodes, split, spec, max_steps, replan_every,
              deterministic, init_states, sweep_grids=None, perturb=None):
    """-> (the settings an evaluation records and is matched on, its title)."""
    settings = {"checkpoint": bundle, "variant": policy.config.variant, "split": split,
                "episodes_per_task": int(episodes), "task_ids": task_ids, "guidance": spec.kind,
                "lambda0": spec.lambda0, "beta": spec.beta, "num_steps": spec.num_steps,
                "max_steps": max_steps, "num_wait_steps": rollout_lib.NUM_WAIT_STEPS,
                "replan_every": int(replan_every), "deterministic": bool(deterministic),
                "init_states": init_states,
                # the grids the validation sweep chose lambda0 and beta from (None: given)
                "sweep": sweep_grids, "perturb": perturb}
    title = (f"{policy.config.variant} ({spec.kind}, lambda0={spec.lambda0:g}, "
             f"beta={spec.beta:g}), {_states_label(split, init_states)}, {episodes} episodes "
             f"per task")
    return settings, title


def _states_label(split, init_states):
    return split if init_states == "registry" else f"LIBERO's initial states ({split} seeds)"


def run(checkpoint, suites=None, tasks=None, episodes=50, guidance=None, lambda0=None, beta=None,
        num_steps=None, split="test", do_sweep=False, videos=0, out=None, max_steps=None,
        replan_every=rollout_lib.REPLAN_EVERY, lambda0s=sweep_lib.DEFAULT_LAMBDA0S,
        betas=sweep_lib.DEFAULT_BETAS, log=print, deterministic=True,
        init_states="registry", perturb=None, envs=None, sweep_episodes=None) -> dict:
    """Everything is checked before JAX compiles anything. Returns the result dict (summary,
    settings, optional sweep, sampler diagnostics of guided kinds, paths) and writes it to `out`
    as JSON + markdown (+ GIFs). deterministic: compile with XLA's deterministic options
    (rollout.compiler_options). init_states: the test evaluation's initial states, "registry"
    or "libero" (rollout.evaluate); a sweep selects on the validation split's registry states.
    perturb: a robustness spec "FAMILY[:LEVEL]" (evaluation/robustness.py; None: none).
    envs: the rollout.EnvCache to evaluate in (None: a new one); a cache kept across calls
    reuses its compiled programs for every bundle of the same architecture. sweep_episodes:
    the validation sweep's episodes per task (None: `episodes`), recorded with its grids; with
    `out`, the sweep keeps its finished stages in out/SWEEP_PROGRESS, and a rerun of the same
    request resumes from them."""
    bundle, task_ids = check_request(checkpoint, suites, tasks, episodes, guidance, lambda0,
                                     beta, num_steps, split, do_sweep, videos, max_steps,
                                     replan_every, deterministic, init_states, perturb,
                                     sweep_episodes)
    t0 = time.perf_counter()
    policy = policy_lib.load(bundle)
    log(f"[eval] loaded {bundle} (variant {policy.config.variant})")
    try:  # what needs the bundle's config, before anything compiles
        check_perturb(perturb, task_ids, observation=observation_mode(policy))
    except ValueError as e:
        raise RequestError(str(e)) from None
    envs = envs or rollout_lib.EnvCache()
    result = {}
    if do_sweep:
        guidance = "stb"
        result["sweep"] = sweep_lib.sweep(
            policy, task_ids, sweep_episodes or episodes, lambda0s, betas, num_steps, max_steps,
            envs, log, deterministic, progress=out and os.path.join(out, SWEEP_PROGRESS),
            identity={"checkpoint": bundle})
        lambda0 = result["sweep"]["selected"]["lambda0"]
        beta = result["sweep"]["selected"]["beta"]
    grids = ({"lambda0s": [float(x) for x in lambda0s], "betas": [float(x) for x in betas]}
             if do_sweep else None)
    if grids is not None and sweep_episodes is not None:
        grids["episodes_per_task"] = int(sweep_episodes)
    return _evaluate_and_write(policy, bundle, task_ids, episodes, split, guidance, lambda0, beta,
                               num_steps, max_steps, videos, replan_every, envs, out, log, t0,
                               result, grids, deterministic, init_states, perturb)


# The most episodes one scene's batch of a side-by-side grid holds (run_grid): the points of a
# sampler go in chunks of as many as fit (at 50 episodes of the largest scene's 13 tasks, six).
GRID_BATCH_EPISODES = 4096


def run_grid(checkpoint, points, tasks=None, episodes=50, num_steps=None, split="test",
             max_steps=None, replan_every=rollout_lib.REPLAN_EVERY, log=print,
             deterministic=True, init_states="registry", envs=None,
             batch_episodes=GRID_BATCH_EPISODES) -> list:
    """run() at several guidance settings of one bundle: points [(guidance, lambda0, beta,
    out)], each written to its `out` as run() writes it -> a result per point, in order. All
    points are checked first; the bundle is loaded once. The points of one sampler run side by
    side (rollout.evaluate's replicas, per-episode scales: agents.with_scales) in chunks of as
    many as keep every scene's batch within `batch_episodes`, the chunks of a sampler one
    program per scene (the last padded with copies of its last point); standard CFG's points
    run as STB-CFG's at beta = inf, the same velocity (sampling.guided_velocity), in `envs`
    (run()'s); a chunk's points are written as it ends, so a killed grid keeps its finished
    chunks. Each point scores as its own evaluation would, up to float rounding (a batch of
    another size); settings["side_by_side"] records the chunk's width."""
    points = [(g, lam, beta, out) for g, lam, beta, out in points]
    if not points:
        raise ValueError("run_grid needs at least one (guidance, lambda0, beta, out) point")
    if int(batch_episodes) < 1:
        raise ValueError(f"batch_episodes must be >= 1, got {batch_episodes}")
    bundle, task_ids = check_request(checkpoint, tasks=tasks, episodes=episodes,
                                     num_steps=num_steps, split=split, max_steps=max_steps,
                                     replan_every=replan_every, deterministic=deterministic,
                                     init_states=init_states)
    for g, lam, beta, out in points:
        check_settings(g, lam, beta, num_steps, max_steps, 0, replan_every, deterministic,
                       init_states)
        if not out:
            raise ValueError(f"point ({g}, {lam}, {beta}) has no output directory")
    policy = policy_lib.load(bundle)
    log(f"[eval] loaded {bundle} (variant {policy.config.variant}): {len(points)} settings")
    envs = envs or rollout_lib.EnvCache()
    largest = max(rollout_lib.scene_episodes(task_ids, episodes, tasks_lib.get(t).scene)
                  for t in task_ids)
    results = [None] * len(points)
    samplers = {}  # the points by the sampler that runs them (agents.sampled_as)
    for i, (g, *_rest) in enumerate(points):
        samplers.setdefault(agents_lib.sampled_as(sampling_lib.Guidance(kind=g)).kind,
                            []).append(i)
    for kind, members in samplers.items():
        width = max(1, min(len(members), int(batch_episodes) // largest))
        for c in range(0, len(members), width):
            chunk = members[c:c + width]
            t0 = time.perf_counter()
            specs = [policy.guidance.replace(kind=points[i][0], lambda0=points[i][1],
                                             beta=points[i][2], num_steps=num_steps)
                     for i in chunk]
            log("[eval] " + ", ".join(f"{sp.kind} lambda0={sp.lambda0:g} beta={sp.beta:g}"
                                       for sp in specs))
            sampled = [agents_lib.sampled_as(sp) for sp in specs]
            parts = rollout_lib.evaluate_scales(
                agents_lib.agent_maker(policy, sampled[0], replan_every),
                [(sp.lambda0, sp.beta) for sp in sampled], task_ids, episodes, split, width,
                max_steps=max_steps, envs=envs, log=log, deterministic=deterministic,
                init_states=init_states)
            for i, spec, rollouts in zip(chunk, specs, parts):
                settings, title = _settings(policy, bundle, task_ids, episodes, split, spec,
                                            max_steps, replan_every, deterministic,
                                            init_states)
                settings.update(wall_s=time.perf_counter() - t0, side_by_side=width)
                results[i] = _write_result(policy, rollouts, {}, settings, title,
                                           points[i][3], init_states)
    return results


def run_expert(tasks, episodes=50, split="test", max_steps=None, out=None, envs=None,
               log=print, deterministic=True, init_states="registry", perturb=None) -> dict:
    """The scripted experts (sim.experts.expert_agent) on the evaluation protocol and initial
    states that policies see: a floor of the jerk (and a ceiling of success). Returns and
    writes the result dict as run() does (settings name agent "expert"). init_states:
    "registry" or "libero" (rollout.evaluate). perturb: as run()'s (the expert reads the
    simulator's state and no instruction, so state_noise and language leave it as it is, and it
    sees no image: "all" runs the state families, an image family is refused)."""
    task_ids = tasks_lib.select_tasks(None, tasks)
    tasks_lib.check_selection(task_ids, episodes, split)
    libero_states.check_episodes(init_states, episodes)
    specs = check_perturb(perturb, task_ids, observation=EXPERT_OBSERVATION)
    if max_steps is not None and int(max_steps) < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    deterministic = rollout_lib.check_deterministic(deterministic)
    envs = envs or rollout_lib.EnvCache()
    t0 = time.perf_counter()
    rollouts = rollout_lib.evaluate(experts.expert_agent, task_ids, episodes, split, max_steps,
                                    envs=envs, log=log, deterministic=deterministic,
                                    init_states=init_states)
    title = f"scripted expert, {_states_label(split, init_states)}, {episodes} episodes per task"
    if specs:
        result = robustness.evaluate(experts.expert_agent, task_ids, episodes, specs, split,
                                     max_steps, envs, log, deterministic, init_states, rollouts,
                                     observation=EXPERT_OBSERVATION)
        title += f", perturbations {perturb}"
    else:
        result = {"summary": metrics.summarize(rollouts),
                  "episodes": metrics.episode_outcomes(rollouts, init_states=init_states)}
    settings = {"agent": "expert", "split": split, "episodes_per_task": int(episodes),
                "task_ids": task_ids, "max_steps": max_steps, "deterministic": deterministic,
                "init_states": init_states, "num_wait_steps": rollout_lib.NUM_WAIT_STEPS,
                "perturb": perturb, "wall_s": time.perf_counter() - t0}
    result.update(settings=settings, title=title)
    if out:
        result["paths"] = (robustness.write if specs else report.write)(out, result)
    return result


def train_evaluator(cfg, log=None):
    """Training's evaluator, built from cfg.eval (as big_vision builds its evaluators): checks the
    selection now, before training starts, and returns
    `make(graphdef, stats, tokenizer) -> evaluate(ema_model_state) -> flat metrics`, which
    train/loop.py calls once it knows the run's model and statistics. The metrics are
    {"eval/success", "eval/success/<suite>", "eval/jerk_joint", "eval/jerk_action",
    "eval/length"} on cfg.eval's selection
    with cfg.sampling's scales; the rollout compiles on the first call and is reused afterwards
    (the weights are traced)."""
    e = cfg.eval
    deterministic = rollout_lib.check_deterministic(e.deterministic)
    task_ids = tasks_lib.select_tasks(tuple(e.suites), tuple(e.tasks))
    tasks_lib.check_selection(task_ids, int(e.episodes_per_task), e.split)
    envs = rollout_lib.EnvCache()

    def make(graphdef, stats, tokenizer):
        policy = policy_lib.Policy(cfg, stats, graphdef, None, tokenizer)

        def evaluate(model_state):
            summary, _ = evaluate_policy(
                policy, task_ids, int(e.episodes_per_task), e.split, e.guidance or None,
                max_steps=int(e.max_steps) or None, model_state=model_state, envs=envs, log=log,
                deterministic=deterministic)
            out = {"eval/success": summary["overall"]["success_rate"],
                   "eval/jerk_joint": summary["overall"]["mean_jerk_joint"],
                   "eval/jerk_action": summary["overall"]["mean_jerk_action"],
                   "eval/length": summary["overall"]["mean_length"]}
            for suite, row in summary["suites"].items():
                out[f"eval/success/{suite}"] = row["success_rate"]
            return out

        return evaluate

    return make
