"""What the action expert conditions on: one typed record instead of dicts keyed by strings.

The policy reads the instruction and the simulator's proprio and object state (no images). A
NamedTuple is a pytree, so an `Observation` passes through jit, vmap, device_put and tree_map as
the dict did, and a misspelt field fails at once.
"""
from typing import Any, NamedTuple

import numpy as np

from freqfm_jax import embodiment

Array = Any  # a numpy array on the host, a jax.Array on device or traced: the same record


class Observation(NamedTuple):
    """A batch of B observations, L = max_tokens language tokens.

    tokens: int32 [B, L] (padding ids where token_mask is False)
    token_mask: bool [B, L]
    state: float32 [B, embodiment.STATE_DIM] (normalised where the model reads it)
    object_state: float32 [B, embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES] (raw; absent
        slots have a zero present column, embodiment.object_mask)
    """

    tokens: Array
    token_mask: Array
    state: Array
    object_state: Array


def fake(batch: int, max_tokens: int) -> Observation:
    """Zeros of valid shapes and dtypes (every token valid, no object present): for shape
    inference, tests and benchmarks."""
    return Observation(
        tokens=np.zeros((batch, max_tokens), np.int32),
        token_mask=np.ones((batch, max_tokens), bool),
        state=np.zeros((batch, embodiment.STATE_DIM), np.float32),
        object_state=np.zeros((batch, embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES),
                              np.float32))


def check(obs, *, max_tokens: int | None = None, state_dim: int = embodiment.STATE_DIM,
          max_objects: int = embodiment.MAX_OBJECTS,
          object_features: int = embodiment.OBJECT_FEATURES) -> int:
    """Raises ValueError naming the first field of a wrong shape; returns the batch size B.

    The defaults are the embodiment's; a model of other shapes passes its own (tests build tiny
    ones). max_tokens None accepts any L shared by tokens and token_mask.
    """
    if not isinstance(obs, Observation):
        raise ValueError(f"observation must be a freqfm_jax.observation.Observation, "
                         f"got {type(obs).__name__}")
    tokens_shape = tuple(np.shape(obs.tokens))
    if len(tokens_shape) != 2 or (max_tokens is not None and tokens_shape[1] != max_tokens):
        want = f"[B, {max_tokens}]" if max_tokens is not None else "[B, L]"
        raise ValueError(f"observation.tokens has shape {tokens_shape}, expected {want}")
    batch = tokens_shape[0]
    expected = {"token_mask": tokens_shape, "state": (batch, state_dim),
                "object_state": (batch, max_objects, object_features)}
    for field, shape in expected.items():
        got = tuple(np.shape(getattr(obs, field)))
        if got != shape:
            raise ValueError(f"observation.{field} has shape {got}, expected {shape} "
                             f"([B, ...] with B = {batch})")
    return batch
