"""Action chunks: the H actions from step t on, the last action repeated past the episode end.

Episodes are held as one concatenated array per field plus per-episode offsets, so a batch of
chunks is one fancy-indexing gather (no Python loop per sample).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class ConcatenatedEpisodes:
    """Per-step arrays of E episodes laid end to end; S = sum of the lengths.

    actions: [S, D]; offsets: int64 [E] (row of each episode's step 0); lengths: int64 [E].
    """

    actions: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray

    @classmethod
    def from_actions(cls, actions: Sequence[np.ndarray]) -> "ConcatenatedEpisodes":
        """actions: E arrays [T_e, D] with T_e >= 1."""
        if len(actions) == 0:
            raise ValueError("no episodes")
        lengths = np.array([len(a) for a in actions], np.int64)
        if np.any(lengths < 1):
            raise ValueError(f"episode {int(np.argmin(lengths))} has no steps")
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        return cls(np.concatenate(actions, axis=0), offsets, lengths)

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)


def chunk_index(lengths: np.ndarray) -> np.ndarray:
    """int64 [N, 2] rows (episode, t): one chunk per step of every episode, N = sum(lengths)."""
    lengths = np.asarray(lengths, np.int64)
    episode = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    t = np.arange(int(lengths.sum()), dtype=np.int64) - np.repeat(starts, lengths)
    return np.stack([episode, t], axis=1)


def step_rows(episodes: ConcatenatedEpisodes, indices: np.ndarray) -> np.ndarray:
    """int64 [B]: the row of step (episode, t) in the concatenated per-step arrays."""
    indices = np.asarray(indices, np.int64)
    return episodes.offsets[indices[:, 0]] + indices[:, 1]


def chunk_rows(episodes: ConcatenatedEpisodes, indices: np.ndarray, horizon: int) -> np.ndarray:
    """int64 [B, H]: rows of actions t..t+H-1, clamped to the episode's last step."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    indices = np.asarray(indices, np.int64)
    remaining = episodes.lengths[indices[:, 0]] - 1 - indices[:, 1]  # steps after t, [B]
    if np.any(remaining < 0) or np.any(indices[:, 1] < 0):
        raise ValueError("chunk index (episode, t) with t outside its episode")
    # Clamping the within-chunk offset repeats the last action past the end (docs/design.md §4).
    within = np.minimum(np.arange(horizon, dtype=np.int64)[None, :], remaining[:, None])
    return step_rows(episodes, indices)[:, None] + within


def gather_chunks(episodes: ConcatenatedEpisodes, indices: np.ndarray, horizon: int) -> np.ndarray:
    """Raw action chunks [B, H, D] for the chunk indices [B, 2] (episode, t)."""
    return episodes.actions[chunk_rows(episodes, indices, horizon)]
