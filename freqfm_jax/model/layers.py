"""Building blocks of the shared-attention transformer: norms, MLP, RoPE, time embedding, attention.

Precision rule for the whole model: parameters are float32; matmuls run in the compute dtype
(`nnx.Linear(dtype=compute, param_dtype=float32)`); norms, RoPE and softmax run in float32.

Memory rule: the elementwise stages that autodiff would make keep several full-size intermediates
for the backward pass (RMSNorm: the float32 normalised x; GeGLU: the tanh-GELU's inner values, the
activation) are `jax.checkpoint`ed: the backward pass recomputes them from their inputs, which it
keeps anyway (the residual stream, the gate / up matmul output), in the fusion that consumes them.
Same values, about half the memory the train step keeps for its backward pass
(docs/decisions.md, Model).
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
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


@functools.partial(jax.checkpoint, static_argnums=(3,))
def _modulated_rms_norm(x, scale, shift, dtype):
    """`rms_normalize(x) * (1 + scale) (+ shift)` in float32, cast to dtype (see the memory rule)."""
    normed = _rms_normalize(x) * (1.0 + scale)
    if shift is not None:
        normed = normed + shift
    return normed.astype(dtype)


class RMSNorm(nnx.Module):
    """Gemma's RMSNorm, `x / rms(x) * (1 + scale)` with zero-initialised scale, in float32."""

    def __init__(self, width: int, dtype):
        self.scale = nnx.Param(jnp.zeros((width,), jnp.float32))
        self.dtype = dtype

    def __call__(self, x, cond=None):
        """x [..., W] -> (normed [..., W] in compute dtype, gate None)."""
        del cond
        return _modulated_rms_norm(x, self.scale[...], None, self.dtype), None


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
        return _modulated_rms_norm(x, scale[:, None], shift[:, None], self.dtype), gate[:, None]


@jax.checkpoint
def _geglu(gate_up):
    """[..., 2 hidden] (gate; up) -> gelu(gate) * up [..., hidden] (see the memory rule)."""
    gate, up = jnp.split(gate_up, 2, axis=-1)
    return jax.nn.gelu(gate, approximate=True) * up


class GatedMLP(nnx.Module):
    """Gemma's GeGLU MLP: down(gelu(gate(x)) * up(x))."""

    def __init__(self, width: int, hidden: int, dtype, rngs: nnx.Rngs):
        self.gate_up = linear(width, 2 * hidden, dtype, rngs)
        self.down = linear(hidden, width, dtype, rngs)

    def __call__(self, x):
        return self.down(_geglu(self.gate_up(x)))


def rope_table(positions, head_dim: int):
    """RoPE angles of Gemma's half-split layout, computed once per forward pass and shared by the
    Q and K of every layer (they depend on the positions only).

    positions int [B, T] -> (sin, cos), each float32 [B, T, 1, head_dim // 2].
    """
    half = head_dim // 2
    inv_freq = ROPE_THETA ** (-jnp.arange(half, dtype=jnp.float32) / half)
    angles = positions.astype(jnp.float32)[..., None, None] * inv_freq
    return jnp.sin(angles), jnp.cos(angles)


def apply_rope(x, table):
    """Rotary position embedding: x [B, T, heads, head_dim], table = rope_table(positions)
    -> same shape and dtype as x (rotated in float32)."""
    sin, cos = table
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


def fused_projection(x, linears):
    """Bias-free `linear`s that read the same x, as ONE matmul: their kernels are concatenated
    along the output axis in the compute dtype (the cast to it happens anyway and XLA fuses the
    concatenation into it; the gradient is a slice), so x is read once and the GEMM is wider.
    Same arithmetic as calling each layer: x [..., W] -> tuple of [..., out_i].
    """
    dtype = linears[0].dtype
    kernels = [lin.kernel[...].astype(dtype) for lin in linears]
    kernel = kernels[0] if len(kernels) == 1 else jnp.concatenate(kernels, axis=1)
    y = jax.lax.dot_general(x.astype(dtype), kernel, (((x.ndim - 1,), (0,)), ((), ())))
    splits = np.cumsum([k.shape[1] for k in kernels])[:-1].tolist()
    return tuple(jnp.split(y, splits, axis=-1))


def _time_frequencies(width: int, xp=jnp):
    """The angular frequencies [width // 2] of the sinusoidal time embedding (xp: jnp or np)."""
    if width % 2:
        raise ValueError(f"time-embedding width must be even, got {width}")
    fraction = xp.linspace(0.0, 1.0, width // 2)
    period = TIME_MIN_PERIOD * (TIME_MAX_PERIOD / TIME_MIN_PERIOD) ** fraction
    return 2 * math.pi / period


def sinusoidal_time_embedding(t, width: int):
    """openpi's `posemb_sincos`: t [B] -> float32 [B, width] (the sines, then the cosines)."""
    angles = t.astype(jnp.float32)[:, None] * _time_frequencies(width)[None, :]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def flip_time_rows(kernel):
    """kernel [width, out] of a layer that reads `sinusoidal_time_embedding(t, width)` -> the
    kernel that gives the same output from the embedding of 1 - t, i.e. from the flipped time of
    openpi's convention (t = 1 noise, docs/design.md §2). Exact: per frequency w, (sin, cos) of
    w (1 - t) is a reflection of (sin, cos) of w t, [[-cos w, sin w], [sin w, cos w]], so the
    rows mix pairwise; the map is its own inverse. Works on numpy arrays and traced values."""
    width = kernel.shape[0]
    freq = _time_frequencies(width, np)[:, None]  # float64: exact coefficients at w ~ 1.6e3
    cos, sin = np.cos(freq).astype(np.float32), np.sin(freq).astype(np.float32)
    first, second = kernel[:width // 2], kernel[width // 2:]
    flipped = (-cos * first + sin * second, sin * first + cos * second)
    if isinstance(kernel, np.ndarray):
        return np.concatenate(flipped, axis=0)
    return jnp.concatenate(flipped, axis=0)


def attention(q, k, v, mask):
    """Masked grouped-query attention with float32 logits and softmax.

    q [B, Tq, H, hd], k / v [B, Tk, G, hd] with G dividing H (query head h reads KV head
    h // (H / G): G = H is multi-head, G = 1 multi-query attention), mask bool broadcastable to
    [B, Tq, Tk] -> [B, Tq, H * hd] in the compute dtype of v.
    """
    b, tq, h, hd = q.shape
    g = k.shape[2]
    if h % g:
        raise ValueError(f"attention: {g} KV heads do not divide {h} query heads")
    q = q.reshape(b, tq, g, h // g, hd)  # a free reshape: heads are the minor axis
    logits = jnp.einsum("bqgrd,bkgd->bgqrk", q, k, preferred_element_type=jnp.float32)
    logits = logits / math.sqrt(hd)
    logits = jnp.where(mask[:, None, :, None, :], logits, _MASKED_LOGIT)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bgqrk,bkgd->bqgrd", probs, v)
    return out.reshape(b, tq, h * hd)
