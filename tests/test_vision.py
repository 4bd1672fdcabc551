"""The vision tower and the observation modes' prefixes: shapes, parameters, FLOPs."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from configs import libero
from freqfm_jax import embodiment
from freqfm_jax.model import ActionExpert, ModelConfig, flops_per_sample, prefix_flops_per_sample
from freqfm_jax.model import vision
from tests.test_model import B, build, make_obs, make_suffix, tiny_config

PIXELS = dict(image_size=16, vision_patch=8, vision_width=16, vision_depth=2, vision_mlp_dim=32,
              vision_heads=2)


def pixel_config(mode, backbone="pi0", **overrides):
    return tiny_config(backbone, observation=mode, **{**PIXELS, **overrides})


def with_images(cfg, obs, seed=0):
    rng = np.random.default_rng(seed)
    shape = (B, embodiment.NUM_CAMERAS, cfg.image_size, cfg.image_size, 3)
    return obs._replace(images=jnp.asarray(rng.integers(0, 256, shape), jnp.uint8))


def count(module):
    return sum(x.size for x in jax.tree.leaves(nnx.state(module, nnx.Param)))


def expected_tower_params(c: vision.VisionConfig, out_width):
    w, m = c.width, c.mlp_dim
    block = 4 * w + (3 * w * w + 3 * w) + (w * w + w) + (w * m + m) + (m * w + w)
    return ((c.patch ** 2 * 3 * w + w) + c.tokens * w + c.depth * block + 2 * w
            + (w * out_width + out_width))


def test_patchify_is_a_stride_p_convolution():
    images = jax.random.normal(jax.random.key(0), (2, 8, 8, 3))
    kernel = jax.random.normal(jax.random.key(1), (4, 4, 3, 5))  # HWIO
    conv = jax.lax.conv_general_dilated(images, kernel, (4, 4), "VALID",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))
    dense = vision.patchify(images, 4) @ kernel.reshape(-1, 5)
    np.testing.assert_allclose(dense, conv.reshape(2, 4, 5), atol=1e-5)


def test_tower_shapes_and_parameters():
    c = vision.VisionConfig(image_size=16, patch=8, width=16, depth=2, mlp_dim=32, num_heads=2)
    tower = vision.VisionTower(c, out_width=24, dtype=jnp.float32, rngs=nnx.Rngs(0))
    images = jnp.zeros((3, embodiment.NUM_CAMERAS, 16, 16, 3), jnp.uint8)
    assert tower(images).shape == (3, embodiment.NUM_CAMERAS * 4, 24)
    assert count(tower) == expected_tower_params(c, 24)
    with pytest.raises(ValueError, match="images have shape"):
        tower(jnp.zeros((3, 2, 8, 8, 3), jnp.uint8))
    with pytest.raises(ValueError, match="multiple of the patch"):
        vision.VisionConfig(image_size=20, patch=8, width=16, depth=1, mlp_dim=8, num_heads=2)


def test_paper_tower_is_so400m_shaped():
    cfg = libero.get_config("freqfm,pi0,paper")
    cfg.model.observation = "pixels"
    mc = ModelConfig.from_config(cfg, vocab_size=71)
    c = mc.vision
    assert (c.width, c.depth, c.mlp_dim, c.num_heads, c.patch, c.tokens) == (
        1152, 27, 4304, 16, 14, 256)
    model = nnx.eval_shape(lambda: ActionExpert(mc, rngs=nnx.Rngs(0)))
    # SigLIP So400m/14's ViT without its MAP head (~412M), and PaliGemma's projector to 2048.
    assert count(model.vision) == expected_tower_params(c, 2048)
    assert count(model.vision) == pytest.approx(414.7e6, rel=0.01)
    assert mc.prefix_length == 2 * 256 + mc.max_tokens  # no object slots


@pytest.mark.parametrize("mode,backbone", [("state", "pi0"), ("pixels", "pi0"),
                                           ("pixels+state", "pi05")])
def test_prefix_layout_per_observation_mode(mode, backbone):
    cfg = pixel_config(mode, backbone)
    model = build(cfg)
    obs = make_obs(cfg)
    if cfg.pixels:
        obs = with_images(cfg, obs)
    drop = jnp.zeros((B,), bool)
    tokens, mask = model.embed_prefix(obs, drop)
    images = 2 * 4 if mode != "state" else 0  # two cameras x (16 / 8)² patches
    objects = cfg.max_objects if mode != "pixels" else 0
    lp = images + cfg.max_tokens + objects + (backbone == "pi05")
    assert cfg.prefix_length == lp and tokens.shape == (B, lp, cfg.width)
    assert bool(jnp.all(mask[:, :images]))  # image tokens come first, all valid
    np.testing.assert_array_equal(mask[:, images:images + cfg.max_tokens], obs.token_mask)
    assert hasattr(model, "object_in_proj") == (mode != "pixels")
    assert hasattr(model, "vision") == (mode != "state")
    # The cached prefix gives the training pass's velocity (the image tokens included).
    z, t = make_suffix(cfg)
    full = model(obs, z, t, drop)
    cached = model.velocity(model.prefix_cache(obs, drop), obs.state, z, t)
    np.testing.assert_allclose(cached, full, atol=1e-4, rtol=1e-4)
    if cfg.pixels:  # the images are read, and a missing image is refused
        other = with_images(cfg, obs, seed=1)
        assert not np.allclose(model(other, z, t, drop), full)
        with pytest.raises(ValueError, match="observation.images"):
            model(obs._replace(images=None), z, t, drop)


def test_pixel_flops_match_xla_cost_analysis():
    # Widths at which matmuls dominate (XLA also counts norms, GELU, softmax: a few %).
    base = pixel_config("pixels+state", max_tokens=8, image_size=32, vision_width=128,
                        vision_mlp_dim=512, vision_heads=4, width=128, mlp_dim=512)
    for mode in ("pixels", "pixels+state"):
        cfg = dataclasses.replace(base, observation=mode)
        graphdef, params = nnx.split(build(cfg))
        obs = with_images(cfg, make_obs(cfg))
        z, t = make_suffix(cfg)
        drop = jnp.zeros((B,), bool)
        forward = lambda p: nnx.merge(graphdef, p)(obs, z, t, drop)  # noqa: E731
        prefix = lambda p: nnx.merge(graphdef, p).prefix_cache(obs, drop)  # noqa: E731
        for fn, analytic in ((forward, flops_per_sample(cfg, False)),
                             (prefix, prefix_flops_per_sample(cfg))):
            measured = jax.jit(fn).lower(params).compile().cost_analysis()["flops"] / B
            assert measured == pytest.approx(analytic, rel=0.05), mode


def test_remat_is_the_same_function_and_gradient_with_a_tower():
    cfg = pixel_config("pixels")
    plain, remat = build(cfg), build(dataclasses.replace(cfg, remat="full"))  # same parameters
    obs = with_images(cfg, make_obs(cfg))
    z, t = make_suffix(cfg)
    drop = jnp.zeros((B,), bool)

    def grads(model):
        graphdef, params = nnx.split(model)
        return jax.grad(lambda p: jnp.sum(nnx.merge(graphdef, p)(obs, z, t, drop) ** 2))(params)

    for a, b in zip(jax.tree.leaves(grads(remat)), jax.tree.leaves(grads(plain))):
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=1e-4)  # float32 recomputation order
