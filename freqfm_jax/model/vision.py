"""A SigLIP-shaped vision tower: camera images -> image tokens of the prefix (docs/design.md §4).

The ViT of SigLIP as PaliGemma (and so pi0) uses it (big_vision's `vit.py`): non-overlapping
P x P patches embedded by one matmul (a stride-P convolution), learned position embeddings, pre-LN
transformer blocks (LayerNorm -> multi-head attention -> residual, LayerNorm -> GELU MLP ->
residual) and a final LayerNorm; no pooling head, every patch is a token. PaliGemma's linear
projector then maps the tokens to the language model's width. Each camera goes through the same
tower (shared weights, as pi0's views), and its tokens keep their camera's order.

Pixels enter as uint8 RGB and are mapped to [-1, 1] (SigLIP's input range). Weights are random
here (no SigLIP checkpoint): the tower is trained with the policy.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import nnx

from freqfm_jax.model.layers import attention, linear

@dataclasses.dataclass(frozen=True)
class VisionConfig:
    """Static shape of the tower: image_size x image_size inputs, patch P, width W."""

    image_size: int
    patch: int
    width: int
    depth: int
    mlp_dim: int
    num_heads: int

    def __post_init__(self):
        for field in ("image_size", "patch", "width", "depth", "mlp_dim", "num_heads"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"VisionConfig.{field}: must be a positive integer, got "
                                 f"{value!r}")
        if self.image_size % self.patch:
            raise ValueError(f"VisionConfig.image_size: {self.image_size} is not a multiple of "
                             f"the patch {self.patch}")
        if self.width % self.num_heads:
            raise ValueError(f"VisionConfig.num_heads: {self.num_heads} does not divide width "
                             f"{self.width}")

    @property
    def tokens(self) -> int:
        """N: tokens per image, (image_size / patch)²."""
        return (self.image_size // self.patch) ** 2


def patchify(images, patch: int):
    """[..., S, S, 3] -> [..., (S / P)², P * P * 3], patches in raster order (row-major), each
    flattened as (row, column, channel): a stride-P convolution's receptive fields."""
    *lead, s, _, ch = images.shape
    n = s // patch
    x = images.reshape(*lead, n, patch, n, patch, ch)
    x = jnp.moveaxis(x, -3, -4)  # [..., n, n, P, P, ch]
    return x.reshape(*lead, n * n, patch * patch * ch)


class VisionBlock(nnx.Module):
    """Pre-LN ViT block: x + attn(LN(x)), then x + mlp(LN(x)) (biases as SigLIP's)."""

    def __init__(self, c: VisionConfig, dtype, rngs: nnx.Rngs):
        self.num_heads, self.head_dim = c.num_heads, c.width // c.num_heads
        ln = lambda: nnx.LayerNorm(c.width, epsilon=1e-6, dtype=jnp.float32,  # noqa: E731
                                   param_dtype=jnp.float32, rngs=rngs)
        self.attn_norm = ln()
        self.qkv = linear(c.width, 3 * c.width, dtype, rngs, use_bias=True)
        self.out = linear(c.width, c.width, dtype, rngs, use_bias=True)
        self.mlp_norm = ln()
        self.mlp_in = linear(c.width, c.mlp_dim, dtype, rngs, use_bias=True)
        self.mlp_out = linear(c.mlp_dim, c.width, dtype, rngs, use_bias=True)
        self.dtype = dtype

    def __call__(self, x):
        """x [B, N, W] float32 -> [B, N, W] float32."""
        b, n, _ = x.shape
        h = self.attn_norm(x).astype(self.dtype)
        q, k, v = jnp.split(self.qkv(h).reshape(b, n, 3 * self.num_heads, self.head_dim), 3, 2)
        everything = jnp.ones((1, 1, n), bool)  # no padding: every patch sees every patch
        x = x + self.out(attention(q, k, v, everything)).astype(jnp.float32)
        h = self.mlp_norm(x).astype(self.dtype)
        return x + self.mlp_out(jax.nn.gelu(self.mlp_in(h), approximate=True)).astype(jnp.float32)


def _block(block, x):  # a function, so that nnx.remat can wrap it
    return block(x)


class VisionTower(nnx.Module):
    """images uint8 [B, cameras, S, S, 3] -> tokens [B, cameras * N, out_width] float32."""

    def __init__(self, c: VisionConfig, out_width: int, dtype, rngs: nnx.Rngs):
        self.config, self.dtype = c, dtype
        self.patch_embed = linear(c.patch * c.patch * 3, c.width, dtype, rngs, use_bias=True)
        self.pos_embed = nnx.Param(
            nnx.initializers.normal(1.0 / math.sqrt(c.width))(  # big_vision's "learn" init
                rngs.params(), (c.tokens, c.width)))
        self.blocks = nnx.List([VisionBlock(c, dtype, rngs) for _ in range(c.depth)])
        self.final_norm = nnx.LayerNorm(c.width, epsilon=1e-6, dtype=jnp.float32,
                                        param_dtype=jnp.float32, rngs=rngs)
        self.projector = linear(c.width, out_width, dtype, rngs, use_bias=True)  # PaliGemma's

    def __call__(self, images, remat_policy=None):
        """remat_policy: a jax.checkpoint policy for each block in the backward pass (None: keep
        every activation), as the shared layers' ModelConfig.remat."""
        c = self.config
        want = (c.image_size, c.image_size, 3)
        if images.ndim != 5 or tuple(images.shape[2:]) != want:
            raise ValueError(f"images have shape {tuple(images.shape)}, expected "
                             f"[B, cameras, {c.image_size}, {c.image_size}, 3]")
        b, cams = images.shape[:2]
        x = images.astype(jnp.float32) * (2.0 / 255.0) - 1.0  # SigLIP's [-1, 1]
        x = patchify(x.reshape(b * cams, *want), c.patch)
        x = self.patch_embed(x.astype(self.dtype)).astype(jnp.float32) + self.pos_embed[...]
        run = _block if remat_policy is None else nnx.remat(_block, policy=remat_policy)
        for block in self.blocks:
            x = run(block, x)
        x = self.projector(self.final_norm(x).astype(self.dtype)).astype(jnp.float32)
        return x.reshape(b, cams * c.tokens, -1)


def flops_per_image(c: VisionConfig, out_width: int) -> float:
    """Matmul FLOPs (2 m n k) of one image through the tower and its projector (as flops.py)."""
    n, w = c.tokens, c.width
    flops = 2 * n * (c.patch * c.patch * 3) * w  # patch embedding
    per_block = 2 * n * w * 3 * w + 2 * n * w * w  # qkv, output projection
    per_block += 2 * 2 * n * n * w  # logits and probs @ v over all heads
    per_block += 2 * 2 * n * w * c.mlp_dim  # MLP in and out
    flops += c.depth * per_block
    flops += 2 * n * w * out_width  # projector
    return float(flops)
