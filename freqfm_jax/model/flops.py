"""Analytic matmul FLOPs of the ActionExpert (2 m n k per matmul, attention included), for MFU.

Counts exactly the matmuls `action_expert.py` runs: norms, RoPE, softmax and activations are left
out (they are not what MFU measures). Embedding lookups are gathers, not matmuls. The fused QKV
projection counts as its two parts; grouped-query attention's K, V projections have
`num_kv_heads x head_dim` outputs, its attention products the FLOPs of all `num_heads` query
heads. The training count is forward x 3 whatever `remat` recomputes (model FLOPs, not hardware
FLOPs: recomputation is overhead, as in the usual MFU). Pixel observation modes add the vision
tower's FLOPs per camera (model/vision.py) to the prefix embedding.
"""
from freqfm_jax import embodiment
from freqfm_jax.model import vision
from freqfm_jax.model.action_expert import ModelConfig


def _prefix_embed_flops(c: ModelConfig) -> float:
    flops = 0.0
    if c.objects:
        flops += 2 * c.max_objects * c.object_features * c.width
    if c.pixels:
        flops += embodiment.NUM_CAMERAS * vision.flops_per_image(c.vision, c.width)
    if c.backbone == "pi05":
        flops += 2 * c.state_dim * c.width
    return flops


def _suffix_embed_flops(c: ModelConfig) -> float:
    ew, h = c.expert_width, c.horizon
    flops = 2 * h * c.action_dim * ew  # action_in_proj
    if c.backbone == "pi0":
        flops += 2 * c.state_dim * ew  # suffix state token
        flops += 2 * h * (2 * ew * ew + ew * ew)  # action-time MLP (in: 2ew -> ew, out: ew -> ew)
    else:
        flops += 2 * 2 * ew * ew  # time MLP, once per sample
        # adaRMSNorm modulations: two per layer + the final norm, ew -> 3 ew each.
        flops += 2 * (2 * c.depth + 1) * ew * 3 * ew
    flops += 2 * h * ew * c.action_dim  # action_out_proj
    return flops


def _stream_flops(tokens, width, mlp_dim, inner, kv_inner, *, kv_only) -> float:
    """Per-layer projection + MLP FLOPs of one stream over `tokens` tokens."""
    flops = 2 * tokens * width * 2 * kv_inner  # kv_proj
    if not kv_only:
        flops += 2 * tokens * width * inner  # q_proj
        flops += 2 * tokens * inner * width  # out_proj
        flops += 2 * tokens * width * 3 * mlp_dim  # GeGLU: gate_up (2 mlp) + down
    return flops


def _attention_flops(queries, keys, inner) -> float:
    return 2 * 2 * queries * keys * inner  # logits q k^T and probs @ v, over all query heads


def _inner(c: ModelConfig):
    return c.num_heads * c.head_dim, c.num_kv_heads * c.head_dim


def prefix_flops_per_sample(config: ModelConfig) -> float:
    """`prefix_cache` forward FLOPs of one sample (prefix attends to itself only)."""
    c, lp = config, config.prefix_length
    inner, kv_inner = _inner(c)
    flops = _prefix_embed_flops(c)
    for i in range(c.depth):
        last = i == c.depth - 1
        flops += _stream_flops(lp, c.width, c.mlp_dim, inner, kv_inner, kv_only=last)
        if not last:
            flops += _attention_flops(lp, lp, inner)
    return float(flops)


def velocity_flops_per_sample(config: ModelConfig) -> float:
    """`velocity` (one solver evaluation against a cache) forward FLOPs of one sample."""
    c = config
    inner, kv_inner = _inner(c)
    s, keys = c.suffix_length, c.prefix_length + c.suffix_length
    flops = _suffix_embed_flops(c)
    flops += c.depth * (_stream_flops(s, c.expert_width, c.expert_mlp_dim, inner, kv_inner,
                                      kv_only=False)
                        + _attention_flops(s, keys, inner))
    return float(flops)


def flops_per_sample(config: ModelConfig, training: bool) -> float:
    """FLOPs of one sample through `ActionExpert.__call__` (the joint pass); x3 (forward +
    backward) when `training`. Inference with a cache: `prefix_flops_per_sample` once plus
    `velocity_flops_per_sample` per solver evaluation (per row of a doubled batch under CFG)."""
    c = config
    inner, kv_inner = _inner(c)
    lp, s = c.prefix_length, c.suffix_length
    flops = _prefix_embed_flops(c) + _suffix_embed_flops(c)
    for i in range(c.depth):
        last = i == c.depth - 1
        flops += _stream_flops(lp, c.width, c.mlp_dim, inner, kv_inner, kv_only=last)
        flops += _stream_flops(s, c.expert_width, c.expert_mlp_dim, inner, kv_inner,
                               kv_only=False)
        # Joint attention over [prefix; suffix] (its masked prefix -> suffix block is computed,
        # so counted); in the last layer only suffix queries remain.
        flops += _attention_flops(s if last else lp + s, lp + s, inner)
    return float(flops * (3 if training else 1))
