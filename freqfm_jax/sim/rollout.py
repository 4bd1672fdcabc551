"""One batched episode program, for demonstration generation and evaluation alike.

    runner = Runner(env)                                # one per scene, kept by the caller
    keys = episode_keys(seeds)                          # [B] typed keys
    states = runner.reset(keys, task_ids)
    fn = runner.program(agent, horizon, Protocol(...), record)
    final, records = fn(agent.params, states, task_ids, keys, limits)

Episode b starts from `states[b]`, the reset with keys[b]; its agent draws from that key too:
`init` from split(fold_in(key, 1))[0], step t from the second half by `Protocol.step_keys`. Each
control step the agent acts (or a wait step applies the protocol's wait action), the env steps,
and `record(Step)` is stored: what a caller keeps of an episode is its own choice
(demonstrations: observations and actions; evaluation: joint targets and video frames).
"""
import threading
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from freqfm_jax import embodiment
from freqfm_jax.sim import batching

# Step t's agent key from an episode's step key k. Demonstrations draw split(k, horizon)[t] and
# evaluation fold_in(k, t); each keeps its scheme, so that the episodes behind the committed
# dataset and results reproduce.
STEP_KEYS = ("split", "fold_in")
# "episodes": map_envs over the episodes, each its own scan of (act, env step), every step run;
# "steps": one scan over the batch's steps, the agent acting on the whole batch (act_batch: a
# policy samples every episode's chunk in one call), with wait steps, stops and limits. Both give
# the same episodes up to rounding, and XLA's rounding follows the compiled program: each loop
# keeps the bit-exact episodes made with it (the dataset's, the evaluation results').
LOOPS = ("episodes", "steps")
# Scenes run in threads (evaluation, demonstration generation): a scene's XLA compile runs outside
# the GIL, its tracing under it, so the scenes trace in turns and the first compile starts as soon
# as its own trace is done instead of after every scene's.
TRACE_LOCK = threading.Lock()


def default_scene_workers(num_scenes: int) -> int:
    """Scenes run at once: all of them on an accelerator, where each scene's compile (most of its
    wall time, CPU-bound) overlaps the others' compiles and rollouts; one on the CPU, where XLA:CPU
    runs the rollouts on the same cores the compiles need."""
    return num_scenes if jax.default_backend() != "cpu" else 1


class Protocol(NamedTuple):
    """How episodes run, static (part of a program's identity)."""
    loop: str = "episodes"  # one of LOOPS
    num_wait: int = 0  # the first steps apply wait_action; the agent and its carry stay still
    wait_action: tuple = ()  # [ACTION_DIM] (needed when num_wait > 0)
    stop: bool = False  # an episode stops at its first success, divergence or limit, and freezes
    step_keys: str = "split"  # one of STEP_KEYS


class Step(NamedTuple):
    """What a record function sees of one control step (batched [B] in the "steps" loop, one
    episode's in the "episodes" loop)."""
    before: Any  # env State the agent acted on
    after: Any  # env State after the step (held as it was for an episode that has stopped)
    carry: Any  # the agent carry the action came from
    action: jax.Array  # [(B,) ACTION_DIM]
    executed: jax.Array  # [(B)] bool: the step ran (not stopped, within the episode's limit)


def check_protocol(protocol: Protocol) -> None:
    if protocol.loop not in LOOPS:
        raise ValueError(f"loop must be one of {LOOPS}, got {protocol.loop!r}")
    if protocol.step_keys not in STEP_KEYS:
        raise ValueError(f"step_keys must be one of {STEP_KEYS}, got {protocol.step_keys!r}")
    if int(protocol.num_wait) < 0:
        raise ValueError(f"num_wait must be >= 0, got {protocol.num_wait}")
    if protocol.num_wait and len(protocol.wait_action) != embodiment.ACTION_DIM:
        raise ValueError(f"wait_action must have {embodiment.ACTION_DIM} entries, got "
                         f"{protocol.wait_action!r}")
    if protocol.loop == "episodes" and (protocol.num_wait or protocol.stop):
        raise ValueError("the 'episodes' loop runs every step of every episode: wait steps and "
                         "stops need loop='steps'")


def episode_keys(seeds) -> jax.Array:
    """seeds [B] -> typed keys [B], key(seed) each: the same initial state wherever a seed runs."""
    data = jax.vmap(lambda s: jax.random.key_data(jax.random.key(s)))(jnp.asarray(seeds))
    return jax.random.wrap_key_data(data)


def make_program(env, agent, horizon: int, protocol: Protocol, record):
    """jitted fn(params, states [B], task_ids [B], keys [B], limits [B] or None) ->
    (final, records).

    `horizon` steps are scanned. With protocol.stop, `limits` [B] are the env steps episode b may
    run (wait steps included, <= horizon); once an episode has run its limit, reached its first
    success or diverged, its env state and agent carry are held and it no longer counts steps.
    Without, every step runs and `limits` is None. final: {"success", "diverged", "length" (steps
    executed)} [B], and in the "steps" loop "carry", the agent carries [B] after the last
    executed step (what an agent accumulated over its episode); records: record(Step) per step,
    [B, horizon, ...]."""
    check_protocol(protocol)
    horizon = int(horizon)
    loop = _episodes_loop if protocol.loop == "episodes" else _steps_loop
    program = loop(env, agent, horizon, protocol, record)

    def checked(params, states, task_ids, keys, limits=None):
        if protocol.stop != (limits is not None):
            raise ValueError("limits [B] go with protocol.stop, and only with it")
        return program(params, states, task_ids, keys, limits)
    return jax.jit(checked)


def _agent_keys(keys):
    """keys [B] -> (init keys [B], step keys [B]): split(fold_in(key, 1)) of each."""
    split_keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1)))(keys)
    return split_keys[:, 0], split_keys[:, 1]


def _episodes_loop(env, agent, horizon, protocol, record):
    def episode(params, state, task_id, k_init, k_steps):
        carry = agent.init(params, task_id, k_init, state)

        def body(loop, k):
            state, carry = loop
            action, new_carry = agent.act(params, carry, state, task_id, k)
            after = env.step(state, action)
            return (after, new_carry), record(Step(state, after, carry, action,
                                                   jnp.ones((), bool)))

        if protocol.step_keys == "split":
            keys = jax.random.split(k_steps, horizon)
        else:
            keys = jax.vmap(lambda t: jax.random.fold_in(k_steps, t))(jnp.arange(horizon))
        (state, _), records = jax.lax.scan(body, (state, carry), keys)
        return state.success, state.info["diverged"], records

    def program(params, states, task_ids, keys, limits):
        k_init, k_steps = _agent_keys(keys)
        success, diverged, records = batching.map_envs(
            lambda s, t, ki, ks: episode(params, s, t, ki, ks))(states, task_ids, k_init, k_steps)
        length = jnp.full(task_ids.shape, horizon, jnp.int32)
        return {"success": success, "diverged": diverged, "length": length}, records

    return program


def _steps_loop(env, agent, horizon, protocol, record):
    num_wait = int(protocol.num_wait)
    act_batch = agent.batched_act()
    wait_action = jnp.asarray(protocol.wait_action, jnp.float32)

    def program(params, states, task_ids, keys, limits):
        batch = task_ids.shape[0]
        k_init, k_steps = _agent_keys(keys)
        carry0 = batching.map_envs(lambda t, r, s: agent.init(params, t, r, s))(
            task_ids, k_init, states)
        if protocol.step_keys == "split":
            split = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, horizon))(k_steps), 0, 1)

        def body(loop, t):
            state, carry, stopped, length = loop
            if protocol.step_keys == "split":
                rngs = split[t]
            else:
                rngs = jax.vmap(lambda k: jax.random.fold_in(k, t))(k_steps)
            if num_wait:
                action, new_carry = jax.lax.cond(
                    t < num_wait,
                    lambda: (jnp.broadcast_to(wait_action, (batch, embodiment.ACTION_DIM)),
                             carry),
                    lambda: act_batch(params, carry, state, task_ids, rngs))
            else:
                action, new_carry = act_batch(params, carry, state, task_ids, rngs)
            stepped = batching.map_envs(env.step)(state, action)
            if not protocol.stop:
                executed = jnp.ones((batch,), bool)
                out = record(Step(state, stepped, carry, action, executed))
                return (stepped, new_carry, stopped, length + 1), out
            executed = ~stopped & (t < limits)  # [B]

            def keep(new, old):
                return jax.tree_util.tree_map(
                    lambda a, b: jnp.where(executed.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                    new, old)
            after = keep(stepped, state)
            new_carry = keep(new_carry, carry)
            length = length + executed.astype(jnp.int32)
            stopped = stopped | after.success | after.info["diverged"]
            out = record(Step(state, after, carry, action, executed))
            return (after, new_carry, stopped, length), out

        init = (states, carry0, jnp.zeros((batch,), bool), jnp.zeros((batch,), jnp.int32))
        (state, carry, _, length), records = jax.lax.scan(body, init, jnp.arange(horizon))
        final = {"success": state.success, "diverged": state.info["diverged"], "length": length,
                 "carry": carry}
        return final, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), records)

    return program


class KeyedLocks:
    """locks(key) -> the lock of `key`, made on first use: work that threads must do once per
    key (build a scene's env, compile a program) is done by the first under it."""

    def __init__(self, factory=threading.Lock):
        self._factory, self._locks, self._lock = factory, {}, threading.Lock()

    def __call__(self, key):
        with self._lock:
            if key not in self._locks:
                self._locks[key] = self._factory()
            return self._locks[key]


class Runner:
    """One scene's env with its compiled programs, owned by the caller and kept as long as it is
    used: the batched resets (from keys, or to given qpos), the episode programs (one per agent
    key, horizon, protocol and record; `record` must hash by value, e.g. a function or a frozen
    dataclass, for reuse) and `executables`, programs compiled ahead of time (the callers' keys:
    evaluation's (program, batch, compile options), demonstrations' (program, batch)). Threads
    may share it (evaluations of several policies at once): `compiling(key)` is the lock under
    which a caller compiles the executable of `key` once."""

    def __init__(self, env):
        self.env = env
        self.reset = jax.jit(batching.map_envs(env.reset))  # (keys [B], task_ids [B]) -> State [B]
        # (qpos [B, nq], task_ids [B]) -> State [B]: precomputed initial states (traced); None
        # for an env that has no reset_to (the tests' fakes)
        self.reset_to = (jax.jit(batching.map_envs(env.reset_to)) if hasattr(env, "reset_to")
                         else None)
        self.executables = {}
        self._programs = {}
        self._lock = threading.Lock()
        # compiling(key): the lock held while executables[key] is compiled, so that threads
        # evaluating at once compile it once (the second finds it in `executables`)
        self.compiling = KeyedLocks()

    def check_tasks(self, task_ids) -> np.ndarray:
        """task_ids as int32 [B], refusing tasks of another scene."""
        task_ids = np.asarray(task_ids, np.int32)
        wrong = sorted(set(task_ids.tolist()) - set(self.env.task_ids))
        if wrong:
            raise ValueError(f"tasks {wrong} are not tasks of env scene {self.env.scene!r}")
        return task_ids

    def program(self, agent, horizon: int, protocol: Protocol, record):
        """make_program's jitted fn, built once per (agent.key, horizon, protocol, record); an
        agent without a key gets a fresh one every call."""
        if agent.key is None:
            return make_program(self.env, agent, horizon, protocol, record)
        key = (agent.key, int(horizon), protocol, record)
        with self._lock:
            if key not in self._programs:
                self._programs[key] = make_program(self.env, agent, horizon, protocol, record)
            return self._programs[key]
