"""Synthetic LIBERO-like episodes (in the writer's dict format) for tests and configs/debug.py.

Actions are smooth on the six delta-pose dims (a few low-frequency sinusoids + small noise) and
a piecewise-constant +-1 switch on the gripper, the structure FreqFM's spectrum relies on
(docs/design.md §2). States are integrated from the actions, so state and action agree.
"""
from __future__ import annotations

import numpy as np

from freqfm_jax import embodiment

INSTRUCTIONS = (
    ("spatial", "pick up the black bowl next to the plate and place it on the plate"),
    ("spatial", "pick up the black bowl on the cabinet and place it on the plate"),
    ("goal", "open the top drawer of the cabinet"),
    ("goal", "put the bowl on the plate"),
    ("goal", "push the plate to the front of the stove"),
)
_POSITION_SCALE = 0.01  # metres per unit of delta-position action per step (OSC_POSE-like)
_ROTATION_SCALE = 0.05  # radians per unit of delta-rotation action per step
_FINGER_OPEN = 0.04  # finger joint position of an open gripper, metres


def _smooth_pose_actions(rng, length):
    """[T, 6]: sums of three sinusoids with periods of 20..200 steps, plus noise."""
    t = np.arange(length)[:, None, None]  # [T, 1, 1]
    period = rng.uniform(20.0, 200.0, size=(1, 3, 6))
    phase = rng.uniform(0.0, 2 * np.pi, size=(1, 3, 6))
    amplitude = rng.uniform(0.05, 0.3, size=(1, 3, 6))
    pose = np.sum(amplitude * np.sin(2 * np.pi * t / period + phase), axis=1)
    return pose + 0.01 * rng.standard_normal((length, 6))


def _gripper_actions(rng, length):
    """[T]: -1 (open) then +1 (closed) after a random step, maybe open again later."""
    switches = np.sort(rng.integers(1, max(length, 2), size=rng.integers(1, 3)))
    flips = np.zeros(length, np.int64)
    for s in switches:
        flips[s:] += 1
    return np.where(flips % 2 == 0, -1.0, 1.0)


def _object_rows(rng):
    """[MAX_OBJECTS, OBJECT_FEATURES]: 2..4 present objects on a table, the rest zero."""
    rows = np.zeros((embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES))
    count = rng.integers(2, 5)
    rows[:count, 0:2] = rng.uniform(-0.25, 0.25, size=(count, 2))
    rows[:count, 2] = 0.02
    yaw = rng.uniform(-np.pi, np.pi, size=count)
    rows[:count, 3] = np.cos(yaw / 2)  # quaternion wxyz of a rotation about z
    rows[:count, 6] = np.sin(yaw / 2)
    categories = rng.choice(embodiment.NUM_OBJECT_CATEGORIES, size=count, replace=False)
    rows[np.arange(count), 8 + categories] = 1.0
    rows[:count, embodiment.OBJECT_PRESENT_COLUMN] = 1.0
    return rows


def synthetic_episode(seed: int, index: int, min_len: int = 20, max_len: int = 60) -> dict:
    """Episode `index` of the synthetic set of `seed`; its length is uniform in [min, max]."""
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index])))
    length = int(rng.integers(min_len, max_len + 1))
    actions = np.concatenate([_smooth_pose_actions(rng, length),
                              _gripper_actions(rng, length)[:, None]], axis=1)
    actions = np.clip(actions, -1.0, 1.0).astype(np.float32)  # [T, 7]
    # State at step t is observed before action t is applied.
    start = np.concatenate([rng.uniform(-0.1, 0.1, 3) + [0.0, 0.0, 1.0], rng.uniform(-0.2, 0.2, 3)])
    deltas = np.concatenate([_POSITION_SCALE * actions[:, :3], _ROTATION_SCALE * actions[:, 3:6]],
                            axis=1)
    pose = start + np.concatenate([np.zeros((1, 6)), np.cumsum(deltas[:-1], axis=0)], axis=0)
    closed = np.concatenate([[0.0], (actions[:-1, 6] > 0).astype(np.float64)])
    finger = _FINGER_OPEN * (1.0 - closed)
    state = np.concatenate([pose, finger[:, None], -finger[:, None]], axis=1)  # [T, 8]
    # A fixed random linear map stands in for inverse kinematics.
    joint_map = rng.normal(0.0, 0.5, size=(6, embodiment.JOINT_DIM))
    joint_state = np.tanh(pose @ joint_map)  # [T, 7]
    objects = np.broadcast_to(_object_rows(rng), (length, embodiment.MAX_OBJECTS,
                                                  embodiment.OBJECT_FEATURES))
    task_id = int(rng.integers(len(INSTRUCTIONS)))
    suite, instruction = INSTRUCTIONS[task_id]
    return {
        "steps": {
            "observation": {"state": state.astype(np.float32),
                            "joint_state": joint_state.astype(np.float32),
                            "object_state": np.array(objects, np.float32)},
            "action": actions,
            "language_instruction": instruction,
        },
        "episode_metadata": {"suite": suite, "task_id": task_id,
                             "task_name": instruction.replace(" ", "_"),
                             "seed": seed * 100_000 + index},
    }


def synthetic_episodes(num_episodes: int, seed: int = 0, min_len: int = 20,
                       max_len: int = 60) -> list[dict]:
    """`num_episodes` episode dicts; deterministic in `seed` (episode i depends on (seed, i) only).

    Lengths are uniform in [min_len, max_len]. The dicts are what `write_dataset` takes, and
    `Episode.from_dict` / `TrainData.from_episodes` turn them into arrays without any disk.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if not 1 <= min_len <= max_len:
        raise ValueError(f"need 1 <= min_len <= max_len, got min_len={min_len}, max_len={max_len}")
    return [synthetic_episode(seed, i, min_len, max_len) for i in range(num_episodes)]
