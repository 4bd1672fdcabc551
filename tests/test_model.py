"""ActionExpert: cache == full pass, masking, null prefix, precision, GQA, remat, FLOPs."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs import libero
from freqfm_jax import config as config_lib
from freqfm_jax import embodiment
from freqfm_jax import observation as observation_lib
from freqfm_jax.model import (ActionExpert, ModelConfig, PrefixCache, doubled_cache,
                              flops_per_sample, make_velocity_fn, prefix_flops_per_sample,
                              velocity_flops_per_sample)

B = 3
TINY = dict(depth=2, num_heads=2, head_dim=8, width=32, mlp_dim=64, expert_width=16,
            expert_mlp_dim=32, horizon=4, action_dim=embodiment.ACTION_DIM,
            state_dim=embodiment.STATE_DIM, max_tokens=6, vocab_size=20, max_objects=3,
            object_features=embodiment.OBJECT_FEATURES)


def tiny_config(backbone, compute_dtype="float32", **overrides):
    return ModelConfig(backbone=backbone, compute_dtype=compute_dtype, **{**TINY, **overrides})


def build(cfg, seed=1):
    """An ActionExpert with random parameters everywhere, built without eager JAX work (fast on
    CPU). Random, not the init: the init zeroes norms / adaRMS gates, which would make several
    identities hold trivially."""
    model = nnx.eval_shape(lambda: ActionExpert(cfg, rngs=nnx.Rngs(0)))
    state = nnx.state(model, nnx.Param)
    leaves, treedef = jax.tree.flatten(state)
    rng = np.random.default_rng(seed)
    new = [jnp.asarray(rng.normal(size=x.shape) * (x.shape[0] ** -0.5 if x.ndim == 2 else 0.3),
                       jnp.float32) for x in leaves]
    nnx.update(model, jax.tree.unflatten(treedef, new))
    return model


def make_obs(cfg, seed=0):
    rng = np.random.default_rng(seed)
    lengths = np.array([cfg.max_tokens, 3, 1])[:B]
    token_mask = np.arange(cfg.max_tokens)[None] < lengths[:, None]
    tokens = np.where(token_mask, rng.integers(2, cfg.vocab_size, (B, cfg.max_tokens)), 0)
    objects = rng.normal(size=(B, cfg.max_objects, cfg.object_features)).astype(np.float32)
    # all present / alternating / none present
    present = np.stack([np.ones(cfg.max_objects), np.arange(cfg.max_objects) % 2 == 0,
                        np.zeros(cfg.max_objects)])[:B]
    objects[..., embodiment.OBJECT_PRESENT_COLUMN] = present
    return observation_lib.Observation(
        tokens=jnp.asarray(tokens, jnp.int32), token_mask=jnp.asarray(token_mask),
        state=jnp.asarray(rng.normal(size=(B, cfg.state_dim)), jnp.float32),
        object_state=jnp.asarray(objects))


def make_suffix(cfg, seed=0):
    kz, kt = jax.random.split(jax.random.key(100 + seed))
    return (jax.random.normal(kz, (B, cfg.horizon, cfg.action_dim)),
            jax.random.uniform(kt, (B,)))


@nnx.jit
def full_pass(model, obs, z, t, drop):
    return model(obs, z, t, drop)


@nnx.jit
def cached_pass(model, obs, z, t, drop):
    return model.velocity(model.prefix_cache(obs, drop), obs.state, z, t)


prefix_cache = nnx.jit(lambda model, obs, drop: model.prefix_cache(obs, drop))
null_prefix_cache = nnx.jit(lambda model: model.null_prefix_cache(B))


@pytest.fixture(scope="module", params=["pi0", "pi05", "pi0-mqa"])
def model(request):
    backbone, _, kind = request.param.partition("-")
    # -mqa: one KV head for the TINY config's two query heads (multi-query, as the paper preset).
    return build(tiny_config(backbone, num_kv_heads=1 if kind == "mqa" else 0))


def test_cached_velocity_equals_full_pass(model):
    obs = make_obs(model.config)
    drop = jnp.array([False, True, False])
    for seed in range(2):  # one cache, different suffixes: the prefix never sees z_t or t
        z, t = make_suffix(model.config, seed)
        np.testing.assert_allclose(cached_pass(model, obs, z, t, drop),
                                   full_pass(model, obs, z, t, drop), atol=2e-5, rtol=2e-5)


def test_cache_is_suffix_independent_and_velocity_depends_on_suffix(model):
    obs = make_obs(model.config)
    drop = jnp.zeros((B,), bool)
    cache = prefix_cache(model, obs, drop)
    assert isinstance(cache, PrefixCache)
    c = model.config
    assert cache.k.shape == (B, c.depth, c.prefix_length, c.num_kv_heads, c.head_dim)
    (z1, t1), (z2, t2) = make_suffix(c, 0), make_suffix(c, 1)
    v = nnx.jit(lambda m, cache, o, z, t: m.velocity(cache, o.state, z, t))
    v11, v21 = v(model, cache, obs, z1, t1), v(model, cache, obs, z2, t1)
    v12 = v(model, cache, obs, z1, t2)
    assert float(jnp.abs(v11 - v21).max()) > 1e-3  # depends on z_t
    assert float(jnp.abs(v11 - v12).max()) > 1e-3  # depends on t
    # The full pass over [prefix; suffix] agrees with the suffix-free cache for both suffixes.
    np.testing.assert_allclose(full_pass(model, obs, z2, t1, drop), v21, atol=2e-5, rtol=2e-5)


def test_padded_tokens_and_absent_objects_do_not_change_output(model):
    c = model.config
    obs = make_obs(c)
    z, t = make_suffix(c)
    drop = jnp.zeros((B,), bool)
    ref = full_pass(model, obs, z, t, drop)
    absent = ~embodiment.object_mask(obs.object_state)
    garbage = jnp.full_like(obs.object_state, jnp.nan)
    garbage = garbage.at[..., embodiment.OBJECT_PRESENT_COLUMN].set(0.0)
    noisy = obs._replace(tokens=jnp.where(obs.token_mask, obs.tokens, c.vocab_size - 1),
                         object_state=jnp.where(absent[..., None], garbage, obs.object_state))
    out = full_pass(model, noisy, z, t, drop)
    assert bool(jnp.all(jnp.isfinite(out)))
    np.testing.assert_allclose(out, ref, atol=1e-6, rtol=1e-6)
    # Sanity: a real token does matter.
    changed = obs._replace(tokens=obs.tokens.at[:, 0].set((obs.tokens[:, 0] + 1) % c.vocab_size))
    assert float(jnp.abs(full_pass(model, changed, z, t, drop) - ref)[0].max()) > 1e-4


def test_dropped_condition_ignores_observation_prefix(model):
    c = model.config
    obs_a, obs_b = make_obs(c, 0), make_obs(c, 1)
    obs_b = obs_b._replace(state=obs_a.state)  # pi0's suffix state token is never dropped
    z, t = make_suffix(c)
    on, off = jnp.ones((B,), bool), jnp.zeros((B,), bool)
    np.testing.assert_allclose(full_pass(model, obs_a, z, t, on), full_pass(model, obs_b, z, t, on),
                               atol=1e-6, rtol=1e-6)
    diff = jnp.abs(full_pass(model, obs_a, z, t, off) - full_pass(model, obs_b, z, t, off)).max()
    assert float(diff) > 1e-3
    # The broadcast null-prefix cache is the cache of drop_mask=True.
    null = null_prefix_cache(model)
    dropped = prefix_cache(model, obs_a, on)
    for a, b in zip(jax.tree.leaves(null), jax.tree.leaves(dropped)):
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=1e-6)


def test_guided_velocity_fn_is_cond_and_uncond_in_one_pass(model):
    c = model.config
    obs = make_obs(c)
    z, t = make_suffix(c)

    @nnx.jit
    def guided(m, obs, z, t):
        velocity_fn = make_velocity_fn(m, obs, guided=True)
        return velocity_fn(jnp.concatenate([z, z]), jnp.concatenate([t, t]))

    both = guided(model, obs, z, t)
    assert both.shape == (2 * B, c.horizon, c.action_dim)
    cond = full_pass(model, obs, z, t, jnp.zeros((B,), bool))
    uncond = full_pass(model, obs, z, t, jnp.ones((B,), bool))
    np.testing.assert_allclose(both[:B], cond, atol=2e-5, rtol=2e-5)
    np.testing.assert_allclose(both[B:], uncond, atol=2e-5, rtol=2e-5)
    assert nnx.eval_shape(doubled_cache, model, obs).k.shape[0] == 2 * B


def test_velocity_fn_runs_inside_a_jitted_scan_of_merged_state():
    """The sampler's usage: split once, merge inside jit, Euler steps under lax.scan."""
    model = build(tiny_config("pi05"))
    c = model.config
    obs = make_obs(c)
    graphdef, params = nnx.split(model)
    num_steps = 3

    @jax.jit
    def euler(params, obs, z0):
        velocity_fn = make_velocity_fn(nnx.merge(graphdef, params), obs, guided=False)

        def step(z, i):
            t = jnp.full((z.shape[0],), i / num_steps)
            return z + velocity_fn(z, t) / num_steps, None

        return jax.lax.scan(step, z0, jnp.arange(num_steps))[0]

    z0, _ = make_suffix(c)
    z = z0
    for i in range(num_steps):  # the same integration, eagerly, against the full pass
        t = jnp.full((B,), i / num_steps)
        z = z + full_pass(model, obs, z, t, jnp.zeros((B,), bool)) / num_steps
    np.testing.assert_allclose(euler(params, obs, z0), z, atol=1e-4, rtol=1e-4)


def _param_paths(model):
    return {"/".join(map(str, path)) for path, _ in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def test_backbones_differ_in_parameter_structure():
    pi0 = _param_paths(build(tiny_config("pi0")))
    pi05 = _param_paths(build(tiny_config("pi05")))
    assert "action_time_mlp_in/kernel" in pi0 and "action_time_mlp_in/kernel" not in pi05
    assert "time_mlp_in/kernel" in pi05 and "time_mlp_in/kernel" not in pi0
    assert "layers/0/expert/attn_norm/modulation/kernel" in pi05
    assert "layers/0/expert/attn_norm/scale" in pi0
    # The last layer's prefix stream only supplies K, V.
    assert "layers/1/prefix/kv_proj/kernel" in pi0 and "layers/1/prefix/q_proj/kernel" not in pi0
    lp = tiny_config("pi0").prefix_length
    assert lp == TINY["max_tokens"] + TINY["max_objects"]
    assert tiny_config("pi05").prefix_length == lp + 1


def test_bfloat16_compute_float32_params_and_output():
    cfg = tiny_config("pi05", compute_dtype="bfloat16")
    model = build(cfg)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    obs = make_obs(cfg)
    z, t = make_suffix(cfg)
    drop = jnp.zeros((B,), bool)
    v = full_pass(model, obs, z, t, drop)
    assert v.dtype == jnp.float32
    assert nnx.eval_shape(lambda: model.prefix_cache(obs, drop)).k.dtype == jnp.bfloat16
    # Same parameters in float32 compute: bf16 is a rounding of it, not a different function.
    model32 = build(dataclasses.replace(cfg, compute_dtype="float32"))  # same seed: same params
    v32 = full_pass(model32, obs, z, t, drop)
    assert float(jnp.abs(v - v32).max()) < 0.1 * float(jnp.abs(v32).max())


def _repeat_kv_heads(gqa_model, mha_model):
    """Copies gqa_model's parameters into mha_model, each K / V head repeated for the query heads
    that read it (head h reads KV head h // (H / G)): the same function as multi-head attention."""
    c = gqa_model.config
    repeats = c.num_heads // c.num_kv_heads

    def widen(path, x):
        if path[-2:] != ("kv_proj", "kernel"):
            return x
        k, v = jnp.split(x.reshape(x.shape[0], 2 * c.num_kv_heads, c.head_dim), 2, axis=1)
        k, v = (jnp.repeat(y, repeats, axis=1) for y in (k, v))
        return jnp.concatenate([k, v], axis=1).reshape(x.shape[0], -1)

    flat = nnx.to_flat_state(nnx.state(gqa_model, nnx.Param))
    state = nnx.from_flat_state([(path, v.replace(widen(path, v[...]))) for path, v in flat])
    nnx.update(mha_model, state)
    return mha_model


@pytest.mark.parametrize("backbone", ["pi0", "pi05"])
def test_grouped_query_attention_is_multi_head_with_repeated_kv_heads(backbone):
    gqa = build(tiny_config(backbone, num_heads=4, num_kv_heads=2))
    assert gqa.config.num_kv_heads == 2
    assert gqa.layers[0].prefix.kv_proj.kernel.shape == (TINY["width"], 2 * 2 * TINY["head_dim"])
    mha = _repeat_kv_heads(gqa, build(tiny_config(backbone, num_heads=4)))
    assert mha.config.num_kv_heads == 4  # 0 means num_heads
    obs, (z, t) = make_obs(gqa.config), make_suffix(gqa.config)
    drop = jnp.array([False, True, False])
    ref = full_pass(mha, obs, z, t, drop)
    np.testing.assert_allclose(full_pass(gqa, obs, z, t, drop), ref, atol=2e-5, rtol=2e-5)
    np.testing.assert_allclose(cached_pass(gqa, obs, z, t, drop), ref, atol=2e-5, rtol=2e-5)
    assert prefix_cache(gqa, obs, drop).k.shape[3] == 2  # the cache holds KV heads only
    with pytest.raises(ValueError, match="num_kv_heads"):
        tiny_config(backbone, num_heads=4, num_kv_heads=3)


@pytest.mark.parametrize("policy", ["full", "dots"])
def test_remat_is_the_same_function_and_gradient(policy):
    cfg = tiny_config("pi05", num_kv_heads=1)
    plain, remat = build(cfg), build(dataclasses.replace(cfg, remat=policy))  # same parameters
    obs, (z, t) = make_obs(cfg), make_suffix(cfg)
    drop = jnp.array([False, True, False])

    def loss_and_grad(model):
        graphdef, params = nnx.split(model)

        def loss(p):
            return jnp.sum(nnx.merge(graphdef, p)(obs, z, t, drop) ** 2)

        return jax.jit(jax.value_and_grad(loss))(params)

    (l0, g0), (l1, g1) = loss_and_grad(plain), loss_and_grad(remat)
    np.testing.assert_allclose(l1, l0, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g0)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="remat"):
        dataclasses.replace(cfg, remat="some")


def test_model_presets_build_with_their_published_shapes():
    """The presets are real configurations: each builds (abstractly) from configs/libero.py."""
    counts = {}
    for size in config_lib.MODEL_PRESETS:
        mc = ModelConfig.from_config(libero.get_config(f"freqfm,pi0,{size}"), vocab_size=71)
        model = nnx.eval_shape(lambda mc=mc: ActionExpert(mc, rngs=nnx.Rngs(0)))
        counts[size] = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
        layer = model.layers[0]
        # Q [W, H hd], K and V [W, G hd] per stream, output [H hd, W].
        for stream, width in ((layer.prefix, mc.width), (layer.expert, mc.expert_width)):
            assert stream.q_proj.kernel.shape == (width, mc.num_heads * mc.head_dim)
            assert stream.kv_proj.kernel.shape == (width, 2 * mc.num_kv_heads * mc.head_dim)
    assert counts["small"] == pytest.approx(29.6e6, rel=0.01)
    # Gemma-2B without its 257k x 2048 embedding (~1.98B) + Gemma-300M (~0.31B) less what our
    # last prefix layer omits (only its K, V are read): 2.19B.
    assert counts["paper"] == pytest.approx(2.19e9, rel=0.01)
    paper = ModelConfig.from_config(libero.get_config("freqfm,pi0,paper"), vocab_size=71)
    assert (paper.width, paper.mlp_dim, paper.depth, paper.num_heads, paper.num_kv_heads,
            paper.head_dim, paper.expert_width, paper.expert_mlp_dim) == (
        2048, 16384, 18, 8, 1, 256, 1024, 4096)
    assert flops_per_sample(paper, training=True) == pytest.approx(426e9, rel=0.01)


def test_flops_per_sample_matches_xla_cost_analysis():
    base = tiny_config("pi0", depth=2, num_heads=4, head_dim=32, width=128, mlp_dim=512,
                       expert_width=64, expert_mlp_dim=256, max_tokens=16, max_objects=6,
                       horizon=8)
    # (backbone, KV heads, remat, which passes): every pass is checked once for multi-head and
    # grouped-query attention, both backbones' forward pass; under remat XLA counts the
    # recomputation too, which the model FLOPs of MFU leave out.
    for backbone, kv_heads, remat, passes in (
            ("pi0", 0, "none", ("forward", "train")),
            ("pi05", 0, "none", ("forward", "prefix", "velocity")),
            ("pi05", 2, "none", ("forward", "train", "prefix", "velocity")),
            ("pi0", 1, "full", ("train",))):
        cfg = dataclasses.replace(base, backbone=backbone, num_kv_heads=kv_heads, remat=remat)
        graphdef, params = nnx.split(build(cfg))
        obs = make_obs(cfg)
        # NaN in absent object slots must not reach the gradients (checked on "train" below).
        absent = ~embodiment.object_mask(obs.object_state)
        obs = obs._replace(object_state=jnp.where(
            absent[..., None] & (jnp.arange(cfg.object_features) < 3), jnp.nan, obs.object_state))
        z, t = make_suffix(cfg)
        drop = jnp.zeros((B,), bool)
        forward = lambda p: nnx.merge(graphdef, p)(obs, z, t, drop)  # noqa: E731
        cache = nnx.eval_shape(lambda: nnx.merge(graphdef, params).prefix_cache(obs, drop))
        fns = {
            "forward": (forward, params, flops_per_sample(cfg, False)),
            "train": (jax.grad(lambda p: jnp.sum(forward(p) ** 2)), params,
                      flops_per_sample(cfg, True)),
            "prefix": (lambda p: nnx.merge(graphdef, p).prefix_cache(obs, drop), params,
                       prefix_flops_per_sample(cfg)),
            "velocity": (lambda c: nnx.merge(graphdef, params).velocity(c, obs.state, z, t), cache,
                         velocity_flops_per_sample(cfg)),
        }
        for name in passes:
            fn, arg, analytic = fns[name]
            compiled = jax.jit(fn).lower(arg).compile()
            measured = compiled.cost_analysis()["flops"] / B
            if remat == "none":  # XLA also counts norms, softmax, activations: a few %
                assert measured == pytest.approx(analytic, rel=0.05), (backbone, kv_heads, name)
            else:  # the recomputed forward pass: about 4/3 of the model FLOPs
                assert 1.15 < measured / analytic < 1.4, (backbone, kv_heads, name)
            if name == "train":
                grads = compiled(arg)
                assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))


def test_from_config_and_validation():
    cfg = config_lib.default_config()
    mc = ModelConfig.from_config(cfg, vocab_size=71)
    assert hash(mc) == hash(ModelConfig.from_config(cfg, vocab_size=71))
    assert (mc.horizon, mc.max_tokens, mc.action_dim) == (10, 24, embodiment.ACTION_DIM)
    assert (mc.max_objects, mc.object_features) == (embodiment.MAX_OBJECTS,
                                                     embodiment.OBJECT_FEATURES)
    with pytest.raises(ValueError, match="backbone"):
        tiny_config("pi1")
    with pytest.raises(ValueError, match="head_dim"):
        tiny_config("pi0", head_dim=7)
    with pytest.raises(ValueError, match="depth"):
        tiny_config("pi0", depth=0)
    model = build(tiny_config("pi0"))
    obs = make_obs(model.config)
    z, t = make_suffix(model.config)
    drop = jnp.zeros((B,), bool)
    with pytest.raises(ValueError, match="tokens"):
        model(obs._replace(tokens=obs.tokens[:, :2]), z, t, drop)
    with pytest.raises(ValueError, match="z_t"):
        model(obs, z[:, :2], t, drop)
    with pytest.raises(ValueError, match="object_state"):
        model(obs._replace(object_state=obs.object_state[:, :1]), z, t, drop)
    with pytest.raises(ValueError, match="state"):
        model(obs._replace(state=obs.state[:, :3]), z, t, drop)
    with pytest.raises(ValueError, match="Observation"):
        model(obs._asdict(), z, t, drop)
    with pytest.raises(ValueError, match="drop_mask"):
        model(obs, z, t, drop[:2])


def test_fake_observation_fits_the_default_model():
    cfg = ModelConfig.from_config(config_lib.default_config(), vocab_size=71)
    obs = observation_lib.fake(2, cfg.max_tokens)
    assert observation_lib.check(obs, max_tokens=cfg.max_tokens) == 2
    assert (obs.tokens.dtype, obs.token_mask.dtype, obs.state.dtype, obs.object_state.dtype) == (
        np.int32, bool, np.float32, np.float32)
    assert not embodiment.object_mask(obs.object_state).any()
    model = nnx.eval_shape(lambda: ActionExpert(cfg, rngs=nnx.Rngs(0)))
    z = jnp.zeros((2, cfg.horizon, cfg.action_dim))
    v = nnx.eval_shape(lambda m: m(obs, z, jnp.zeros(2), jnp.zeros(2, bool)), model)
    assert v.shape == (2, cfg.horizon, cfg.action_dim)
    with pytest.raises(ValueError, match=r"observation\.tokens"):
        observation_lib.check(obs, max_tokens=cfg.max_tokens + 1)
