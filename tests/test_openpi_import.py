"""The import of openpi's π0 / π0.5 parameters (model/openpi_import.py).

No openpi checkpoint can be downloaded here, so a random tree with openpi's names and stacked
layouts stands in at reduced sizes: every leaf must land, and the imported model must compute
what openpi's modules compute from the same tree. The references below are written from openpi's
code (gemma.py, siglip.py, pi0.py at commit 15a9616a), independently of our layers. The full-size
shapes are checked without allocating anything."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import nnx

from configs import libero
from freqfm_jax.model import ActionExpert, ModelConfig
from freqfm_jax.model import openpi_import
from freqfm_jax.model.layers import rope_table
from freqfm_jax.model.vision import VisionConfig

LLM, IMG = "PaliGemma/llm", "PaliGemma/img"


def tiny_config(backbone="pi0", num_kv_heads=1, observation="pixels", **overrides):
    fields = dict(backbone=backbone, depth=2, num_heads=4, num_kv_heads=num_kv_heads,
                  head_dim=8, width=32, mlp_dim=48, expert_width=16, expert_mlp_dim=24,
                  compute_dtype="float32", horizon=10, action_dim=7, state_dim=8, max_tokens=6,
                  vocab_size=50, max_objects=12, object_features=25, observation=observation,
                  image_size=16, vision_patch=8, vision_width=16, vision_depth=2,
                  vision_mlp_dim=24, vision_heads=2)
    return ModelConfig(**{**fields, **overrides})


def random_tree(config, seed=0, **kwargs):
    """openpi's params tree for `config`, filled with random numbers."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: (0.3 * rng.normal(size=s.shape)).astype(np.float32),
                        openpi_import.tree_shapes(config, **kwargs))


def leaf(tree, path):
    for part in path.split("/"):
        tree = tree[part]
    return np.asarray(tree, np.float64)


def leaf_shape(tree, path):
    for part in path.split("/"):
        tree = tree[part]
    return tuple(tree.shape)


def all_leaves(config):
    model = nnx.eval_shape(lambda: ActionExpert(config, rngs=nnx.Rngs(0)))
    flat = nnx.to_flat_state(nnx.split(model)[1])
    return {"/".join(str(k) for k in path) for path, _ in flat}


# ------------------------------------------------------------ openpi's functions, from its code
def rms_norm(x, tree, name, cond, i=None):
    """gemma.RMSNorm: plain (scale), or adaptive (Dense_0 of cond -> scale, shift, gate)."""
    take = (lambda p: leaf(tree, p)) if i is None else (lambda p: leaf(tree, p)[i])
    normed = x / np.sqrt(np.mean(x ** 2, -1, keepdims=True) + 1e-6)
    if cond is None:
        return normed * (1 + take(f"{name}/scale")), None
    mod = cond @ take(f"{name}/Dense_0/kernel") + take(f"{name}/Dense_0/bias")
    scale, shift, gate = np.split(mod[:, None], 3, axis=-1)
    return normed * (1 + scale) + shift, gate


def gemma_rope(x, positions):
    """gemma._apply_rope, max_wavelength 10_000: x [B, T, heads, H]."""
    h = x.shape[-1]
    radians = positions[..., None] / 10_000 ** (2.0 / h * np.arange(h // 2))
    sin, cos = np.sin(radians[..., None, :]), np.cos(radians[..., None, :])
    x1, x2 = np.split(x, 2, axis=-1)
    return np.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)


def gelu(x):  # flax's nn.gelu (tanh approximation)
    return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))


def swish(x):
    return x / (1 + np.exp(-x))


def posemb_sincos(t, width):  # pi0.posemb_sincos, min period 4e-3, max 4.0
    fraction = np.linspace(0.0, 1.0, width // 2)
    period = 4e-3 * (4.0 / 4e-3) ** fraction
    angles = t[:, None] * (2 * np.pi / period)[None]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=-1)


def qkv(tree, suffix, i, h):
    """gemma.Attention's q [B, T, N, H], k, v [B, T, K, H] before RoPE."""
    attn = f"{LLM}/layers/attn"
    if f"qkv_einsum{suffix}" in tree["PaliGemma"]["llm"]["layers"]["attn"]:
        w = leaf(tree, f"{attn}/qkv_einsum{suffix}/w")[i]
        return tuple(np.einsum("btd,kdh->btkh", h, w[j]) for j in range(3))
    q = np.einsum("btd,ndh->btnh", h, leaf(tree, f"{attn}/q_einsum{suffix}/w")[i])
    k, v = np.einsum("bsd,ckdh->cbskh", h, leaf(tree, f"{attn}/kv_einsum{suffix}/w")[i])
    return q, k, v


def siglip(tree, images, config):
    """siglip._Module (pool_type "none") with its head: uint8 [B, S, S, 3] -> [B, N, D]."""
    v = config.vision
    x = images.astype(np.float64) / 127.5 - 1.0
    x = jax.lax.conv_general_dilated(
        jnp.asarray(x, jnp.float32), jnp.asarray(leaf(tree, f"{IMG}/embedding/kernel"),
                                                  jnp.float32),
        (v.patch, v.patch), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    x = np.asarray(x, np.float64) + leaf(tree, f"{IMG}/embedding/bias")
    x = x.reshape(x.shape[0], -1, v.width) + leaf(tree, f"{IMG}/pos_embedding")

    def layer_norm(y, name, i=None):
        take = (lambda p: leaf(tree, p)) if i is None else (lambda p: leaf(tree, p)[i])
        mean, var = y.mean(-1, keepdims=True), y.var(-1, keepdims=True)
        return (y - mean) / np.sqrt(var + 1e-6) * take(f"{name}/scale") + take(f"{name}/bias")

    block = f"{IMG}/Transformer/encoderblock"
    attn = f"{block}/MultiHeadDotProductAttention_0"
    for i in range(v.depth):
        y = layer_norm(x, f"{block}/LayerNorm_0", i)
        q, k, val = (np.einsum("btd,dnh->btnh", y, leaf(tree, f"{attn}/{p}/kernel")[i])
                     + leaf(tree, f"{attn}/{p}/bias")[i] for p in ("query", "key", "value"))
        logits = np.einsum("btnh,bsnh->bnts", q, k) / math.sqrt(q.shape[-1])
        probs = np.exp(logits - logits.max(-1, keepdims=True))
        probs /= probs.sum(-1, keepdims=True)
        out = np.einsum("bnts,bsnh->btnh", probs, val)
        x = x + np.einsum("btnh,nhd->btd", out, leaf(tree, f"{attn}/out/kernel")[i]) + leaf(
            tree, f"{attn}/out/bias")[i]
        y = layer_norm(x, f"{block}/LayerNorm_1", i)
        mlp = f"{block}/MlpBlock_0"
        y = gelu(y @ leaf(tree, f"{mlp}/Dense_0/kernel")[i] + leaf(tree, f"{mlp}/Dense_0/bias")[i])
        x = x + y @ leaf(tree, f"{mlp}/Dense_1/kernel")[i] + leaf(tree, f"{mlp}/Dense_1/bias")[i]
    x = layer_norm(x, f"{IMG}/Transformer/encoder_norm")
    return x @ leaf(tree, f"{IMG}/head/kernel") + leaf(tree, f"{IMG}/head/bias")


def pad(x, n=openpi_import.OPENPI_ACTION_DIM):  # openpi's zero padding of actions and state
    return np.concatenate([x, np.zeros(x.shape[:-1] + (n - x.shape[-1],))], axis=-1)


def close(ours, theirs):
    np.testing.assert_allclose(np.asarray(ours, np.float64), theirs, rtol=2e-4, atol=2e-4)


# ----------------------------------------------------------------------------------- tests
def abstract_state(config):
    """(graphdef, our model's state of zeros): built without drawing any random weights."""
    graphdef, state = nnx.split(nnx.eval_shape(lambda: ActionExpert(config, rngs=nnx.Rngs(0))))
    return graphdef, jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), state)


def model_outputs(graphdef, state, inputs):
    """What our imported model computes on `inputs` (one jitted program): the token embedding,
    each stream's project / finish per layer, the suffix embedding, the velocity head, the
    image tower."""
    model = nnx.merge(graphdef, state)
    c = model.config
    out = {"embed": model.token_embed(inputs["ids"]), "layers": []}
    rope = rope_table(inputs["positions"], c.head_dim)
    for layer, layer_in in zip(model.layers, inputs["layers"]):
        per_stream = {}
        for name, given in layer_in.items():
            stream = getattr(layer, name)
            q, k, v, gate = stream.project(given["x"], rope, given["cond"])
            got = {"q": q, "k": k, "v": v, "gate": gate}
            if not stream.kv_only:
                got["finish"] = stream.finish(given["x"], given["heads"], gate, given["cond"])
            per_stream[name] = got
        out["layers"].append(per_stream)
    out["suffix"], cond = model.embed_suffix(inputs["state"], inputs["z"], inputs["t"])
    out["cond"] = cond
    out["velocity"] = model._decode(inputs["suffix"], cond)
    out["vision"] = model.vision(inputs["images"])
    return out


@pytest.mark.parametrize("backbone,num_kv_heads,observation", [
    ("pi0", 1, "pixels"),  # multi-query (q_einsum + kv_einsum), as Gemma 2B
    ("pi05", 4, "pixels+state"),  # multi-head (qkv_einsum), adaRMS time conditioning
])
def test_every_leaf_lands_and_computes_what_openpi_computes(backbone, num_kv_heads,
                                                            observation):
    c = tiny_config(backbone, num_kv_heads, observation)
    pi05 = backbone == "pi05"
    tree = random_tree(c)
    graphdef, init_state = abstract_state(c)
    state, report = openpi_import.import_params(tree, init_state, c)

    # The report: every leaf of ours imported or kept, and what of openpi's is left.
    kept = {"null_prefix"} | ({"object_in_proj/bias", "object_in_proj/kernel",
                                "object_slot_embed"} if c.objects else set()) | (
        {"state_token_proj/bias", "state_token_proj/kernel"} if pi05 else set())
    assert set(report.kept) == kept and report.backbone == backbone
    assert set(report.imported) | kept == all_leaves(c)
    last = f"[{c.depth - 1}]"
    lone_q = ([f"{LLM}/layers/attn/qkv_einsum/w[{c.depth - 1}, 0]"] if num_kv_heads == c.num_heads
              else [f"{LLM}/layers/attn/q_einsum/w{last}"])
    assert sorted(report.unused) == sorted(
        [f"{LLM}/final_norm/scale", f"{LLM}/layers/attn/attn_vec_einsum/w{last}",
         f"{LLM}/layers/mlp/gating_einsum{last}", f"{LLM}/layers/mlp/linear{last}",
         f"{LLM}/layers/pre_ffw_norm/scale{last}", *lone_q,
         "action_in_proj/kernel[7:]", "action_out_proj/kernel[:, 7:]", "action_out_proj/bias[7:]"]
        + ([] if pi05 else ["state_proj/kernel[8:]"]))
    assert "π0" in report.summary() and "null_prefix" in report.summary()
    # The caller's state is left as it was.
    assert all(not np.any(x) for x in jax.tree.leaves(nnx.to_pure_dict(init_state)))

    rng = np.random.default_rng(1)
    b, t = 2, 3
    f32 = lambda x: None if x is None else np.asarray(x, np.float32)  # noqa: E731
    inputs = {"ids": np.array([[3, 7, 49]]),
              "positions": np.arange(t)[None].repeat(b, 0) + np.array([[0], [5]]),
              "layers": [], "state": f32(rng.normal(size=(b, c.state_dim))),
              "z": f32(rng.normal(size=(b, c.horizon, c.action_dim))),
              "t": np.array([0.1, 0.85], np.float32),
              "suffix": f32(rng.normal(size=(b, c.suffix_length, c.expert_width))),
              "images": rng.integers(0, 256, size=(b, 2, c.image_size, c.image_size, 3),
                                     dtype=np.uint8)}
    for _ in range(c.depth):
        inputs["layers"].append({name: {
            "x": f32(rng.normal(size=(b, t, width))),
            "cond": f32(rng.normal(size=(b, width))) if pi05 and name == "expert" else None,
            "heads": f32(rng.normal(size=(b, t, c.num_heads * c.head_dim)))}
            for name, width in (("prefix", c.width), ("expert", c.expert_width))})
    ours = jax.jit(model_outputs, static_argnums=0)(graphdef, state, inputs)

    # Token embedding: openpi's embed() scales by sqrt(width).
    close(ours["embed"], leaf(tree, f"{LLM}/embedder/input_embedding")[inputs["ids"]]
          * math.sqrt(c.width))
    # Every layer of both streams: norms, Q / K / V with RoPE, output projection, GeGLU MLP.
    positions = inputs["positions"]
    for i, (got_layer, layer_in) in enumerate(zip(ours["layers"], inputs["layers"])):
        for name, suffix in (("prefix", ""), ("expert", "_1")):
            got, given = got_layer[name], layer_in[name]
            x, cond = np.asarray(given["x"], np.float64), given["cond"]
            h, gate_ref = rms_norm(x, tree, f"{LLM}/layers/pre_attention_norm{suffix}", cond, i)
            q_ref, k_ref, v_ref = qkv(tree, suffix, i, h)
            close(got["k"], gemma_rope(k_ref, positions))
            close(got["v"], v_ref)
            if "finish" not in got:  # the last layer's prefix: keys and values only
                assert name == "prefix" and i == c.depth - 1 and got["q"] is None
                continue
            close(got["q"], gemma_rope(q_ref, positions))
            if gate_ref is not None:
                close(got["gate"], gate_ref)
            heads = np.asarray(given["heads"], np.float64).reshape(b, t, c.num_heads, -1)
            y = np.einsum("btnh,nhd->btd", heads,
                          leaf(tree, f"{LLM}/layers/attn/attn_vec_einsum{suffix}/w")[i])
            x1 = x + (y if gate_ref is None else y * gate_ref)
            h, gate2 = rms_norm(x1, tree, f"{LLM}/layers/pre_ffw_norm{suffix}", cond, i)
            gating = leaf(tree, f"{LLM}/layers/mlp{suffix}/gating_einsum")[i]
            y = (gelu(h @ gating[0]) * (h @ gating[1])) @ leaf(
                tree, f"{LLM}/layers/mlp{suffix}/linear")[i]
            close(got["finish"], x1 + (y if gate2 is None else y * gate2))

    # The suffix: openpi's time is 1 - ours and its velocity the negative of ours.
    dense = lambda x, name: x @ leaf(tree, f"{name}/kernel") + leaf(tree, f"{name}/bias")  # noqa
    actions = dense(pad(inputs["z"]), "action_in_proj")
    openpi_time = posemb_sincos(1.0 - inputs["t"].astype(np.float64), c.expert_width)
    if pi05:
        close(ours["suffix"], actions)
        cond_ref = swish(dense(swish(dense(openpi_time, "time_mlp_in")), "time_mlp_out"))
        close(ours["cond"], cond_ref)
    else:
        fused = np.concatenate([actions, openpi_time[:, None].repeat(c.horizon, 1)], -1)
        fused = dense(swish(dense(fused, "action_time_mlp_in")), "action_time_mlp_out")
        state_token = dense(pad(inputs["state"]), "state_proj")[:, None]
        close(ours["suffix"], np.concatenate([state_token, fused], 1))
        cond_ref = None
    normed, _ = rms_norm(np.asarray(inputs["suffix"][:, -c.horizon:], np.float64), tree,
                         f"{LLM}/final_norm_1", cond_ref)
    close(ours["velocity"], -dense(normed, "action_out_proj")[..., :c.action_dim])
    # The image tower: SigLIP with PaliGemma's projector, per camera.
    close(ours["vision"], np.concatenate([siglip(tree, inputs["images"][:, cam], c)
                                          for cam in range(2)], axis=1))


def test_full_size_pi0_and_pi05_land_on_the_paper_preset():
    # The `paper` preset is pi0's: openpi's shapes (gemma.get_config("gemma_2b" / "gemma_300m"),
    # siglip "So400m/14" at 224, PALIGEMMA_VOCAB_SIZE) land leaf for leaf, on shapes only.
    cfg = libero.get_config("freqfm,pi0,paper")
    cfg.model.observation = "pixels"
    c = ModelConfig.from_config(cfg, openpi_import.PALIGEMMA_VOCAB)
    shapes = openpi_import.tree_shapes(c)
    expected = {  # written from openpi's model code
        f"{LLM}/embedder/input_embedding": (257_152, 2048),
        f"{LLM}/layers/attn/q_einsum/w": (18, 8, 2048, 256),
        f"{LLM}/layers/attn/kv_einsum/w": (18, 2, 1, 2048, 256),
        f"{LLM}/layers/attn/attn_vec_einsum/w": (18, 8, 256, 2048),
        f"{LLM}/layers/mlp/gating_einsum": (18, 2, 2048, 16_384),
        f"{LLM}/layers/mlp/linear": (18, 16_384, 2048),
        f"{LLM}/layers/attn/q_einsum_1/w": (18, 8, 1024, 256),
        f"{LLM}/layers/mlp_1/gating_einsum": (18, 2, 1024, 4096),
        f"{LLM}/layers/pre_attention_norm_1/scale": (18, 1024),
        f"{IMG}/embedding/kernel": (14, 14, 3, 1152),
        f"{IMG}/pos_embedding": (1, 256, 1152),
        f"{IMG}/Transformer/encoderblock/MultiHeadDotProductAttention_0/query/kernel":
            (27, 1152, 16, 72),
        f"{IMG}/Transformer/encoderblock/MlpBlock_0/Dense_0/kernel": (27, 1152, 4304),
        f"{IMG}/head/kernel": (1152, 2048),
        "action_in_proj/kernel": (32, 1024), "state_proj/kernel": (32, 1024),
        "action_time_mlp_in/kernel": (2048, 1024), "action_out_proj/kernel": (1024, 32),
    }
    for path, shape in expected.items():
        assert leaf_shape(shapes, path) == shape, path
    report = openpi_import.check(shapes, c)
    assert report.kept == ["null_prefix"] and report.backbone == "pi0"  # all else imported
    # the token table, 18 expert and 17 prefix layers of 7 leaves, the last prefix layer's
    # kv_proj and norm, the final norm, 5 linears of the suffix, the tower's 331
    assert len(report.imported) == 1 + 18 * 7 + 17 * 7 + 2 + 1 + 5 * 2 + (5 + 27 * 12 + 2)
    assert len(report.unused) == 10  # the last prefix layer's 5, final_norm, 4 padded slices
    # pi05, state observations: adaRMS norms; the tower is unused.
    cfg = libero.get_config("freqfm,pi05,paper")
    c = ModelConfig.from_config(cfg, openpi_import.PALIGEMMA_VOCAB)
    shapes = openpi_import.tree_shapes(c)
    assert leaf_shape(shapes, f"{LLM}/layers/pre_ffw_norm_1/Dense_0/kernel") == (18, 1024, 3072)
    assert leaf_shape(shapes, "time_mlp_in/kernel") == (1024, 1024)
    report = openpi_import.check(shapes, c)
    assert report.backbone == "pi05" and set(report.kept) == {
        "null_prefix", "object_in_proj/bias", "object_in_proj/kernel", "object_slot_embed",
        "state_token_proj/bias", "state_token_proj/kernel"}
    assert sum(p.startswith(IMG) for p in report.unused) == 23


def test_a_checkpoint_that_does_not_fit_names_the_field_and_the_preset():
    c = tiny_config()
    tree = random_tree(c)
    state = abstract_state(c)[1]

    def fails(config, tree, match):
        with pytest.raises(ValueError, match=match):
            openpi_import.import_params(tree, state, config)

    wide = tiny_config(width=40)
    fails(wide, tree, r"model\.width = 40, the checkpoint's 32 \(PaliGemma/llm/embedder/"
                      r"input_embedding \[50, 32\]\).*`paper` preset")
    with pytest.raises(ValueError, match=r"model\.width = 40"):  # from the shapes alone
        openpi_import.check(openpi_import.tree_shapes(c), wide)
    fails(tiny_config(vocab_size=60), tree, r"vocabulary \(data\.tokenizer / data\.tokenizer_"
                                            r"path\) = 60, the checkpoint's 50")
    fails(tiny_config("pi05"), tree, r"model\.backbone = pi05, the checkpoint is pi0's")
    fails(tiny_config(num_kv_heads=2), tree, r"model\.num_kv_heads = 2, the checkpoint's 1")
    fails(tiny_config(vision_depth=3), tree, r"model\.vision_depth = 3, the checkpoint's 2")
    # A leaf of another shape than the rest of the checkpoint: named, with both shapes.
    bad = random_tree(c)
    bad["action_time_mlp_out"]["kernel"] = np.zeros((16, 17), np.float32)
    fails(c, bad, r"our action_time_mlp_out/kernel is \[16, 16\] but action_time_mlp_out/"
                  r"kernel gives \[16, 17\]")
    del bad["action_out_proj"]
    fails(c, bad, r"no parameter 'action_out_proj/kernel'")
    lora = random_tree(c)
    lora["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]["lora_a"] = np.zeros((2, 4, 32, 1))
    fails(c, lora, "LoRA parameters")


def test_an_orbax_checkpoint_in_openpi_layout_round_trips(tmp_path):
    # openpi's checkpoints: <name>/params, a PyTree checkpoint of {"params": tree}; leaves saved
    # from an nnx.State end in "value"; released weights may be bfloat16.
    c = tiny_config(observation="state")
    tree = random_tree(c, vision=VisionConfig(image_size=16, patch=8, width=16, depth=1,
                                              mlp_dim=24, num_heads=2))
    stored = jax.tree.map(lambda x: {"value": x.astype(jnp.bfloat16)}, tree)
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(tmp_path / "pi0_tiny" / "params", {"params": stored})
    for path in (tmp_path / "pi0_tiny", tmp_path / "pi0_tiny" / "params"):
        shapes = openpi_import.restore_shapes(path)
        assert jax.tree.map(lambda s: (s.shape, s.dtype), shapes) == jax.tree.map(
            lambda x: (x.shape, jnp.bfloat16), tree)
    restored = openpi_import.restore(tmp_path / "pi0_tiny")
    assert jax.tree.structure(restored) == jax.tree.structure(tree)
    jax.tree.map(lambda r, x: np.testing.assert_array_equal(r, x.astype(jnp.bfloat16)),
                 restored, tree)
    imported, report = openpi_import.import_params(restored, abstract_state(c)[1], c)
    assert report.kept == ["null_prefix", "object_in_proj/bias", "object_in_proj/kernel",
                           "object_slot_embed"]
    np.testing.assert_array_equal(
        imported["layers"][0]["prefix"]["mlp"]["down"]["kernel"][...],
        np.asarray(restored["PaliGemma"]["llm"]["layers"]["mlp"]["linear"][0], np.float32))
    assert imported["action_in_proj"]["kernel"][...].dtype == np.float32
    with pytest.raises(ValueError, match="no Orbax checkpoint"):
        openpi_import.params_dir(tmp_path)
