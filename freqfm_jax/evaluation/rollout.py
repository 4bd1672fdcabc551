"""Batched on-device evaluation rollouts: every task x episode of a scene in one jitted program.

    envs = rollout.EnvCache()
    result = rollout.evaluate(lambda env: agents.random_agent(), [0, 1], episodes=50, envs=envs)

Protocol (openpi's LIBERO example, examples/libero/main.py), run by the episode program that
demonstrations use too (freqfm_jax.sim.rollout):
  - episode b of task k starts at the fixed evaluation initial state of seed s = tasks.seeds(k,
    split, n)[b], reset with `jax.random.key(s)` exactly as demonstrations are; the agent's keys
    come from that key too, so a run is reproducible. With init_states="libero" it starts at
    LIBERO's own initial state b of the task instead (sim/libero_states.py, b < 50; the reset
    takes the precomputed qpos as a traced array), the agent's keys still from seed s;
  - the first NUM_WAIT_STEPS control steps apply the no-op action with the gripper open
    (NOOP_ACTION) while objects settle; the agent is not consulted and its carry does not advance;
  - the horizon counts the wait steps, as openpi's `while t < max_steps + num_steps_wait`: an
    episode runs at most max_steps + NUM_WAIT_STEPS env steps (max_steps per task from the
    registry: 220 Spatial, 300 Goal), i.e. max_steps steps of the agent;
  - an episode stops at its first success (or divergence): from then on its env state, agent carry
    and commanded joint targets are frozen and it no longer counts steps. The env's own `done`
    latch is not used to stop, because its timeout counts wait steps against the registry's
    max_steps; the horizon above is applied here instead.

Reset is its own jitted program (one per scene, batch size and compile options, shared by every
agent); the rollout (agent init + lax.scan over control steps of (agent act, env step)) is one
program per scene and agent key, with the agent's params traced, so sweeps and new weights reuse
it; it compiles from the reset's output shapes while the reset compiles and runs. Both compile
with `compiler_options(deterministic)`: by default XLA:GPU's deterministic mode, so that the same
agent, seeds and settings give the same episodes run after run (docs/decisions.md). Both live in
the scene's sim.rollout.Runner, which the caller's EnvCache keeps.
On an accelerator the scenes run in threads (`scene_workers`): a scene's compile, CPU-bound and
most of an evaluation's wall time, overlaps the other scenes' compiles and rollouts. Their
tracing (Python, under the GIL) takes turns, so the first scene's XLA compile starts as soon as
its own trace is done instead of after both.
"""
import concurrent.futures
import dataclasses
import threading
import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from freqfm_jax import embodiment
from freqfm_jax.evaluation import agents as agents_lib
from freqfm_jax.sim import env as env_lib
from freqfm_jax.sim import libero_states
from freqfm_jax.sim import perturb
from freqfm_jax.sim import rollout as sim_rollout
from freqfm_jax.sim import tasks as tasks_lib

NUM_WAIT_STEPS = 10  # openpi's num_steps_wait
NOOP_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # zero delta pose, gripper open
REPLAN_EVERY = 5  # openpi's replan_steps
# XLA options for the evaluation's programs alone, by backend (`compiler_options`): without
# LLVM's expensive passes an evaluation program's GPU compile is shorter and its run no slower
# (docs/decisions.md).
COMPILER_OPTIONS = {"gpu": {"xla_llvm_disable_expensive_passes": True}}
# Added by `deterministic=True` (the default, eval.deterministic; docs/decisions.md, "Reproducible
# evaluation"): XLA:GPU's deterministic scatters (MJX's segment sums are atomic adds otherwise),
# GEMMs and convolutions, with autotuning off, so that a fresh compile picks the same kernels.
# XLA:CPU neither autotunes nor sums with atomics: it needs none.
DETERMINISTIC_OPTIONS = {"gpu": {"xla_gpu_deterministic_ops": True,
                                 "xla_gpu_exclude_nondeterministic_ops": True}}


class Rollouts(NamedTuple):
    """Host-side record of a batch of episodes (numpy).

    task_id, seed [B]; success, diverged [B] bool; length [B] int = env steps executed, wait steps
    included (the step of the first success, or the horizon); joint_target [B, T, 7] commanded arm
    joint targets after each step (frozen after the episode stops); executed [B, T] bool (step t
    was executed); qpos [V, T + 1, nq] for the episodes `video` [V] (indices into B), per scene;
    action [B, T, 7] the normalised actions the env executed (clipped to its [-1, 1] box, wait
    steps' no-ops included); sampler: a guided policy's sampler diagnostics per episode, summed
    over the chunks it sampled ({"chunks" [B], and per frequency [B, H] the sums of
    sampling.SamplerDiagnostics' fields}), None for other agents."""
    task_id: np.ndarray
    seed: np.ndarray
    success: np.ndarray
    diverged: np.ndarray
    length: np.ndarray
    joint_target: np.ndarray
    executed: np.ndarray
    num_wait: int
    videos: tuple = ()  # ((scene, task_id, seed, qpos [T + 1, nq]), ...)
    action: Optional[np.ndarray] = None
    sampler: Optional[dict] = None


class EnvCache:
    """Per scene, its Env and compiled programs (a sim.rollout.Runner), built on first use and
    kept as long as the cache: repeated evaluations (training's, a sweep's, the paper tables'
    policies of one architecture) reuse them, from several threads at once."""

    def __init__(self):
        self._envs = {}
        self._runners = {}
        # scenes build at once, each once (runner() builds its env through get())
        self._scene_lock = sim_rollout.KeyedLocks(threading.RLock)

    def runner(self, scene) -> sim_rollout.Runner:
        with self._scene_lock(scene):
            if scene not in self._runners:
                self._runners[scene] = sim_rollout.Runner(self.get(scene))
            return self._runners[scene]

    def get(self, scene):
        with self._scene_lock(scene):
            if scene not in self._envs:
                self._envs[scene] = env_lib.Env(scene)
            return self._envs[scene]


def check_deterministic(deterministic) -> bool:
    """The `deterministic` setting as a bool; ValueError for anything but True or False."""
    if not isinstance(deterministic, (bool, np.bool_)):
        raise ValueError(f"deterministic must be True or False, got {deterministic!r}")
    return bool(deterministic)


def compiler_options(deterministic: bool = True) -> dict:
    """The XLA options an evaluation's programs (reset and rollout) compile with on the default
    backend: COMPILER_OPTIONS, plus DETERMINISTIC_OPTIONS when `deterministic`."""
    backend = jax.default_backend()
    options = dict(COMPILER_OPTIONS.get(backend, {}))
    if check_deterministic(deterministic):
        options.update(DETERMINISTIC_OPTIONS.get(backend, {}))
    return options


def protocol(num_wait: int) -> sim_rollout.Protocol:
    """The evaluation's episode protocol: wait steps, then stop at the first success."""
    return sim_rollout.Protocol(loop="steps", num_wait=int(num_wait), wait_action=NOOP_ACTION,
                                stop=True, step_keys="fold_in")


@dataclasses.dataclass(frozen=True)
class Record:
    """What an evaluation keeps of each step: joint targets, whether it ran, and the qpos of the
    episodes `video` (indices into the batch). Frozen, so equal records share a program."""
    video: tuple = ()

    def __call__(self, step: sim_rollout.Step) -> dict:
        out = {"joint_target": step.after.info["joint_target"], "executed": step.executed,
               "action": jnp.clip(step.action, -embodiment.ACTION_LIMIT, embodiment.ACTION_LIMIT)}
        if self.video:
            out["qpos"] = step.after.data.qpos[jnp.asarray(self.video)]
        return out


def make_program(env, agent, horizon: int, num_wait: int, video: tuple):
    """The evaluation's jitted fn(params, states [B], task_ids [B], keys [B], limits [B]) ->
    (final, records) (sim.rollout.make_program)."""
    return sim_rollout.make_program(env, agent, horizon, protocol(num_wait), Record(tuple(video)))


def episode_limits(task_ids, max_steps, num_wait: int) -> np.ndarray:
    """[B] int32 env steps each episode may run: its task's max steps (or `max_steps`) plus the
    wait steps (openpi's `max_steps + num_steps_wait`)."""
    return np.array([int(max_steps) if max_steps else tasks_lib.get(int(t)).max_steps
                     for t in np.asarray(task_ids)], np.int32) + num_wait


def _compile_alongside_reset(runner, fn, key, compile_reset, reset, reset_args, options,
                             params, ids, rngs, limits):
    """Compiles the rollout `fn` into runner.executables[key] from the reset's output shapes in
    a thread while the reset compiles and runs here: both compiles are XLA work outside the GIL,
    and the reset's (seconds) then no longer adds to the scene's critical path. -> (the reset
    states, where the seconds went as the log line's detail)."""
    abstract = jax.eval_shape(reset, *reset_args)
    split = {}  # Python tracing + lowering vs XLA

    def build():
        t = time.perf_counter()
        with sim_rollout.TRACE_LOCK:
            split["wait"], t = time.perf_counter() - t, time.perf_counter()
            lowered = fn.lower(params, abstract, ids, rngs, limits)
        split["lower"], t = time.perf_counter() - t, time.perf_counter()
        compiled = lowered.compile(compiler_options=options or None)
        split["compile"] = time.perf_counter() - t
        return compiled
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        job = pool.submit(build)
        t = time.perf_counter()
        states = jax.block_until_ready(compile_reset()(*reset_args))
        split["reset"] = time.perf_counter() - t
        runner.executables[key] = job.result()
    return states, (f": waited {split['wait']:.1f} s to trace, trace + lower "
                    f"{split['lower']:.1f} s, XLA compile {split['compile']:.1f} s (persistent "
                    f"cache hits included), reset {split['reset']:.1f} s alongside")


def rollout_scene(runner: sim_rollout.Runner, agent, task_ids, seeds, max_steps=None,
                  num_wait: int = NUM_WAIT_STEPS, video: tuple = (), log=None,
                  deterministic: bool = True, init_qpos=None, init_present=None) -> Rollouts:
    """task_ids, seeds [B] (tasks of runner's scene) -> Rollouts. max_steps: override the
    registry's per-task max steps (short CPU tests); video: indices into B whose qpos is
    recorded; deterministic: compile the reset and the rollout with DETERMINISTIC_OPTIONS;
    init_qpos: [B, nq] initial states to reset to instead of the seeds' layouts (the seeds
    still key the agents); init_present: with init_qpos, [B, MAX_OBJECTS] the episodes' object
    presence (env.reset_to's `present`; None: their tasks')."""
    log = log or (lambda *_: None)
    env = runner.env
    task_ids = runner.check_tasks(task_ids)
    seeds = np.asarray(seeds)
    if max_steps is not None and int(max_steps) < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    options = compiler_options(deterministic)
    limits = episode_limits(task_ids, max_steps, num_wait)
    horizon = int(limits.max())
    video = tuple(int(v) for v in video)
    ids = jnp.asarray(task_ids)
    if init_qpos is not None:
        if runner.reset_to is None:
            raise ValueError(f"env of scene {env.scene!r} has no reset_to: it cannot start "
                             "from given initial states")
        init_qpos = np.asarray(init_qpos, np.float32)
        if init_qpos.shape != (len(task_ids), env.model.nq):
            raise ValueError(f"init_qpos must be [{len(task_ids)}, {env.model.nq}] (episodes, "
                             f"nq of scene {env.scene!r}), got {init_qpos.shape}")
        init_qpos = jnp.asarray(init_qpos)
    if init_present is not None:
        if init_qpos is None:
            raise ValueError("init_present goes with init_qpos: the presence of given states")
        init_present = np.asarray(init_present, np.float32)
        if init_present.shape != (len(task_ids), embodiment.MAX_OBJECTS):
            raise ValueError(f"init_present must be [{len(task_ids)}, {embodiment.MAX_OBJECTS}] "
                             f"(episodes, object rows), got {init_present.shape}")
    reset, first = (runner.reset, None) if init_qpos is None else (runner.reset_to, init_qpos)
    t0 = time.perf_counter()
    log(f"[eval] {env.scene}: reset {len(task_ids)} episodes")
    rngs, limits = sim_rollout.episode_keys(seeds), jnp.asarray(limits)
    fn = runner.program(agent, horizon, protocol(num_wait), Record(video))
    # Executables are kept per compile options too: a deterministic and a default program of the
    # same function are different executables (and persistent-cache entries).
    options_key = tuple(sorted(options.items()))
    # The params' shapes too: one agent code may trace params of several shapes (with_scales'
    # per-episode guidance scales), each its own executable.
    compiled_key = (fn, len(task_ids), options_key, _avals(agent.params))
    reset_args = (rngs if first is None else first, ids)
    if init_present is not None:
        reset_args += (jnp.asarray(init_present),)
    reset_key = (reset, len(task_ids), options_key, len(reset_args))

    def compile_reset():
        with runner.compiling(reset_key):
            if reset_key not in runner.executables:
                runner.executables[reset_key] = reset.lower(*reset_args).compile(
                    compiler_options=options or None)
        return runner.executables[reset_key]
    states, detail = None, ""
    with runner.compiling(compiled_key):  # another thread's evaluation may be compiling it
        if compiled_key not in runner.executables:
            log(f"[eval] {env.scene}: compiling rollout ({len(task_ids)} episodes x {horizon} "
                "steps)")
            states, detail = _compile_alongside_reset(runner, fn, compiled_key, compile_reset,
                                                      reset, reset_args, options, agent.params,
                                                      ids, rngs, limits)
    if states is None:
        states = compile_reset()(*reset_args)
    compiled = runner.executables[compiled_key]
    args = (agent.params, states, ids, rngs, limits)
    log(f"[eval] {env.scene}: ready (reset + compile {time.perf_counter() - t0:.1f} s{detail})")
    t1 = time.perf_counter()
    log(f"[eval] {env.scene}: running")
    final, rec = jax.device_get(compiled(*args))
    log(f"[eval] {env.scene}: done in {time.perf_counter() - t1:.1f} s; "
        f"{int(np.sum(final['success']))}/{len(task_ids)} succeeded")
    videos = ()
    if video:
        q0 = np.asarray(jax.device_get(states.data.qpos[jnp.asarray(video)]))
        qpos = np.concatenate([q0[:, None], np.asarray(rec["qpos"])], axis=1)
        videos = tuple((env.scene, int(task_ids[v]), int(seeds[v]), qpos[i])
                       for i, v in enumerate(video))
    return Rollouts(task_ids, seeds, np.asarray(final["success"], bool),
                    np.asarray(final["diverged"], bool), np.asarray(final["length"], np.int32),
                    np.asarray(rec["joint_target"], np.float32),
                    np.asarray(rec["executed"], bool), num_wait, videos,
                    np.asarray(rec["action"], np.float32), _sampler_sums(final["carry"]))


def _avals(tree):
    """A hashable signature of the shapes and dtypes of `tree` (and its structure)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((np.shape(x), str(getattr(x, "dtype", type(x).__name__)))
                          for x in leaves)


def _sampler_sums(carry):
    """A chunk_agent's diagnostics in its final carry -> Rollouts.sampler (None without)."""
    if not (isinstance(carry, dict) and agents_lib.SAMPLER in carry):
        return None
    sampler = carry[agents_lib.SAMPLER]
    return {"chunks": np.asarray(sampler["chunks"], np.int64),
            **{k: np.asarray(v, np.float64) for k, v in sampler["sums"]._asdict().items()}}


def concatenate(parts) -> Rollouts:
    """Rollouts of several scenes -> one (time axes padded with nan / not executed)."""
    parts = list(parts)
    horizon = max(p.joint_target.shape[1] for p in parts)

    def pad(x, value):
        width = [(0, 0), (0, horizon - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        return np.pad(x, width, constant_values=value)
    actions = None if any(p.action is None for p in parts) else np.concatenate(
        [pad(p.action, np.nan) for p in parts])
    sampler = None
    if all(p.sampler is not None for p in parts):
        sampler = {k: np.concatenate([p.sampler[k] for p in parts]) for k in parts[0].sampler}
    return Rollouts(
        np.concatenate([p.task_id for p in parts]), np.concatenate([p.seed for p in parts]),
        np.concatenate([p.success for p in parts]), np.concatenate([p.diverged for p in parts]),
        np.concatenate([p.length for p in parts]),
        np.concatenate([pad(p.joint_target, np.nan) for p in parts]),
        np.concatenate([pad(p.executed, False) for p in parts]), parts[0].num_wait,
        sum((p.videos for p in parts), ()), actions, sampler)


def select(rollouts: Rollouts, keep) -> Rollouts:
    """The episodes `keep` [B] bool of `rollouts` (videos dropped: they index the whole batch)."""
    sampler = (None if rollouts.sampler is None
               else {k: np.asarray(v)[keep] for k, v in rollouts.sampler.items()})
    return rollouts._replace(
        task_id=rollouts.task_id[keep], seed=rollouts.seed[keep], success=rollouts.success[keep],
        diverged=rollouts.diverged[keep], length=rollouts.length[keep],
        joint_target=rollouts.joint_target[keep], executed=rollouts.executed[keep], videos=(),
        action=None if rollouts.action is None else rollouts.action[keep], sampler=sampler)


def check_perturbation(perturbation, task_ids) -> tuple:
    """perturbation None or (family, level) -> (family or None, level); ValueError for an
    unknown family or level, or a family that does not apply to one of task_ids."""
    if perturbation is None:
        return None, 0
    family, level = perturbation
    perturb.magnitude(family, level)  # raises naming a bad family or level
    left_out = [int(t) for t in task_ids if not perturb.applies(family, int(t))]
    if left_out:
        raise ValueError(f"the {family} perturbation does not apply to tasks {left_out}")
    return family, int(level)


def evaluate(make_agent, task_ids, episodes: int, split: str = "test", max_steps=None,
             num_wait: int = NUM_WAIT_STEPS, videos: int = 0, envs: Optional[EnvCache] = None,
             log=None, scene_workers: Optional[int] = None,
             deterministic: bool = True, init_states: str = "registry",
             perturbation=None, replicas: Optional[int] = None):
    """Evaluate `make_agent(env) -> Agent` on `episodes` fixed initial states of each task in
    `task_ids` (split "test" or "validation"), one program per scene, `scene_workers` scenes at
    once in threads (sim.rollout.default_scene_workers). videos: record qpos of the first episode
    of the first `videos` tasks. deterministic: compile with DETERMINISTIC_OPTIONS (see
    compiler_options). init_states: "registry" (the split's seeded layouts) or "libero"
    (LIBERO's own states, sim/libero_states.py; episodes <= 50; the split's seeds key the
    agents). perturbation: (family, level) of sim/perturb.py, None for none: robot_init,
    layout and distractors reset every episode to its perturbed instance of those initial states
    (drawn on the host; at level 0, the states themselves; distractors with the episodes' own
    object presence, perturb.episode_presence), state_noise wraps the agent
    (agents.state_noise_agent), language swaps its token table (agents.language_agent), the
    image families (perturb.IMAGE_FAMILIES) wrap it too (agents.view_agent: they change what a
    pixel policy's cameras render, nothing for an agent that renders none;
    evaluation/robustness.py leaves them out for those); every level of a family runs the same
    programs.

    replicas R (None: one): every scene's episodes R times over in one batch, replica-major
    (episode i of replica r at r * n + i of the scene's n), so that make_agent(env)'s agent
    can give each replica its own settings (agents.with_scales: R x n per-episode scales;
    scene_episodes tells n); the same seeds and keys in each. -> [Rollouts] of each replica
    (R = 1 too) instead of Rollouts, each as an evaluation of its own would return it up to
    float rounding (a batch of another size). Without videos or perturbations."""
    ids = tasks_lib.check_selection(task_ids, episodes, split)
    if replicas is not None:
        if isinstance(replicas, bool) or not isinstance(replicas, (int, np.integer)) or \
                replicas < 1:
            raise ValueError(f"replicas must be a positive integer, got {replicas!r}")
        if int(videos) or perturbation is not None:
            raise ValueError("replicas evaluate settings side by side, without videos or "
                             "perturbations")
    family, level = check_perturbation(perturbation, ids)
    check_deterministic(deterministic)
    libero_states.check_episodes(init_states, episodes)
    if int(videos) < 0:
        raise ValueError(f"videos must be >= 0, got {videos}")
    envs = envs or EnvCache()
    by_scene = {}
    for t in ids:
        by_scene.setdefault(tasks_lib.get(t).scene, []).append(t)
    jobs, videos_left = [], int(videos)
    copies = int(replicas or 1)
    for scene, scene_ids in by_scene.items():
        tids = np.tile(np.repeat(np.asarray(scene_ids, np.int32), episodes), copies)
        seeds = np.tile(np.concatenate([tasks_lib.seeds(t, split, episodes) for t in scene_ids]),
                        copies)
        n_video = min(videos_left, len(scene_ids))
        videos_left -= n_video
        video = tuple(i * episodes for i in range(n_video))
        qpos = (np.tile(libero_states.episode_qpos(scene_ids, episodes), (copies, 1))
                if init_states == "libero" else None)  # mapped, validated before any compile
        present = None
        if family in perturb.QPOS_FAMILIES:
            base = perturb.registry_qpos(scene, tids, seeds) if qpos is None else qpos
            qpos = perturb.perturbed_qpos(scene, family, level, tids, seeds, base)
            if family in perturb.PRESENCE_FAMILIES:
                present = perturb.episode_presence(scene, tids, qpos)
        views = (perturb.image_views(scene, family, level, seeds)
                 if family in perturb.IMAGE_FAMILIES else None)
        jobs.append((scene, tids, seeds, video, qpos, present, views))
    workers = (sim_rollout.default_scene_workers(len(jobs)) if scene_workers is None
               else int(scene_workers))
    if workers < 1:
        raise ValueError(f"scene_workers must be >= 1, got {workers}")

    def run(job):  # the env is built in the scene's thread too (seconds of model compile)
        scene, tids, seeds, video, qpos, present, views = job
        t = time.perf_counter()
        runner = envs.runner(scene)
        if log and time.perf_counter() - t > 0.5:
            log(f"[eval] {scene}: env built in {time.perf_counter() - t:.1f} s")
        agent = make_agent(runner.env)
        if family == "state_noise":
            agent = agents_lib.state_noise_agent(agent, level)
        if family == "language":
            agent = agents_lib.language_agent(agent, level)
        if views is not None:
            agent = agents_lib.view_agent(agent, views)
        return rollout_scene(runner, agent, tids, seeds, max_steps, num_wait, video, log,
                             deterministic, qpos, present)
    if workers == 1 or len(jobs) == 1:
        parts = [run(job) for job in jobs]
    else:
        with concurrent.futures.ThreadPoolExecutor(min(workers, len(jobs))) as pool:
            parts = list(pool.map(run, jobs))
    if replicas is None:
        return concatenate(parts)
    return [concatenate([_replica(p, r, copies) for p in parts]) for r in range(copies)]


def evaluate_scales(make_agent, scales, task_ids, episodes: int, split: str = "test",
                    width: Optional[int] = None, **kwargs) -> list:
    """make_agent(env)'s agent (a policy agent) at each guidance setting (lambda0, beta) of
    `scales`, side by side in one rollout per scene (evaluate's replicas; the agent gets
    per-episode scales, agents.with_scales), padded to `width` settings (None: as many as
    given) with copies of the last, so that grids of one width share one program per scene.
    -> [Rollouts] per setting, in order. kwargs: evaluate's (no videos or perturbations)."""
    scales = [(float(lam), float(beta)) for lam, beta in scales]
    width = len(scales) if width is None else int(width)
    if not 1 <= len(scales) <= width:
        raise ValueError(f"evaluate_scales needs 1 to width={width} settings, got {len(scales)}")
    padded = scales + [scales[-1]] * (width - len(scales))
    lams = np.array([lam for lam, _ in padded], np.float32)
    betas = np.array([beta for _, beta in padded], np.float32)

    def scaled(env):  # replica r's episodes sample at setting r
        n = scene_episodes(task_ids, episodes, env.scene)
        return agents_lib.with_scales(make_agent(env), np.repeat(lams, n), np.repeat(betas, n))
    return evaluate(scaled, task_ids, episodes, split, replicas=width, **kwargs)[:len(scales)]


def scene_episodes(task_ids, episodes: int, scene: str) -> int:
    """How many episodes of an evaluation of `task_ids` x `episodes` run in `scene`'s batch (of
    one replica)."""
    return int(episodes) * sum(tasks_lib.get(int(t)).scene == scene for t in task_ids)


def _replica(rollouts: Rollouts, r: int, copies: int) -> Rollouts:
    """Replica r of a scene's Rollouts of `copies` replica-major replicas."""
    n = len(rollouts.task_id) // copies
    keep = np.zeros(len(rollouts.task_id), bool)
    keep[r * n:(r + 1) * n] = True
    return select(rollouts, keep)
