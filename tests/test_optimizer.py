"""AdamW masking (s[k,d] never decays), the warmup + cosine schedule, and the warmed-up EMA."""
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from freqfm_jax.train import optimizer as opt


def _optim_cfg(**kw):
    c = ml_collections.ConfigDict(dict(lr=1e-2, warmup_steps=10, end_lr_ratio=0.1,
                                       weight_decay=0.1, b1=0.9, b2=0.95, clip_norm=1.0))
    c.update(kw)
    return c


def test_weight_decay_skips_log_scales_biases_and_norms():
    params = {opt.LOG_SCALE_KEY: jnp.ones((10, 7)), "dense": {"kernel": jnp.ones((4, 3)),
                                                              "bias": jnp.ones((3,))}}
    tx = opt.make_optimizer(_optim_cfg(warmup_steps=0), total_steps=100)
    state = tx.init(params)
    zero = jax.tree.map(jnp.zeros_like, params)
    updates, _ = tx.update(zero, state, params)
    # zero gradients: only decoupled weight decay moves parameters, by -lr * wd * p
    np.testing.assert_allclose(updates["dense"]["kernel"], -1e-2 * 0.1, rtol=1e-6)
    np.testing.assert_array_equal(updates["dense"]["bias"], 0.0)
    np.testing.assert_array_equal(updates[opt.LOG_SCALE_KEY], 0.0)


def test_schedule_warms_up_then_decays_to_end_ratio():
    sched = opt.learning_rate_schedule(_optim_cfg(), total_steps=110)
    assert float(sched(0)) == 0.0
    np.testing.assert_allclose(float(sched(10)), 1e-2, rtol=1e-6)
    np.testing.assert_allclose(float(sched(110)), 1e-3, rtol=1e-5)


@pytest.mark.parametrize("step,expected", [(1, 2 / 11), (90, 91 / 100), (10_000, 0.999)])
def test_ema_decay_warms_up_to_the_configured_decay(step, expected):
    np.testing.assert_allclose(float(opt.ema_decay_at(step, 0.999)), expected, rtol=1e-6)


def test_ema_of_a_short_run_forgets_its_initial_weights():
    ema = {"w": jnp.ones(())}  # initial weight 1; every update sets the parameter to 0
    for step in range(1, 201):
        ema = opt.ema_update(ema, {"w": jnp.zeros(())}, 0.999, step)
    # the share of the initial weights left is the product of the decays, prod (1+t)/(10+t)
    expected = np.prod([(1 + t) / (10 + t) for t in range(1, 201)])
    np.testing.assert_allclose(float(ema["w"]), expected, rtol=1e-4)
    assert expected < 1e-12 < 0.999 ** 200  # 0.82 of them without the warm-up
