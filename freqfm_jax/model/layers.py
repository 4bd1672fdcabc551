"""Building blocks of the shared-attention transformer: norms, MLP, RoPE, time embedding, attention.

Precision rule for the whole model: parameters are float32; matmuls run in the compute dtype
(`nnx.Linear(dtype=compute, param_dtype=float32)`); norms, RoPE and softmax run in float32.
"""
import math

import jax
import jax.numpy as jnp
from flax import nnx

NORM_EPS = 1e-6
ROPE_THETA = 10_000.0  # as Gemma / pi0
# Sinusoidal time-embedding periods of openpi's pi0 (`posemb_sincos`), chosen there for t in [0, 1].
TIME_MIN_PERIOD = 4e-3
TIME_MAX_PERIOD = 4.0
_MASKED_LOGIT = -1e30  # finite, so a query with no valid key gets a uniform row instead of NaN


def linear(in_features, out_features, dtype, rngs, *, use_bias=False, zero_init=False):
    """nnx.Linear with float32 parameters computing in `dtype`."""
    kwargs = {}
    if zero_init:
        kwargs = dict(kernel_init=nnx.initializers.zeros_init(),
                      bias_init=nnx.initializers.zeros_init())
    return nnx.Linear(in_features, out_features, use_bias=use_bias, dtype=dtype,
                      param_dtype=jnp.float32, rngs=rngs, **kwargs)


def _rms_normalize(x):
    x = x.astype(jnp.float32)
    return x * jax.lax.rsqrt(jnp.mean(jnp.square(x), axis=-1, keepdims=True) + NORM_EPS)


class RMSNorm(nnx.Module):
    """Gemma's RMSNorm, `x / rms(x) * (1 + scale)` with zero-initialised scale, in float32."""

    def __init__(self, width: int, dtype):
        self.scale = nnx.Param(jnp.zeros((width,), jnp.float32))
        self.dtype = dtype

    def __call__(self, x, cond=None):
        """x [..., W] -> (normed [..., W] in compute dtype, gate None)."""
        del cond
        return (_rms_normalize(x) * (1.0 + self.scale[...])).astype(self.dtype), None


class AdaRMSNorm(nnx.Module):
    """pi05's adaptive RMSNorm: scale / shift / gate regressed from the time condition.

    The modulation is zero-initialised (as openpi and DiT's adaLN-Zero), so every gated residual
    branch of the expert starts as the identity and the norm starts as a plain RMSNorm.
    """

    def __init__(self, width: int, cond_width: int, dtype, rngs: nnx.Rngs):
        self.modulation = linear(cond_width, 3 * width, dtype, rngs, use_bias=True, zero_init=True)
        self.dtype = dtype

    def __call__(self, x, cond):
        """x [B, T, W], cond [B, C] -> (normed [B, T, W], gate [B, 1, W] float32)."""
        scale, shift, gate = jnp.split(self.modulation(cond).astype(jnp.float32), 3, axis=-1)
        normed = _rms_normalize(x) * (1.0 + scale[:, None]) + shift[:, None]
        return normed.astype(self.dtype), gate[:, None]


class GatedMLP(nnx.Module):
    """Gemma's GeGLU MLP: down(gelu(gate(x)) * up(x))."""

    def __init__(self, width: int, hidden: int, dtype, rngs: nnx.Rngs):
        self.gate_up = linear(width, 2 * hidden, dtype, rngs)
        self.down = linear(hidden, width, dtype, rngs)

    def __call__(self, x):
        gate, up = jnp.split(self.gate_up(x), 2, axis=-1)
        return self.down(jax.nn.gelu(gate, approximate=True) * up)


def apply_rope(x, positions):
    """Rotary position embedding (Gemma's half-split layout).

    x [B, T, heads, head_dim], positions int [B, T] -> same shape and dtype as x.
    """
    half = x.shape[-1] // 2
    inv_freq = ROPE_THETA ** (-jnp.arange(half, dtype=jnp.float32) / half)
    angles = positions.astype(jnp.float32)[..., None, None] * inv_freq  # [B, T, 1, half]
    sin, cos = jnp.sin(angles), jnp.cos(angles)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


def sinusoidal_time_embedding(t, width: int):
    """openpi's `posemb_sincos`: t [B] -> float32 [B, width]."""
    if width % 2:
        raise ValueError(f"time-embedding width must be even, got {width}")
    fraction = jnp.linspace(0.0, 1.0, width // 2)
    period = TIME_MIN_PERIOD * (TIME_MAX_PERIOD / TIME_MIN_PERIOD) ** fraction
    angles = t.astype(jnp.float32)[:, None] * (2 * math.pi / period)[None, :]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def attention(q, k, v, mask):
    """Masked multi-head attention with float32 logits and softmax.

    q [B, Tq, heads, hd], k / v [B, Tk, heads, hd], mask bool [B, Tq, Tk] -> [B, Tq, heads * hd]
    in the compute dtype of v.
    """
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
    logits = logits / math.sqrt(q.shape[-1])
    logits = jnp.where(mask[:, None], logits, _MASKED_LOGIT)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bhqk,bkhd->bqhd", probs, v)
    return out.reshape(*out.shape[:2], -1)
