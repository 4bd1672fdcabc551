"""The one orthonormal DCT-II of the project (paper eq. dct) and the smooth-dim mask checks.

`ã = C a` along the horizon axis (-2) of `[..., H, D]` chunks, applied to smooth dims only;
`a = Cᵀ ã` inverts it exactly because C is orthonormal. Non-smooth dims (the gripper) pass through
untouched, so they stay in time coordinates (docs/design.md §2).
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np


def check_smooth_mask(smooth_mask, action_dim: int, name: str = "smooth_mask") -> np.ndarray:
    """Validates a concrete boolean mask of length `action_dim`; returns it as numpy bool [D].

    The mask must be static (numpy / list / concrete array): which dims are smooth is a property
    of the embodiment, and branching on it happens in Python before tracing.
    """
    if isinstance(smooth_mask, jax.core.Tracer):
        raise ValueError(f"{name} must be a concrete (static) boolean array, not a traced value")
    mask = np.asarray(smooth_mask)
    if mask.dtype != np.bool_:
        raise ValueError(f"{name} must have dtype bool, got {mask.dtype}")
    if mask.ndim != 1:
        raise ValueError(f"{name} must be 1-D [D], got shape {mask.shape}")
    if mask.shape[0] != action_dim:
        raise ValueError(
            f"{name} has length {mask.shape[0]} but the action dimension D is {action_dim}")
    return mask


def check_horizon(horizon: int, name: str = "horizon") -> int:
    if int(horizon) != horizon or horizon < 2:
        raise ValueError(
            f"{name} must be an integer >= 2 for a DCT along the horizon, got {horizon}")
    return int(horizon)


@functools.lru_cache(maxsize=None)
def _dct_matrix_cached(horizon: int) -> np.ndarray:
    k = np.arange(horizon)[:, None]
    n = np.arange(horizon)[None, :]
    c = np.cos(np.pi * (2 * n + 1) * k / (2 * horizon)) * np.sqrt(2.0 / horizon)
    c[0] *= np.sqrt(0.5)  # the k = 0 row has norm sqrt(1/H): orthonormal scaling
    c.setflags(write=False)
    return c


def dct_matrix(horizon: int) -> np.ndarray:
    """Orthonormal DCT-II matrix C, float64 [H, H]; row k is frequency k (read-only, cached)."""
    return _dct_matrix_cached(check_horizon(horizon, "H"))


def _check_chunks(a, smooth_mask, name):
    shape = np.shape(a)
    if len(shape) < 2:
        raise ValueError(f"{name} must have shape [..., H, D], got {shape}")
    check_horizon(shape[-2], f"{name}.shape[-2] (H)")
    return check_smooth_mask(smooth_mask, shape[-1])


def _apply(matrix: np.ndarray, a, mask: np.ndarray):
    if isinstance(a, np.ndarray):
        out = np.einsum("kh,...hd->...kd", matrix, a.astype(np.float64, copy=False))
        return np.where(mask, out, a)
    a = jnp.asarray(a)
    dtype = jnp.result_type(a.dtype, jnp.float32)
    a = a.astype(dtype)
    # HIGHEST: on GPUs the default f32 matmul may use TF32, whose ~1e-3 relative error would swamp
    # high-frequency coefficients that are decades below the k = 0 power.
    out = jnp.einsum("kh,...hd->...kd", jnp.asarray(matrix, dtype), a,
                     precision=jax.lax.Precision.HIGHEST)
    return jnp.where(jnp.asarray(mask), out, a)


def to_freq(a, smooth_mask):
    """Time -> frequency coordinates: [..., H, D] -> [..., H, D], `C a` on smooth dims only.

    numpy input gives float64 numpy output; jax input gives a jax array of at least float32.
    """
    mask = _check_chunks(a, smooth_mask, "a")
    return _apply(dct_matrix(np.shape(a)[-2]), a, mask)


def from_freq(a_freq, smooth_mask):
    """Frequency -> time coordinates: [..., H, D] -> [..., H, D], `Cᵀ ã` on smooth dims only."""
    mask = _check_chunks(a_freq, smooth_mask, "a_freq")
    return _apply(dct_matrix(np.shape(a_freq)[-2]).T, a_freq, mask)
