"""Demonstrations: the scripted experts through the shared episode program (sim/rollout.py).

Every episode runs its full `max_steps` as its own loop (no wait steps, no stop at success: what
happens after the first success is recorded too), with per-step keys split from its key.
"""
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from freqfm_jax.sim import rollout
from freqfm_jax.sim.experts.machine import Expert

PROTOCOL = rollout.Protocol(loop="episodes", step_keys="split")


class Demos(NamedTuple):
    """Batched rollout record. obs leaves [B, T, ...], action [B, T, 7] (the action taken at
    step t from observation t), success/done [B, T] (after the step), length [B] = number of
    steps up to and including the first success (max_steps when never successful)."""
    obs: dict
    action: jnp.ndarray
    success: jnp.ndarray
    done: jnp.ndarray
    length: jnp.ndarray
    phase: jnp.ndarray  # [B, T] expert phase at each step (diagnostics)
    qpos: jnp.ndarray  # [B, T, nq] qpos after each step (diagnostics, rendering)
    joint_target: jnp.ndarray  # [B, T, 7] the arm joint targets each step commanded (jerk)


def record(step: rollout.Step) -> tuple:
    """(obs, action, success, done, phase, qpos, joint_target) of one step, in Demos' order."""
    return (step.before.obs, step.action, step.after.success, step.after.done, step.carry.phase,
            step.after.data.qpos, step.after.info["joint_target"])


def rollout_demos(runner: rollout.Runner, task_ids, seeds, max_steps: int,
                  expert: Expert = None, init_qpos=None) -> Demos:
    """Run the scripted experts of runner's scene: task_ids [B], seeds [B] (from tasks.seeds(...,
    "demo", ...)). Episode b starts at layouts.initial_qpos(model, task_ids[b], key(seeds[b])) -
    the same initial state an evaluation with that seed sees - and the expert's noise comes from
    that key too. `expert`: an Expert of runner.env to reuse across calls (built if None).
    init_qpos: [B, nq] initial states to start from instead (e.g. sim/libero_states.py's); the
    seeds still key the expert."""
    task_ids = runner.check_tasks(task_ids)
    seeds = np.asarray(seeds)
    if task_ids.shape != seeds.shape or task_ids.ndim != 1:
        raise ValueError(f"task_ids {task_ids.shape} and seeds {seeds.shape} must be equal [B]")
    max_steps = int(max_steps)
    if max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    agent = (expert or Expert(runner.env)).agent()
    keys, ids = rollout.episode_keys(seeds), jnp.asarray(task_ids)
    if init_qpos is None:
        states = runner.reset(keys, ids)
    else:
        init_qpos = np.asarray(init_qpos, np.float32)
        if init_qpos.shape != (len(task_ids), runner.env.model.nq):
            raise ValueError(f"init_qpos must be [{len(task_ids)}, {runner.env.model.nq}], got "
                             f"{init_qpos.shape}")
        states = runner.reset_to(jnp.asarray(init_qpos), ids)
    fn = runner.program(agent, max_steps, PROTOCOL, record)
    args = (agent.params, states, ids, keys)
    compiled_key = (fn, len(task_ids))
    if compiled_key not in runner.executables:  # scenes in threads trace in turns
        with rollout.TRACE_LOCK:
            lowered = fn.lower(*args)
        runner.executables[compiled_key] = lowered.compile()
    _, (obs, action, success, done, phase, qpos, joint_target) = runner.executables[
        compiled_key](*args)
    length = jnp.where(jnp.any(success, axis=1), jnp.argmax(success, axis=1) + 1,
                       max_steps).astype(jnp.int32)
    return Demos(obs, action, success, done, length, phase, qpos, joint_target)
