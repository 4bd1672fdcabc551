"""π0 / π0.5 parameters of an openpi checkpoint -> the ActionExpert's (docs/design.md §3,
"Pretrained weights"; the choices in docs/decisions.md, "openpi import").

openpi's tree, as `openpi.models.model.restore_params` returns it from `<checkpoint>/params` (an
Orbax PyTree checkpoint of `{"params": tree}`; leaves end in "value" when openpi's training saved
them, which `restore` drops as openpi does). Written from Physical-Intelligence/openpi at commit
15a9616a (src/openpi/models/pi0.py, gemma.py, siglip.py, lora.py; the paths also appear in
examples/convert_jax_model_to_pytorch.py). L layers, N query / K key-value heads of width H,
D and F the Gemma width and GeGLU width (`_1`: the action expert's, De and Fe), A = 32 (openpi
pads actions and state to 32 dims), V = 257,152 (PaliGemma's vocabulary); SigLIP: Lv blocks of
width Dv, Hv heads, MLP Mv, P x P patches, T tokens.

    PaliGemma/llm/embedder/input_embedding              [V, D]   (embed() multiplies by sqrt(D))
    PaliGemma/llm/layers/attn/q_einsum{,_1}/w           [L, N, D, H]     (K < N; K = N: qkv_einsum
    PaliGemma/llm/layers/attn/kv_einsum{,_1}/w          [L, 2, K, D, H]   [L, 3, N, D, H] instead)
    PaliGemma/llm/layers/attn/attn_vec_einsum{,_1}/w    [L, N, H, D]
    PaliGemma/llm/layers/pre_attention_norm/scale       [L, D]   (Gemma's x / rms * (1 + scale))
    PaliGemma/llm/layers/pre_ffw_norm/scale             [L, D]
    PaliGemma/llm/layers/mlp{,_1}/gating_einsum         [L, 2, D, F]     (gate; up)
    PaliGemma/llm/layers/mlp{,_1}/linear                [L, F, D]
    PaliGemma/llm/final_norm/scale                      [D]
    π0:   layers/pre_attention_norm_1/scale, layers/pre_ffw_norm_1/scale [L, De], final_norm_1/scale
    π0.5: the same norms adaptive, `<norm>_1/Dense_0/{kernel [(L,) De, 3 De], bias [(L,) 3 De]}`
          (scale; shift; gate from the time condition)
    PaliGemma/img/embedding/{kernel [P, P, 3, Dv], bias [Dv]}     (a stride-P convolution)
    PaliGemma/img/pos_embedding                                    [1, T, Dv]
    PaliGemma/img/Transformer/encoderblock/LayerNorm_{0,1}/{scale, bias}      [Lv, Dv]
    .../encoderblock/MultiHeadDotProductAttention_0/{query,key,value}/kernel  [Lv, Dv, Hv, Dv/Hv]
    .../encoderblock/MultiHeadDotProductAttention_0/{query,key,value}/bias    [Lv, Hv, Dv/Hv]
    .../encoderblock/MultiHeadDotProductAttention_0/out/kernel                [Lv, Hv, Dv/Hv, Dv]
    .../encoderblock/MultiHeadDotProductAttention_0/out/bias                  [Lv, Dv]
    .../encoderblock/MlpBlock_0/Dense_0/{kernel [Lv, Dv, Mv], bias [Lv, Mv]}, Dense_1 (Mv -> Dv)
    PaliGemma/img/Transformer/encoder_norm/{scale, bias}           [Dv]
    PaliGemma/img/head/{kernel [Dv, D], bias [D]}                  (PaliGemma's projector)
    action_in_proj/{kernel [A, De], bias}, action_out_proj/{kernel [De, A], bias [A]}
    π0:   state_proj [A, De], action_time_mlp_in [2 De, De], action_time_mlp_out [De, De]
    π0.5: time_mlp_in [De, De], time_mlp_out [De, De]                 (each {kernel, bias})

Layers are stacked along a leading depth axis (openpi scans them); ours are a list, so each is
unstacked. Einsum weights become our fused kernels: q [N, D, H] -> [D, N H], kv [2, K, D, H] ->
[D, 2 K H] (keys, then values), attn_vec [N, H, D] -> [N H, D], gating [2, D, F] -> [D, 2 F]
(gate, then up); SigLIP's query / key / value kernels -> one [Dv, 3 Dv] kernel. Three changes
keep the function openpi's in our conventions: the token table is multiplied by sqrt(D)
(openpi's embed() does it at lookup, ours does not); the velocity head is negated and the rows of
the first time layer are flipped (`layers.flip_time_rows`), because openpi integrates from
t = 1 (noise) to t = 0 with v = noise - actions and ours from t = 0 with v = actions - noise
(docs/design.md §2); action and state projections keep the first action_dim / state_dim of
openpi's 32 zero-padded dims (where openpi's LIBERO policies put LIBERO's 7 actions and 8 state
dims, in our order: libero_policy.py, examples/libero/main.py).

What stays at initialisation (openpi has no counterpart): the null prefix of condition dropout,
the object-state projection and slot embeddings, π0.5's state token projection (openpi's π0.5
writes the state into the prompt as text) and, in the train state, FreqFM's log-scales s[k, d].
What of openpi's is never read: the last layer's prefix queries, output projection, norm and
MLP, and the prefix's final norm (nothing reads the prefix after its last keys and values), the
image tower in state observation modes, and the padded action / state dims. `import_params`
returns this as an `ImportReport`.
"""
import collections
import dataclasses
import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, traverse_util

from freqfm_jax.model.action_expert import ActionExpert, ModelConfig
from freqfm_jax.model.layers import flip_time_rows
from freqfm_jax.model.vision import VisionConfig

OPENPI_ACTION_DIM = 32  # openpi's pi0 / pi05 pad actions and state to 32 dims
PALIGEMMA_VOCAB = 257_152
# PaliGemma's SigLIP So400m/14 at 224 x 224 (siglip.decode_variant("So400m/14")).
SIGLIP_SO400M = VisionConfig(image_size=224, patch=14, width=1152, depth=27, mlp_dim=4304,
                             num_heads=16)
PRESET_HINT = ("openpi's pi0 / pi05 checkpoints fit the `paper` preset (configs/libero.py:"
               "VARIANT,BACKBONE,paper) with PaliGemma's tokenizer (data.tokenizer_path=.../"
               "paligemma_tokenizer.model, 257152 pieces)")

_LLM, _IMG = "PaliGemma/llm", "PaliGemma/img"
_BLOCK = f"{_IMG}/Transformer/encoderblock"
_ATTN = f"{_BLOCK}/MultiHeadDotProductAttention_0"


# ------------------------------------------------------------------------------- openpi's tree
def tree_shapes(config: ModelConfig, *, vision: VisionConfig | None = None,
                action_dim: int = OPENPI_ACTION_DIM, dtype=np.float32) -> dict:
    """The openpi params tree whose shapes fit `config` exactly, as nested dicts of
    jax.ShapeDtypeStruct: openpi's Pi0 with Gemma (width, depth, mlp_dim, heads of config) and
    an action expert (expert_width, expert_mlp_dim), a vocabulary of config.vocab_size and a
    SigLIP tower of `vision` (default config.vision, else So400m/14). config.backbone "pi05"
    gives π0.5's tree. For a full-size π0, config is the `paper` preset with vocab 257152."""
    c = config
    vision = vision or c.vision or SIGLIP_SO400M
    n, k, h, depth = c.num_heads, c.num_kv_heads, c.head_dim, c.depth
    pi05 = c.backbone == "pi05"
    flat = {f"{_LLM}/embedder/input_embedding": (c.vocab_size, c.width)}
    for suffix, width, mlp in (("", c.width, c.mlp_dim), ("_1", c.expert_width,
                                                           c.expert_mlp_dim)):
        attn = f"{_LLM}/layers/attn"
        if k == n:
            flat[f"{attn}/qkv_einsum{suffix}/w"] = (depth, 3, n, width, h)
        else:
            flat[f"{attn}/q_einsum{suffix}/w"] = (depth, n, width, h)
            flat[f"{attn}/kv_einsum{suffix}/w"] = (depth, 2, k, width, h)
        flat[f"{attn}/attn_vec_einsum{suffix}/w"] = (depth, n, h, width)
        flat[f"{_LLM}/layers/mlp{suffix}/gating_einsum"] = (depth, 2, width, mlp)
        flat[f"{_LLM}/layers/mlp{suffix}/linear"] = (depth, mlp, width)
        adaptive = pi05 and suffix == "_1"
        for norm in ("layers/pre_attention_norm", "layers/pre_ffw_norm", "final_norm"):
            lead = (depth,) if norm.startswith("layers") else ()
            name = f"{_LLM}/{norm}{suffix}"
            if adaptive:
                flat[f"{name}/Dense_0/kernel"] = (*lead, width, 3 * width)
                flat[f"{name}/Dense_0/bias"] = (*lead, 3 * width)
            else:
                flat[f"{name}/scale"] = (*lead, width)
    v, vd, p = vision, vision.depth, vision.patch
    hd = v.width // v.num_heads
    flat[f"{_IMG}/embedding/kernel"] = (p, p, 3, v.width)
    flat[f"{_IMG}/embedding/bias"] = (v.width,)
    flat[f"{_IMG}/pos_embedding"] = (1, v.tokens, v.width)
    for ln in ("LayerNorm_0", "LayerNorm_1"):
        flat[f"{_BLOCK}/{ln}/scale"] = flat[f"{_BLOCK}/{ln}/bias"] = (vd, v.width)
    for proj in ("query", "key", "value"):
        flat[f"{_ATTN}/{proj}/kernel"] = (vd, v.width, v.num_heads, hd)
        flat[f"{_ATTN}/{proj}/bias"] = (vd, v.num_heads, hd)
    flat[f"{_ATTN}/out/kernel"] = (vd, v.num_heads, hd, v.width)
    flat[f"{_ATTN}/out/bias"] = (vd, v.width)
    flat[f"{_BLOCK}/MlpBlock_0/Dense_0/kernel"] = (vd, v.width, v.mlp_dim)
    flat[f"{_BLOCK}/MlpBlock_0/Dense_0/bias"] = (vd, v.mlp_dim)
    flat[f"{_BLOCK}/MlpBlock_0/Dense_1/kernel"] = (vd, v.mlp_dim, v.width)
    flat[f"{_BLOCK}/MlpBlock_0/Dense_1/bias"] = (vd, v.width)
    flat[f"{_IMG}/Transformer/encoder_norm/scale"] = (v.width,)
    flat[f"{_IMG}/Transformer/encoder_norm/bias"] = (v.width,)
    flat[f"{_IMG}/head/kernel"] = (v.width, c.width)
    flat[f"{_IMG}/head/bias"] = (c.width,)
    ew = c.expert_width
    linears = {"action_in_proj": (action_dim, ew), "action_out_proj": (ew, action_dim)}
    if pi05:
        linears.update(time_mlp_in=(ew, ew), time_mlp_out=(ew, ew))
    else:
        linears.update(state_proj=(action_dim, ew), action_time_mlp_in=(2 * ew, ew),
                       action_time_mlp_out=(ew, ew))
    for name, shape in linears.items():
        flat[f"{name}/kernel"] = shape
        flat[f"{name}/bias"] = shape[1:]
    return _unflatten({path: jax.ShapeDtypeStruct(shape, dtype) for path, shape in flat.items()})


def _unflatten(flat: dict) -> dict:
    return traverse_util.unflatten_dict(flat, sep="/")


def _flatten(tree) -> dict:
    """Nested dicts -> {"a/b/c": leaf}."""
    return traverse_util.flatten_dict(tree, sep="/")


# -------------------------------------------------------------------------------- the report
@dataclasses.dataclass
class ImportReport:
    """What an import did. imported: {our leaf: the openpi leaf (and transform) it came from};
    kept: our leaves left at initialisation; unused: openpi leaves, or parts of them, that
    nothing reads; backbone: the checkpoint's, "pi0" or "pi05"."""

    backbone: str
    imported: dict
    kept: list
    unused: list

    def summary(self) -> str:
        """A few lines for a log: layers collapsed to `*`, each group with its count."""
        def groups(paths):
            counts = collections.Counter(
                "PaliGemma/img/* (the image tower)" if p.startswith(_IMG + "/") else
                re.sub(r"/\d+(/|$)", r"/*\1", p) for p in paths)
            return ", ".join(f"{g} ({n})" if n > 1 else g for g, n in counts.items()) or "none"
        name = {"pi0": "π0", "pi05": "π0.5"}[self.backbone]
        return (f"imported {len(self.imported)} parameters from an openpi {name} checkpoint\n"
                f"kept at initialisation ({len(self.kept)}): {groups(self.kept)}; and FreqFM's "
                f"log-scales s[k, d] (zero)\n"
                f"unused openpi parameters ({len(self.unused)}): {groups(self.unused)}")


# ------------------------------------------------------------------------------ the mapping
class _Source:
    """Reads leaves of the openpi tree by path and remembers what was read, whole or in part."""

    def __init__(self, tree):
        self.flat = _flatten(tree)
        self.whole, self.parts = set(), collections.defaultdict(set)
        self.sliced = []  # the parts of leaves read in part, that nothing reads

    def head(self, path, n, axis=0):
        """The first n entries of a leaf along axis (its padded dims dropped)."""
        leaf = self.get(path)
        if leaf.shape[axis] > n:
            self.sliced.append(f"{path}[{':, ' * axis}{n}:]")
        return leaf[(slice(None),) * axis + (slice(0, n),)]

    def __contains__(self, path):
        return path in self.flat

    def get(self, path):
        if path not in self.flat:
            raise ValueError(f"openpi checkpoint: no parameter {path!r} (an openpi pi0 / pi05 "
                             f"params tree has it; is this a pi0 / pi05 checkpoint?)")
        self.whole.add(path)
        return self.flat[path]

    def layer(self, path, i):
        """Layer i of a stacked leaf [L, ...]."""
        leaf = self.get(path)
        self.whole.discard(path)
        self.parts[path].add(i)
        return leaf[i]

    def unused(self) -> list:
        out = []
        for path, leaf in self.flat.items():
            if path in self.whole:
                continue
            if path in self.parts:
                missing = sorted(set(range(leaf.shape[0])) - self.parts[path])
                out += [f"{path}[{i}]" for i in missing]
            else:
                out.append(path)
        return out + self.sliced


def _concat(parts, axis):
    xp = np if all(isinstance(p, np.ndarray) for p in parts) else jnp
    return xp.concatenate(parts, axis=axis)


def _float32(x):
    """No copy when already float32 (a π0 checkpoint is gigabytes)."""
    return x if x.dtype == np.float32 else x.astype(np.float32)


def _attention_kernels(src, suffix, i, c: ModelConfig, width, *, queries):
    """Layer i's q [D, N H] (None unless queries) and kv [D, 2 K H] kernels of one stream."""
    attn = f"{_LLM}/layers/attn"
    if f"{attn}/qkv_einsum{suffix}/w" in src:  # multi-head attention: [3, N, D, H]
        w = src.layer(f"{attn}/qkv_einsum{suffix}/w", i)
        q, kv = w[0], w[1:]
        if not queries:
            src.sliced.append(f"{attn}/qkv_einsum{suffix}/w[{i}, 0]")
    else:
        q = src.layer(f"{attn}/q_einsum{suffix}/w", i) if queries else None
        kv = src.layer(f"{attn}/kv_einsum{suffix}/w", i)
    kv = kv.transpose(2, 0, 1, 3).reshape(width, 2 * c.num_kv_heads * c.head_dim)
    if not queries:
        return None, kv
    return q.transpose(1, 0, 2).reshape(width, c.num_heads * c.head_dim), kv


def _norm(src, name, i, ours, adaptive):
    """Our norm `ours` (a path prefix) from openpi's `name` (layer i, or None: not stacked)."""
    def read(path):
        return src.get(path) if i is None else src.layer(path, i)
    if adaptive:
        return {f"{ours}/modulation/kernel": read(f"{name}/Dense_0/kernel"),
                f"{ours}/modulation/bias": read(f"{name}/Dense_0/bias")}
    return {f"{ours}/scale": read(f"{name}/scale")}


def _stream(src, c: ModelConfig, suffix, i, ours, width, mlp_dim, *, kv_only, adaptive):
    """Layer i of one Gemma stream ("" the prefix backbone, "_1" the action expert) -> ours."""
    q, kv = _attention_kernels(src, suffix, i, c, width, queries=not kv_only)
    out = {f"{ours}/kv_proj/kernel": kv}
    out.update(_norm(src, f"{_LLM}/layers/pre_attention_norm{suffix}", i, f"{ours}/attn_norm",
                     adaptive))
    if kv_only:
        return out
    out[f"{ours}/q_proj/kernel"] = q
    vec = src.layer(f"{_LLM}/layers/attn/attn_vec_einsum{suffix}/w", i)
    out[f"{ours}/out_proj/kernel"] = vec.reshape(c.num_heads * c.head_dim, width)
    out.update(_norm(src, f"{_LLM}/layers/pre_ffw_norm{suffix}", i, f"{ours}/mlp_norm",
                     adaptive))
    gating = src.layer(f"{_LLM}/layers/mlp{suffix}/gating_einsum", i)
    out[f"{ours}/mlp/gate_up/kernel"] = gating.transpose(1, 0, 2).reshape(width, 2 * mlp_dim)
    out[f"{ours}/mlp/down/kernel"] = src.layer(f"{_LLM}/layers/mlp{suffix}/linear", i)
    return out


def _vision(src, v: VisionConfig) -> dict:
    w = v.width
    out = {"vision/patch_embed/kernel": src.get(f"{_IMG}/embedding/kernel").reshape(
               v.patch * v.patch * 3, w),  # [P, P, 3, W]: the (row, column, channel) patch order
           "vision/patch_embed/bias": src.get(f"{_IMG}/embedding/bias"),
           "vision/pos_embed": src.get(f"{_IMG}/pos_embedding")[0]}
    for i in range(v.depth):
        ours = f"vision/blocks/{i}"
        for norm, ln in (("attn_norm", "LayerNorm_0"), ("mlp_norm", "LayerNorm_1")):
            for p in ("scale", "bias"):
                out[f"{ours}/{norm}/{p}"] = src.layer(f"{_BLOCK}/{ln}/{p}", i)
        out[f"{ours}/qkv/kernel"] = _concat(
            [src.layer(f"{_ATTN}/{p}/kernel", i).reshape(w, w) for p in ("query", "key", "value")],
            axis=1)
        out[f"{ours}/qkv/bias"] = _concat(
            [src.layer(f"{_ATTN}/{p}/bias", i).reshape(w) for p in ("query", "key", "value")],
            axis=0)
        out[f"{ours}/out/kernel"] = src.layer(f"{_ATTN}/out/kernel", i).reshape(w, w)
        out[f"{ours}/out/bias"] = src.layer(f"{_ATTN}/out/bias", i)
        for mine, dense in (("mlp_in", "Dense_0"), ("mlp_out", "Dense_1")):
            for p in ("kernel", "bias"):
                out[f"{ours}/{mine}/{p}"] = src.layer(f"{_BLOCK}/MlpBlock_0/{dense}/{p}", i)
    for p in ("scale", "bias"):
        out[f"vision/final_norm/{p}"] = src.get(f"{_IMG}/Transformer/encoder_norm/{p}")
    for p in ("kernel", "bias"):
        out[f"vision/projector/{p}"] = src.get(f"{_IMG}/head/{p}")
    return out


def _suffix(src, c: ModelConfig, pi05: bool) -> dict:
    ew = c.expert_width
    out = {"action_in_proj/kernel": src.head("action_in_proj/kernel", c.action_dim),
           "action_in_proj/bias": src.get("action_in_proj/bias"),
           # openpi's velocity points from the actions to the noise: ours is its negative.
           "action_out_proj/kernel": -src.head("action_out_proj/kernel", c.action_dim, axis=1),
           "action_out_proj/bias": -src.head("action_out_proj/bias", c.action_dim)}
    if pi05:
        out["time_mlp_in/kernel"] = flip_time_rows(src.get("time_mlp_in/kernel"))
        names = ("time_mlp_in/bias", "time_mlp_out/kernel", "time_mlp_out/bias")
    else:
        kernel = src.get("action_time_mlp_in/kernel")  # [2 De, De]: (action; time) rows
        out["action_time_mlp_in/kernel"] = _concat([kernel[:ew], flip_time_rows(kernel[ew:])], 0)
        out["state_token_proj/kernel"] = src.head("state_proj/kernel", c.state_dim)
        out["state_token_proj/bias"] = src.get("state_proj/bias")
        names = ("action_time_mlp_in/bias", "action_time_mlp_out/kernel",
                 "action_time_mlp_out/bias")
    out.update({name: src.get(name) for name in names})
    return out


def _checkpoint_backbone(src) -> str:
    if "time_mlp_in/kernel" in src:
        return "pi05"
    if "state_proj/kernel" in src:
        return "pi0"
    raise ValueError("openpi checkpoint: neither time_mlp_in (pi05) nor state_proj (pi0) at its "
                     "top level: not an openpi pi0 / pi05 params tree")


def _check_dims(src, c: ModelConfig) -> str:
    """Every shape the mapping relies on, against the config, in one ValueError naming each
    config field, its value and the checkpoint's. -> the checkpoint's backbone."""
    lora = [p for p in src.flat if "lora" in p.split("/")[-1]]
    if lora:
        raise ValueError(f"openpi checkpoint: LoRA parameters ({lora[0]}, {len(lora)} in all); "
                         "merge them into the base weights first (their scale alpha / rank is "
                         "not stored in the checkpoint)")
    backbone = _checkpoint_backbone(src)
    flat, problems = src.flat, []

    def dim(path, axis, field, ours):
        if path not in flat:
            raise ValueError(f"openpi checkpoint: no parameter {path!r}")
        theirs = flat[path].shape[axis]
        if theirs != ours:
            problems.append(f"{field} = {ours}, the checkpoint's {theirs} ({path} "
                            f"{list(flat[path].shape)})")

    if backbone != c.backbone:
        problems.append(f"model.backbone = {c.backbone}, the checkpoint is {backbone}'s")
    dim(f"{_LLM}/embedder/input_embedding", 0, "the tokenizer's vocabulary (data.tokenizer / "
        "data.tokenizer_path)", c.vocab_size)
    dim(f"{_LLM}/embedder/input_embedding", 1, "model.width", c.width)
    attn = f"{_LLM}/layers/attn"
    multi_head = f"{attn}/qkv_einsum/w" in flat
    for suffix, stream in (("", ""), ("_1", "expert_")):
        mlp_dim = getattr(c, f"{stream}mlp_dim")
        if multi_head:  # [L, 3, N, D, H]
            q = f"{attn}/qkv_einsum{suffix}/w"
            axes = {"depth": 0, "num_heads": 2, "num_kv_heads": 2, f"{stream}width": 3,
                    "head_dim": 4}
        else:  # q [L, N, D, H], kv [L, 2, K, D, H]
            q = f"{attn}/q_einsum{suffix}/w"
            axes = {"depth": 0, "num_heads": 1, f"{stream}width": 2, "head_dim": 3}
            dim(f"{attn}/kv_einsum{suffix}/w", 2, "model.num_kv_heads", c.num_kv_heads)
        for field, axis in axes.items():
            dim(q, axis, f"model.{field}", getattr(c, field))
        dim(f"{_LLM}/layers/mlp{suffix}/gating_einsum", 3, f"model.{stream}mlp_dim", mlp_dim)
    problems = list(dict.fromkeys(problems))  # both streams report a shared field once
    for name, axis, ours, what in (("action_in_proj/kernel", 0, c.action_dim, "action"),
                                   ("state_proj/kernel", 0, c.state_dim, "state")):
        if name in flat and flat[name].shape[axis] < ours:
            problems.append(f"the {what} has {ours} dims, more than the checkpoint's "
                            f"{flat[name].shape[axis]} ({name} {list(flat[name].shape)})")
    if c.pixels:
        v = c.vision
        dim(f"{_IMG}/embedding/kernel", 0, "model.vision_patch", v.patch)
        dim(f"{_IMG}/embedding/kernel", 3, "model.vision_width", v.width)
        dim(f"{_IMG}/pos_embedding", 1, "image tokens (model.image_size / vision_patch)²",
            v.tokens)
        dim(f"{_ATTN}/query/kernel", 0, "model.vision_depth", v.depth)
        dim(f"{_ATTN}/query/kernel", 2, "model.vision_heads", v.num_heads)
        dim(f"{_BLOCK}/MlpBlock_0/Dense_0/kernel", 2, "model.vision_mlp_dim", v.mlp_dim)
    if problems:
        raise ValueError("openpi checkpoint does not fit the model config: "
                         + "; ".join(problems) + f". {PRESET_HINT}")
    return backbone


def convert(openpi_params, config: ModelConfig):
    """openpi's params tree (nested dicts of arrays) -> ({our leaf path "a/0/b": float32
    array}, the checkpoint's backbone, the openpi leaves nothing reads). Array operations only
    (transpose, reshape, slices, concatenation): runs on numpy arrays (on the host) and under
    jax.eval_shape. Raises ValueError naming the config field for a checkpoint of other shapes.
    """
    src = _Source(openpi_params)
    backbone = _check_dims(src, config)
    c, pi05 = config, backbone == "pi05"
    embed = src.get(f"{_LLM}/embedder/input_embedding")
    # openpi's embed() scales the looked-up rows by sqrt(width); our lookup does not.
    out = {"token_embed/embedding": embed * np.float32(math.sqrt(c.width))}
    for i in range(c.depth):
        out.update(_stream(src, c, "", i, f"layers/{i}/prefix", c.width, c.mlp_dim,
                           kv_only=i == c.depth - 1, adaptive=False))
        out.update(_stream(src, c, "_1", i, f"layers/{i}/expert", c.expert_width,
                           c.expert_mlp_dim, kv_only=False, adaptive=pi05))
    out.update(_norm(src, f"{_LLM}/final_norm_1", None, "final_norm", pi05))
    out.update(_suffix(src, c, pi05))
    if c.pixels:
        out.update(_vision(src, c.vision))
    return {path: _float32(value) for path, value in out.items()}, backbone, src.unused()


def _merge(pure, converted) -> tuple[dict, list]:
    """Replaces the leaves of our pure state dict by the converted ones, checking every shape.
    -> (the new pure dict, our leaves left as they were)."""
    ours = traverse_util.flatten_dict(pure)  # {("layers", 0, ...): leaf}
    by_name = {"/".join(str(k) for k in path): path for path in ours}
    for name, value in converted.items():
        if name not in by_name:
            raise ValueError(f"openpi import: {_source(name)} maps to our {name}, which this "
                             f"model does not have. {PRESET_HINT}")
        have = ours[by_name[name]]
        if tuple(have.shape) != tuple(value.shape):
            raise ValueError(f"openpi import: our {name} is {list(have.shape)} but "
                             f"{_source(name)} gives {list(value.shape)}. {PRESET_HINT}")
        ours[by_name[name]] = value  # float32, as every parameter of ours
    kept = sorted(name for name in by_name if name not in converted)
    return traverse_util.unflatten_dict(ours), kept


_LAYER_SOURCES = {"q_proj/kernel": "attn/q_einsum{s}/w", "kv_proj/kernel": "attn/kv_einsum{s}/w",
                  "out_proj/kernel": "attn/attn_vec_einsum{s}/w",
                  "attn_norm": "pre_attention_norm{s}", "mlp_norm": "pre_ffw_norm{s}",
                  "mlp/gate_up/kernel": "mlp{s}/gating_einsum", "mlp/down/kernel": "mlp{s}/linear"}


def _source(name: str) -> str:
    """Our leaf "layers/3/expert/q_proj/kernel" -> the openpi leaf it comes from, for messages
    and the report ("PaliGemma/llm/layers/attn/q_einsum_1/w[3]")."""
    parts = name.split("/")
    if parts[0] == "layers":
        suffix, rest = {"prefix": "", "expert": "_1"}[parts[2]], "/".join(parts[3:])
        for ours, theirs in _LAYER_SOURCES.items():
            if rest.startswith(ours):
                return f"{_LLM}/layers/{theirs.format(s=suffix)}[{parts[1]}]"
    if parts[0] == "vision":
        return f"{_IMG} ({'/'.join(parts[1:])})"
    if name == "token_embed/embedding":
        return f"{_LLM}/embedder/input_embedding (x sqrt(width))"
    if parts[0] == "final_norm":
        return f"{_LLM}/final_norm_1"
    source = {"state_token_proj": "state_proj"}.get(parts[0], parts[0]) + "/" + parts[-1]
    if parts[0] == "action_out_proj":
        source += " (negated: openpi's velocity points from the actions to the noise)"
    elif name in ("time_mlp_in/kernel", "action_time_mlp_in/kernel"):
        source += " (time rows flipped from openpi's 1 - t)"
    return source


def import_params(openpi_params, model_state, config: ModelConfig):
    """openpi's params tree (nested dicts of arrays, as `restore` returns it) and our model's
    state (nnx.split(model)[1]) -> (the state with every mappable leaf replaced, ImportReport).
    ValueError, before anything is replaced, for a checkpoint that does not fit the config
    (naming the field, both values and the preset to use) or a leaf of another shape."""
    converted, backbone, unused = convert(openpi_params, config)
    pure, kept = _merge(nnx.to_pure_dict(model_state), converted)
    state = jax.tree.map(lambda x: x, model_state)  # a copy: the caller's state stays as it was
    nnx.replace_by_pure_dict(state, pure)
    report = ImportReport(backbone=backbone, imported={n: _source(n) for n in sorted(converted)},
                          kept=kept, unused=unused)
    return state, report


def check(openpi_shapes, config: ModelConfig) -> ImportReport:
    """`import_params` on shapes only (openpi leaves as jax.ShapeDtypeStruct, e.g. from
    `restore_shapes`; our model by nnx.eval_shape): every check, no array read or allocated.
    -> the ImportReport the import would give."""
    model = nnx.eval_shape(lambda: ActionExpert(config, rngs=nnx.Rngs(0)))
    _, abstract = nnx.split(model)
    found = {}

    def run(tree):
        converted, found["backbone"], found["unused"] = convert(tree, config)
        return converted

    converted = jax.eval_shape(run, openpi_shapes)
    _, kept = _merge(nnx.to_pure_dict(abstract), converted)
    return ImportReport(backbone=found["backbone"],
                        imported={n: _source(n) for n in sorted(converted)}, kept=kept,
                        unused=found["unused"])


# ------------------------------------------------------------------------- the checkpoint
def params_dir(path) -> str:
    """An openpi checkpoint dir (holding params/) or its params/ dir -> the params dir."""
    path = os.path.abspath(os.fspath(path))
    for d in (os.path.join(path, "params"), path):
        if os.path.isfile(os.path.join(d, "_METADATA")) or os.path.isfile(
                os.path.join(d, "_CHECKPOINT_METADATA")):
            return d
    raise ValueError(f"openpi checkpoint {path}: no Orbax checkpoint there or in its params/ "
                     "(openpi's released checkpoints are <name>/params, e.g. pi0_base/params)")


def _strip_value(tree):
    """openpi's restore_params: leaves saved from an nnx.State end in "value"; drop it."""
    flat = _flatten(tree)
    if flat and all(path.endswith("/value") for path in flat):
        flat = {path[:-len("/value")]: leaf for path, leaf in flat.items()}
    return _unflatten(flat)


def _metadata(ckptr, directory):
    meta = ckptr.metadata(directory)
    tree = meta.item_metadata.tree if hasattr(meta, "item_metadata") else meta
    if not isinstance(tree, dict) or "params" not in tree:
        raise ValueError(f"openpi checkpoint {directory}: no 'params' item at its top level "
                         "(openpi saves {'params': tree})")
    return tree


def restore_shapes(path) -> dict:
    """The openpi params tree's shapes and dtypes (jax.ShapeDtypeStruct leaves), read from the
    checkpoint's metadata: no array is read."""
    import orbax.checkpoint as ocp  # here: only checkpoint reading needs it
    directory = params_dir(path)
    with ocp.PyTreeCheckpointer() as ckptr:
        tree = _metadata(ckptr, directory)["params"]
    return _strip_value(jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype),
                                     tree))


def restore(path) -> dict:
    """openpi's params tree from `<checkpoint>/params` as nested dicts of numpy arrays on the
    host (as openpi's restore_params with restore_type=np.ndarray), "value" suffixes dropped."""
    import orbax.checkpoint as ocp
    directory = params_dir(path)
    with ocp.PyTreeCheckpointer() as ckptr:
        meta = _metadata(ckptr, directory)
        item = {"params": meta["params"]}
        args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
        params = ckptr.restore(directory, ocp.args.PyTreeRestore(item=item,
                                                                 restore_args=args))["params"]
    return _strip_value(params)
