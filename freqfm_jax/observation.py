"""What the action expert conditions on: one typed record instead of dicts keyed by strings.

The policy reads the instruction, the proprio state and, by observation mode (`MODES`,
docs/design.md §4), the simulator's object state, the cameras' images or both. A NamedTuple is a
pytree, so an `Observation` passes through jit, vmap, device_put and tree_map as the dict did,
and a misspelt field fails at once; `images` is None (no leaf) where nothing renders.
"""
from typing import Any, NamedTuple

import numpy as np

from freqfm_jax import embodiment

# Observation modes (config model.observation): what the prefix holds besides the instruction.
MODES = ("state", "pixels", "pixels+state")


def uses_pixels(mode: str) -> bool:
    return mode in ("pixels", "pixels+state")


def uses_objects(mode: str) -> bool:
    return mode in ("state", "pixels+state")


Array = Any  # a numpy array on the host, a jax.Array on device or traced: the same record


class Observation(NamedTuple):
    """A batch of B observations, L = max_tokens language tokens.

    tokens: int32 [B, L] (padding ids where token_mask is False)
    token_mask: bool [B, L]
    state: float32 [B, embodiment.STATE_DIM] (normalised where the model reads it)
    object_state: float32 [B, embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES] (raw; absent
        slots have a zero present column, embodiment.object_mask)
    images: uint8 [B, embodiment.NUM_CAMERAS, S, S, 3] (pixel modes; None otherwise)
    """

    tokens: Array
    token_mask: Array
    state: Array
    object_state: Array
    images: Array = None


def fake(batch: int, max_tokens: int, image_size: int = 0) -> Observation:
    """Zeros of valid shapes and dtypes (every token valid, no object present; images of
    image_size if > 0): for shape inference, tests and benchmarks."""
    images = None
    if image_size:
        images = np.zeros((batch, embodiment.NUM_CAMERAS, image_size, image_size, 3), np.uint8)
    return Observation(
        tokens=np.zeros((batch, max_tokens), np.int32),
        token_mask=np.ones((batch, max_tokens), bool),
        state=np.zeros((batch, embodiment.STATE_DIM), np.float32),
        object_state=np.zeros((batch, embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES),
                              np.float32),
        images=images)


def check(obs, *, max_tokens: int | None = None, state_dim: int = embodiment.STATE_DIM,
          max_objects: int = embodiment.MAX_OBJECTS,
          object_features: int = embodiment.OBJECT_FEATURES, image_size: int = 0) -> int:
    """Raises ValueError naming the first field of a wrong shape; returns the batch size B.

    The defaults are the embodiment's; a model of other shapes passes its own (tests build tiny
    ones). max_tokens None accepts any L shared by tokens and token_mask; image_size > 0 requires
    images of that size (pixel modes).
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
    if image_size:
        want = (batch, embodiment.NUM_CAMERAS, image_size, image_size, 3)
        got = None if obs.images is None else tuple(np.shape(obs.images))
        if got != want:
            raise ValueError(f"observation.images has shape {got}, expected {want} (uint8 RGB "
                             "per camera: a pixel observation mode)")
    return batch
