"""One batched episode program, for demonstration generation and evaluation alike.

    runner = Runner(env)                                # one per scene, kept by the caller
    keys = episode_keys(seeds)                          # [B] typed keys
    states = runner.reset(keys, task_ids)
    fn = runner.program(agent, horizon, Protocol(...), record)
    final, records = fn(agent.params, states, task_ids, keys, limits)

Episode b starts from `states[b]`, the reset with keys[b]; its agent draws from that key too:
`init` from split(fold_in(key, 1))[0], step t from the second half by `Protocol.step_keys`. The
loop is a lax.scan over control steps of a batched (act, env step), so an agent with its own
`act_batch` (a policy) samples every episode's chunk in one call. Each step, `record(Step)` is
stored: what a caller keeps of an episode is its own choice (demonstrations: observations and
actions; evaluation: joint targets and video frames).
"""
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


class Protocol(NamedTuple):
    """How episodes run, static (part of a program's identity)."""
    num_wait: int = 0  # the first steps apply wait_action; the agent and its carry stay still
    wait_action: tuple = ()  # [ACTION_DIM] (needed when num_wait > 0)
    stop: bool = False  # an episode stops at its first success or divergence (see make_program)
    step_keys: str = "split"  # one of STEP_KEYS


class Step(NamedTuple):
    """What a record function sees of one control step; every leaf batched [B]."""
    before: Any  # env State the agent acted on
    after: Any  # env State after the step (held as it was for an episode that has stopped)
    carry: Any  # the agent carry the action came from
    action: jax.Array  # [B, ACTION_DIM]
    executed: jax.Array  # [B] bool: the step ran (not stopped, within the episode's limit)


def check_protocol(protocol: Protocol) -> None:
    if protocol.step_keys not in STEP_KEYS:
        raise ValueError(f"step_keys must be one of {STEP_KEYS}, got {protocol.step_keys!r}")
    if int(protocol.num_wait) < 0:
        raise ValueError(f"num_wait must be >= 0, got {protocol.num_wait}")
    if protocol.num_wait and len(protocol.wait_action) != embodiment.ACTION_DIM:
        raise ValueError(f"wait_action must have {embodiment.ACTION_DIM} entries, got "
                         f"{protocol.wait_action!r}")


def episode_keys(seeds) -> jax.Array:
    """seeds [B] -> typed keys [B], key(seed) each: the same initial state wherever a seed runs."""
    data = jax.vmap(lambda s: jax.random.key_data(jax.random.key(s)))(jnp.asarray(seeds))
    return jax.random.wrap_key_data(data)


def _step_keys(scheme, k_steps, horizon):
    """[horizon, B] per-step agent keys from the episodes' step keys k_steps [B]."""
    if scheme == "split":
        return jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, horizon))(k_steps), 0, 1)
    return jax.vmap(lambda t: jax.vmap(lambda k: jax.random.fold_in(k, t))(k_steps))(
        jnp.arange(horizon))


def make_program(env, agent, horizon: int, protocol: Protocol, record):
    """jitted fn(params, states [B], task_ids [B], keys [B], limits [B]) -> (final, records).

    `limits` [B]: env steps episode b may run (wait steps included); `horizon` >= max(limits)
    steps are scanned. Once an episode has run its limit (or, with protocol.stop, reached its
    first success or diverged) its env state and agent carry are held and it no longer counts
    steps. final: {"success", "diverged", "length" (steps executed)} [B]; records: record(Step)
    per step, [B, horizon, ...]."""
    check_protocol(protocol)
    horizon, num_wait = int(horizon), int(protocol.num_wait)
    act_batch = agent.batched_act()
    env_step = batching.map_envs(env.step)
    wait_action = jnp.asarray(protocol.wait_action, jnp.float32)

    def program(params, states, task_ids, keys, limits):
        batch = task_ids.shape[0]
        split_keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1)))(keys)
        k_init, k_steps = split_keys[:, 0], split_keys[:, 1]
        carry0 = batching.map_envs(lambda t, r, s: agent.init(params, t, r, s))(
            task_ids, k_init, states)

        def act(state, carry, t, rngs):
            if not num_wait:
                return act_batch(params, carry, state, task_ids, rngs)
            return jax.lax.cond(
                t < num_wait,
                lambda: (jnp.broadcast_to(wait_action, (batch, embodiment.ACTION_DIM)), carry),
                lambda: act_batch(params, carry, state, task_ids, rngs))

        def body(loop, xs):
            t, rngs = xs
            state, carry, stopped, length = loop
            action, new_carry = act(state, carry, t, rngs)
            stepped = env_step(state, action)
            executed = ~stopped & (t < limits)

            def keep(new, old):
                return jax.tree_util.tree_map(
                    lambda a, b: jnp.where(executed.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                    new, old)
            after = keep(stepped, state)
            length = length + executed.astype(jnp.int32)
            if protocol.stop:
                stopped = stopped | after.success | after.info["diverged"]
            out = record(Step(state, after, carry, action, executed))
            return (after, keep(new_carry, carry), stopped, length), out

        init = (states, carry0, jnp.zeros((batch,), bool), jnp.zeros((batch,), jnp.int32))
        xs = (jnp.arange(horizon), _step_keys(protocol.step_keys, k_steps, horizon))
        (state, _, _, length), records = jax.lax.scan(body, init, xs)
        final = {"success": state.success, "diverged": state.info["diverged"], "length": length}
        return final, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), records)

    return jax.jit(program)


class Runner:
    """One scene's env with its compiled programs, owned by the caller and kept as long as it is
    used: the batched reset, the episode programs (one per agent key, horizon, protocol and
    record; `record` must hash by value, e.g. a function or a frozen dataclass, for reuse) and
    `executables`, programs compiled ahead of time ({(program, batch): compiled})."""

    def __init__(self, env):
        self.env = env
        self.reset = jax.jit(batching.map_envs(env.reset))  # (keys [B], task_ids [B]) -> State [B]
        self.executables = {}
        self._programs = {}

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
        if key not in self._programs:
            self._programs[key] = make_program(self.env, agent, horizon, protocol, record)
        return self._programs[key]
