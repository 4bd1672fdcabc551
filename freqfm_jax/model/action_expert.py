"""pi0-style condition backbone + Flow-Matching action expert with attention shared layer by layer.

Two parameter sets run side by side (as openpi's pi0 with its Gemma backbone and action expert):

- the prefix (condition) stream, width `width`: by observation mode (`observation.MODES`) the
  image tokens of each camera (model/vision.py, before the language as in pi0 / PaliGemma),
  language tokens, one token per object slot and, for `pi05`, one proprio-state token;
- the expert (suffix) stream, width `expert_width`: H action tokens and, for `pi0`, the state token.

In every layer each stream pre-norms (RMSNorm) and projects its own Q, K, V (one fused matmul)
with the same `num_heads x head_dim` queries and `num_kv_heads x head_dim` keys / values (grouped-
query attention; Gemma-2B and pi0 use one KV head); attention runs over the [prefix; suffix]
sequence; each stream then applies its own output projection and GeGLU MLP. Mask: prefix queries
see valid prefix keys only (never the suffix); suffix queries see all valid prefix keys and every
suffix key. Because the prefix never sees the suffix, its per-layer K, V are computed once per
sample (`prefix_cache`) and reused at every solver step (`velocity`).

Why one joint attention over concatenated [prefix; suffix] Q, K, V rather than a prefix attention
and a suffix attention over two key blocks (one softmax): XLA fuses the concatenation into the
fusion that writes Q and K anyway (RoPE and, for multi-head, the head-major transpose), so it costs
no extra pass over memory, while two blocks add small matmuls and kernels to save a masked
Lp x S block of logits (docs/decisions.md, Model).

Positions: RoPE on Q and K with pi0's positions `cumsum(valid) - 1` over [prefix; suffix], so
padding neither takes a position nor shifts the suffix; object slots are additionally told apart by
a learned slot embedding (they are a set, not a sequence). The RoPE angles are computed once per
pass, not per layer.

Memory: `remat` recomputes each layer's (and vision block's) activations in the backward pass
instead of keeping them ("full": keeps only the layer inputs; "dots": keeps the matmul outputs,
recomputes norms, RoPE, attention and activations), for large presets at large batches.

Time conditioning: `pi0` concatenates the action embedding with a sinusoidal time embedding and
fuses them with a swish MLP per action token; `pi05` feeds a time MLP into adaRMSNorm
(scale / shift / gate) in every expert norm, and action tokens carry no time.

Condition dropout (the unconditional branch of CFG / STB-CFG, docs/design.md §3): a learned null
prefix `[Lp, width]`, all valid, replaces the whole prefix embedding where `drop_mask` is True.
pi0's state token lives in the suffix and is never dropped.

One module of ~470 lines: ModelConfig's checks and lengths are the network's own invariants (the
prefix / suffix layout, RoPE's even head_dim, GQA's head ratio), so they stay beside the layers.
"""
import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
from flax import nnx

from freqfm_jax import embodiment
from freqfm_jax import observation as observation_lib
from freqfm_jax.model.layers import (AdaRMSNorm, GatedMLP, RMSNorm, apply_rope, attention,
                                     fused_projection, linear, rope_table,
                                     sinusoidal_time_embedding)
from freqfm_jax.model.vision import VisionConfig, VisionTower

BACKBONES = ("pi0", "pi05")
COMPUTE_DTYPES = ("bfloat16", "float32")
# Per-layer rematerialisation (jax.checkpoint) policies of the training pass; None: no remat.
REMAT_POLICIES = {
    "none": None,
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}
_EMBED_INIT_STD = 0.02  # learned slot embeddings and the null prefix


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Static, hashable description of an ActionExpert (safe as a jit static argument)."""

    backbone: str
    depth: int
    num_heads: int
    head_dim: int
    width: int
    mlp_dim: int
    expert_width: int
    expert_mlp_dim: int
    compute_dtype: str
    horizon: int
    action_dim: int
    state_dim: int
    max_tokens: int
    vocab_size: int
    max_objects: int
    object_features: int
    num_kv_heads: int = 0  # keys / values heads (grouped-query attention); 0: num_heads
    remat: str = "none"  # a key of REMAT_POLICIES (training memory; the function is the same)
    observation: str = "state"  # a name from observation.MODES
    # The vision tower's shape (pixel modes; 0 in the state mode, where no tower is built).
    image_size: int = 0
    vision_patch: int = 0
    vision_width: int = 0
    vision_depth: int = 0
    vision_mlp_dim: int = 0
    vision_heads: int = 0

    def __post_init__(self):
        if self.observation not in observation_lib.MODES:
            raise ValueError(f"ModelConfig.observation: {self.observation!r} is not one of "
                             f"{observation_lib.MODES}")
        if self.pixels:
            self.vision  # noqa: B018 (checks the tower's shape)
        if self.backbone not in BACKBONES:
            raise ValueError(f"ModelConfig.backbone: {self.backbone!r} is not one of {BACKBONES}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"ModelConfig.compute_dtype: {self.compute_dtype!r} is not one of "
                             f"{COMPUTE_DTYPES}")
        if self.num_kv_heads == 0:
            object.__setattr__(self, "num_kv_heads", self.num_heads)
        if self.remat not in REMAT_POLICIES:
            raise ValueError(f"ModelConfig.remat: {self.remat!r} is not one of "
                             f"{tuple(REMAT_POLICIES)}")
        for field in ("depth", "num_heads", "num_kv_heads", "head_dim", "width", "mlp_dim",
                      "expert_width", "expert_mlp_dim", "horizon", "action_dim", "state_dim",
                      "max_tokens", "vocab_size", "max_objects", "object_features"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ModelConfig.{field}: must be a positive integer, got {value!r}")
        if self.object_features != embodiment.OBJECT_FEATURES:
            raise ValueError(f"ModelConfig.object_features: must be embodiment.OBJECT_FEATURES = "
                             f"{embodiment.OBJECT_FEATURES} (the object mask reads its present "
                             f"column), got {self.object_features}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"ModelConfig.num_kv_heads: {self.num_kv_heads} must divide "
                             f"num_heads = {self.num_heads}")
        if self.head_dim % 2:
            raise ValueError(f"ModelConfig.head_dim: RoPE needs an even head_dim, got "
                             f"{self.head_dim}")
        if self.expert_width % 2:
            raise ValueError(f"ModelConfig.expert_width: the sinusoidal time embedding needs an "
                             f"even width, got {self.expert_width}")

    @property
    def pixels(self) -> bool:
        return observation_lib.uses_pixels(self.observation)

    @property
    def objects(self) -> bool:
        return observation_lib.uses_objects(self.observation)

    @property
    def vision(self) -> VisionConfig | None:
        """The vision tower's shape (None in the state mode)."""
        if not self.pixels:
            return None
        return VisionConfig(image_size=self.image_size, patch=self.vision_patch,
                            width=self.vision_width, depth=self.vision_depth,
                            mlp_dim=self.vision_mlp_dim, num_heads=self.vision_heads)

    @property
    def image_tokens(self) -> int:
        """Image tokens of the prefix: N per camera (0 in the state mode)."""
        return self.vision.tokens * embodiment.NUM_CAMERAS if self.pixels else 0

    @classmethod
    def from_config(cls, cfg, vocab_size: int) -> "ModelConfig":
        """From the experiment ConfigDict (model.*, data.horizon, data.max_tokens); the action,
        state and object shapes come from `freqfm_jax.embodiment`."""
        m = cfg.model
        # .get: bundles exported before these fields existed are multi-head, without remat, of
        # state observations.
        observation = str(m.get("observation", "state"))
        vision = {}
        if observation_lib.uses_pixels(observation):
            vision = dict(image_size=int(m.image_size), vision_patch=int(m.vision_patch),
                          vision_width=int(m.vision_width), vision_depth=int(m.vision_depth),
                          vision_mlp_dim=int(m.vision_mlp_dim),
                          vision_heads=int(m.vision_heads))
        return cls(backbone=str(m.backbone), depth=int(m.depth), num_heads=int(m.num_heads),
                   observation=observation, **vision,
                   num_kv_heads=int(m.get("num_kv_heads", 0)), remat=str(m.get("remat", "none")),
                   head_dim=int(m.head_dim), width=int(m.width), mlp_dim=int(m.mlp_dim),
                   expert_width=int(m.expert_width), expert_mlp_dim=int(m.expert_mlp_dim),
                   compute_dtype=str(m.compute_dtype), horizon=int(cfg.data.horizon),
                   action_dim=embodiment.ACTION_DIM, state_dim=embodiment.STATE_DIM,
                   max_tokens=int(cfg.data.max_tokens), vocab_size=int(vocab_size),
                   max_objects=embodiment.MAX_OBJECTS,
                   object_features=embodiment.OBJECT_FEATURES)

    @property
    def prefix_length(self) -> int:
        """Lp: image tokens (pixel modes) + language tokens + object slots (state modes) (+ the
        state token for pi05)."""
        return (self.image_tokens + self.max_tokens + (self.max_objects if self.objects else 0)
                + (1 if self.backbone == "pi05" else 0))

    @property
    def suffix_length(self) -> int:
        """S: H action tokens (+ the state token for pi0)."""
        return self.horizon + (1 if self.backbone == "pi0" else 0)


@flax.struct.dataclass
class PrefixCache:
    """Per-layer keys / values of the prefix, batch first (tree_map over axis 0 to split / concat).

    k, v: [B, depth, Lp, num_kv_heads, head_dim] (compute dtype, RoPE applied to k);
    mask: bool [B, Lp] (which prefix tokens are valid keys).
    """

    k: jax.Array
    v: jax.Array
    mask: jax.Array


class Stream(nnx.Module):
    """One stream's half of a shared-attention layer (its own norms, projections and MLP).

    `kv_only` (the prefix stream of the last layer): only K, V are needed there, since nothing
    reads the prefix's last-layer outputs, so Q, output projection and MLP are not created.
    """

    def __init__(self, width, mlp_dim, num_heads, num_kv_heads, head_dim, dtype, *, cond_width,
                 kv_only, rngs: nnx.Rngs):
        def norm():
            if cond_width:
                return AdaRMSNorm(width, cond_width, dtype, rngs)
            return RMSNorm(width, dtype)

        self.num_heads, self.num_kv_heads = num_heads, num_kv_heads
        self.head_dim, self.kv_only = head_dim, kv_only
        # Creation order fixes the parameter draws: reordering changes every seed's initial weights.
        self.attn_norm = norm()
        self.kv_proj = linear(width, 2 * num_kv_heads * head_dim, dtype, rngs)
        if not kv_only:
            self.q_proj = linear(width, num_heads * head_dim, dtype, rngs)
            self.out_proj = linear(num_heads * head_dim, width, dtype, rngs)
            self.mlp_norm = norm()
            self.mlp = GatedMLP(width, mlp_dim, dtype, rngs)

    def project(self, x, rope, cond):
        """x [B, T, W] (float32 residual), rope = rope_table(positions) -> q [B, T, heads, hd]
        (None if kv_only), k, v [B, T, kv_heads, hd], gate (None unless adaRMSNorm)."""
        h, gate = self.attn_norm(x, cond)
        split = lambda y, n: y.reshape(*y.shape[:2], n, self.head_dim)  # noqa: E731
        if self.kv_only:
            (kv,) = fused_projection(h, (self.kv_proj,))
            q = None
        else:
            q, kv = fused_projection(h, (self.q_proj, self.kv_proj))
            q = apply_rope(split(q, self.num_heads), rope)
        k, v = jnp.split(split(kv, 2 * self.num_kv_heads), 2, axis=2)
        return q, apply_rope(k, rope), v, gate

    def finish(self, x, attn_out, gate, cond):
        """Output projection + MLP with (gated, for pi05) residuals: -> x [B, T, W] float32."""
        def residual(x, y, gate):
            y = y.astype(jnp.float32)
            return x + (y if gate is None else gate * y)

        x = residual(x, self.out_proj(attn_out), gate)
        h, gate = self.mlp_norm(x, cond)
        return residual(x, self.mlp(h), gate)


class SharedLayer(nnx.Module):
    def __init__(self, config: ModelConfig, dtype, *, last: bool, rngs: nnx.Rngs):
        c = config
        self.prefix = Stream(c.width, c.mlp_dim, c.num_heads, c.num_kv_heads, c.head_dim, dtype,
                             cond_width=None, kv_only=last, rngs=rngs)
        self.expert = Stream(c.expert_width, c.expert_mlp_dim, c.num_heads, c.num_kv_heads,
                             c.head_dim, dtype,
                             cond_width=c.expert_width if c.backbone == "pi05" else None,
                             kv_only=False, rngs=rngs)


def _joint_layer(layer: SharedLayer, prefix, suffix, prefix_rope, suffix_rope, joint_mask, cond):
    """One shared-attention layer of the training pass -> (prefix, suffix) residual streams.

    joint_mask bool [B, Lp + S, Lp + S]. A function, not a method, so that nnx.remat can wrap it
    (`ModelConfig.remat`).
    """
    qp, kp, vp, gp = layer.prefix.project(prefix, prefix_rope, None)
    qs, ks, vs, gs = layer.expert.project(suffix, suffix_rope, cond)
    k, v = jnp.concatenate([kp, ks], 1), jnp.concatenate([vp, vs], 1)
    lp = kp.shape[1]
    if qp is None:  # last layer: nothing reads the prefix any more
        out_s = attention(qs, k, v, joint_mask[:, lp:])
    else:
        out = attention(jnp.concatenate([qp, qs], 1), k, v, joint_mask)
        out_s = out[:, lp:]
        prefix = layer.prefix.finish(prefix, out[:, :lp], gp, None)
    return prefix, layer.expert.finish(suffix, out_s, gs, cond)


def _suffix_positions_and_mask(prefix_mask, suffix_length):
    """prefix_mask [B, Lp] -> suffix positions int [B, S], suffix-query mask bool [B, 1, Lp + S]
    (every suffix query sees the valid prefix keys and all suffix keys)."""
    batch = prefix_mask.shape[0]
    positions = (jnp.sum(prefix_mask, axis=-1, dtype=jnp.int32)[:, None]
                 + jnp.arange(suffix_length, dtype=jnp.int32))
    key_valid = jnp.concatenate([prefix_mask, jnp.ones((batch, suffix_length), bool)], axis=-1)
    return positions, key_valid[:, None, :]


def _prefix_positions(prefix_mask):
    return jnp.cumsum(prefix_mask, axis=-1, dtype=jnp.int32) - 1


class ActionExpert(nnx.Module):
    """v_theta(z_t, t | observation): velocity [B, H, D] float32 (see the module docstring)."""

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        if not isinstance(config, ModelConfig):
            raise ValueError(f"ActionExpert: config must be a ModelConfig, got {type(config)}")
        c = self.config = config
        dtype = jnp.dtype(c.compute_dtype)
        pi05 = c.backbone == "pi05"
        embed_init = nnx.initializers.normal(_EMBED_INIT_STD)
        # Prefix embeddings.
        self.token_embed = nnx.Embed(c.vocab_size, c.width, dtype=dtype, param_dtype=jnp.float32,
                                     rngs=rngs)
        if c.objects:
            self.object_in_proj = linear(c.object_features, c.width, dtype, rngs, use_bias=True)
            self.object_slot_embed = nnx.Param(embed_init(rngs.params(),
                                                          (c.max_objects, c.width)))
        self.null_prefix = nnx.Param(embed_init(rngs.params(), (c.prefix_length, c.width)))
        # State token: in the prefix for pi05, in the suffix for pi0.
        self.state_token_proj = linear(c.state_dim, c.width if pi05 else c.expert_width, dtype,
                                       rngs, use_bias=True)
        # Suffix embeddings and time conditioning.
        ew = c.expert_width
        self.action_in_proj = linear(c.action_dim, ew, dtype, rngs, use_bias=True)
        if pi05:
            self.time_mlp_in = linear(ew, ew, dtype, rngs, use_bias=True)
            self.time_mlp_out = linear(ew, ew, dtype, rngs, use_bias=True)
            self.final_norm = AdaRMSNorm(ew, ew, dtype, rngs)
        else:
            self.action_time_mlp_in = linear(2 * ew, ew, dtype, rngs, use_bias=True)
            self.action_time_mlp_out = linear(ew, ew, dtype, rngs, use_bias=True)
            self.final_norm = RMSNorm(ew, dtype)
        self.layers = nnx.List([SharedLayer(c, dtype, last=i == c.depth - 1, rngs=rngs)
                                for i in range(c.depth)])
        # The velocity head runs in float32 whatever the compute dtype.
        self.action_out_proj = linear(ew, c.action_dim, jnp.float32, rngs, use_bias=True)
        # Last, so that the state mode's parameter draws are those of a model without a tower.
        if c.pixels:
            self.vision = VisionTower(c.vision, c.width, dtype, rngs)

    # ----------------------------------------------------------------------------- input checks
    def _check_prefix_obs(self, obs, drop_mask):
        c = self.config
        batch = observation_lib.check(obs, max_tokens=c.max_tokens, state_dim=c.state_dim,
                                      max_objects=c.max_objects,
                                      object_features=c.object_features,
                                      image_size=c.image_size if c.pixels else 0)
        if tuple(jnp.shape(drop_mask)) != (batch,):
            raise ValueError(f"drop_mask has shape {tuple(jnp.shape(drop_mask))}, "
                             f"expected ({batch},)")
        return batch

    def _check_suffix_inputs(self, state, z_t, t):
        c = self.config
        if z_t.ndim != 3 or tuple(z_t.shape[1:]) != (c.horizon, c.action_dim):
            raise ValueError(f"z_t has shape {tuple(z_t.shape)}, expected [B, {c.horizon}, "
                             f"{c.action_dim}]")
        batch = z_t.shape[0]
        t = jnp.asarray(t)
        if t.ndim == 0:
            t = jnp.broadcast_to(t, (batch,))
        if tuple(t.shape) != (batch,):
            raise ValueError(f"t has shape {tuple(t.shape)}, expected ({batch},) or ()")
        if c.backbone == "pi0":
            if state is None:
                raise ValueError("state is required (pi0's suffix state token)")
            if tuple(state.shape) != (batch, c.state_dim):
                raise ValueError(f"state has shape {tuple(state.shape)}, "
                                 f"expected ({batch}, {c.state_dim})")
        return t

    # ------------------------------------------------------------------------------- embeddings
    def embed_prefix(self, obs, drop_mask):
        """-> prefix tokens [B, Lp, width] float32, prefix mask bool [B, Lp].

        Order: (pixel modes) image tokens [cameras x N], language tokens [L], (state modes)
        object slots [N], (pi05) state token [1]: images before the language as in pi0's
        PaliGemma prefix.
        """
        c = self.config
        batch = self._check_prefix_obs(obs, drop_mask)
        parts, masks = [], []
        if c.pixels:
            parts.append(self.vision(obs.images, REMAT_POLICIES[c.remat]))
            masks.append(jnp.ones((batch, c.image_tokens), bool))
        parts.append(self.token_embed(obs.tokens).astype(jnp.float32))
        masks.append(obs.token_mask.astype(bool))
        if c.objects:
            objects = obs.object_state
            object_mask = embodiment.object_mask(objects)
            # where, not multiply: an absent slot may hold anything (even NaN) and must not leak
            # into the output or, through the projection's kernel gradient, into the parameters.
            objects = jnp.where(object_mask[..., None], objects, 0.0)
            obj = self.object_in_proj(objects).astype(jnp.float32) + self.object_slot_embed[...]
            parts.append(jnp.where(object_mask[..., None], obj, 0.0))
            masks.append(object_mask)
        if c.backbone == "pi05":
            parts.append(self.state_token_proj(obs.state)[:, None].astype(jnp.float32))
            masks.append(jnp.ones((batch, 1), bool))
        tokens = jnp.concatenate(parts, axis=1)
        mask = jnp.concatenate(masks, axis=1)
        drop = jnp.asarray(drop_mask, bool)
        tokens = jnp.where(drop[:, None, None], self.null_prefix[...][None], tokens)
        mask = mask | drop[:, None]  # the null prefix is all valid
        return tokens, mask

    def embed_suffix(self, state, z_t, t):
        """-> suffix tokens [B, S, expert_width] float32, adaRMS condition [B, ew] or None."""
        c = self.config
        t = self._check_suffix_inputs(state, z_t, t)
        actions = self.action_in_proj(z_t)
        time_emb = sinusoidal_time_embedding(t, c.expert_width)
        if c.backbone == "pi05":
            cond = nnx.swish(self.time_mlp_out(nnx.swish(self.time_mlp_in(time_emb))))
            return actions.astype(jnp.float32), cond
        time_tokens = jnp.broadcast_to(time_emb[:, None].astype(actions.dtype), actions.shape)
        fused = self.action_time_mlp_out(
            nnx.swish(self.action_time_mlp_in(jnp.concatenate([actions, time_tokens], -1))))
        state = self.state_token_proj(state)[:, None]
        return jnp.concatenate([state, fused], axis=1).astype(jnp.float32), None

    def _decode(self, suffix, cond):
        h, _ = self.final_norm(suffix[:, -self.config.horizon:], cond)
        return self.action_out_proj(h.astype(jnp.float32))

    # ------------------------------------------------------------------------------- full pass
    def __call__(self, obs, z_t, t, drop_mask):
        """Training pass over the concatenated [prefix; suffix] sequence.

        obs: Observation [B, ...]; z_t [B, H, D]; t [B]; drop_mask bool [B] -> velocity [B, H, D].
        """
        self._check_prefix_obs(obs, drop_mask)  # all inputs checked before any work
        self._check_suffix_inputs(obs.state, z_t, t)
        if z_t.shape[0] != obs.tokens.shape[0]:
            raise ValueError(f"z_t batch {z_t.shape[0]} != observation batch "
                             f"{obs.tokens.shape[0]}")
        c = self.config
        prefix, prefix_mask = self.embed_prefix(obs, drop_mask)
        suffix, cond = self.embed_suffix(obs.state, z_t, t)
        lp, s = prefix.shape[1], suffix.shape[1]
        suffix_pos, suffix_mask = _suffix_positions_and_mask(prefix_mask, s)
        # RoPE angles once for all layers.
        prefix_rope = rope_table(_prefix_positions(prefix_mask), c.head_dim)
        suffix_rope = rope_table(suffix_pos, c.head_dim)
        # Joint mask [B, Lp + S, Lp + S]: prefix queries see prefix keys only.
        key_is_prefix = jnp.arange(lp + s) < lp
        joint_mask = suffix_mask & (key_is_prefix[None, None, :] | ~key_is_prefix[None, :, None])
        layer_fn = _joint_layer
        if REMAT_POLICIES[c.remat] is not None:
            layer_fn = nnx.remat(_joint_layer, policy=REMAT_POLICIES[c.remat])
        for layer in self.layers:
            prefix, suffix = layer_fn(layer, prefix, suffix, prefix_rope, suffix_rope,
                                      joint_mask, cond)
        return self._decode(suffix, cond)

    # --------------------------------------------------------------------------- cached passes
    def _encode_prefix(self, prefix, prefix_mask) -> PrefixCache:
        rope = rope_table(_prefix_positions(prefix_mask), self.config.head_dim)
        keys, values = [], []
        for layer in self.layers:
            q, k, v, gate = layer.prefix.project(prefix, rope, None)
            keys.append(k)
            values.append(v)
            if q is not None:
                out = attention(q, k, v, prefix_mask[:, None, :])
                prefix = layer.prefix.finish(prefix, out, gate, None)
        return PrefixCache(k=jnp.stack(keys, 1), v=jnp.stack(values, 1), mask=prefix_mask)

    def prefix_cache(self, obs, drop_mask) -> PrefixCache:
        """Per-layer prefix K, V: computed once per sample, reused at every solver step."""
        return self._encode_prefix(*self.embed_prefix(obs, drop_mask))

    def null_prefix_cache(self, batch_size: int) -> PrefixCache:
        """The cache of the null prefix (observation-independent): computed for one sample and
        broadcast, so the unconditional branch costs no prefix pass per sample."""
        lp = self.config.prefix_length
        cache = self._encode_prefix(self.null_prefix[...][None], jnp.ones((1, lp), bool))
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch_size,) + x.shape[1:]), cache)

    def velocity(self, cache: PrefixCache, state, z_t, t):
        """Suffix-only pass against a cached prefix: z_t [N, H, D], t [N] -> v [N, H, D] f32.

        state [N, state_dim] is pi0's suffix state token; pi05 ignores it (None is fine).
        """
        c = self.config
        if not isinstance(cache, PrefixCache):
            raise ValueError(f"cache must be a PrefixCache, got {type(cache)}")
        if cache.k.shape[0] != z_t.shape[0]:
            raise ValueError(f"cache batch {cache.k.shape[0]} != z_t batch {z_t.shape[0]}")
        if tuple(cache.k.shape[1:4]) != (c.depth, c.prefix_length, c.num_kv_heads):
            raise ValueError(f"cache.k has shape {tuple(cache.k.shape)}, expected "
                             f"[N, {c.depth}, {c.prefix_length}, {c.num_kv_heads}, "
                             f"{c.head_dim}]")
        suffix, cond = self.embed_suffix(state, z_t, t)
        positions, mask = _suffix_positions_and_mask(cache.mask, suffix.shape[1])
        rope = rope_table(positions, c.head_dim)  # once for all layers
        for i, layer in enumerate(self.layers):
            q, k, v, gate = layer.expert.project(suffix, rope, cond)
            k = jnp.concatenate([cache.k[:, i].astype(k.dtype), k], 1)
            v = jnp.concatenate([cache.v[:, i].astype(v.dtype), v], 1)
            suffix = layer.expert.finish(suffix, attention(q, k, v, mask), gate, cond)
        return self._decode(suffix, cond)


def _concat_batch(a, b):
    return jax.tree.map(lambda x, y: jnp.concatenate([x, y], axis=0), a, b)


def doubled_cache(model: ActionExpert, obs) -> PrefixCache:
    """Cache for the doubled batch concat([cond, null]) of size 2B: rows [:B] conditional, rows
    [B:] the null prefix (as drop_mask=True), so one velocity call evaluates both CFG branches."""
    batch = obs.tokens.shape[0]
    cond = model.prefix_cache(obs, jnp.zeros((batch,), bool))
    return _concat_batch(cond, model.null_prefix_cache(batch))


def make_velocity_fn(model: ActionExpert, obs, guided: bool):
    """-> velocity_fn(z [N, H, D], t [N]) -> v [N, H, D] float32, closing over one prefix cache.

    guided=False: N = B, conditional. guided=True: N = 2B, the caller passes concat([z, z]) and
    gets concat([v_cond, v_uncond]) (the pi0 state token is duplicated here to match).
    """
    if guided:
        cache = doubled_cache(model, obs)
        state = jnp.concatenate([obs.state, obs.state], axis=0)
    else:
        batch = obs.tokens.shape[0]
        cache = model.prefix_cache(obs, jnp.zeros((batch,), bool))
        state = obs.state

    def velocity_fn(z, t):
        return model.velocity(cache, state, z, t)

    return velocity_fn
