"""AdamW masking (s[k,d] never decays), the warmup + cosine schedule, the log-scales' own
learning rate (s reaches log E[l_bar]), and the warmed-up EMA."""
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from freqfm_jax import embodiment, flow
from freqfm_jax.train import optimizer as opt


def _optim_cfg(**kw):
    c = ml_collections.ConfigDict(dict(lr=1e-2, log_scale_lr=1e-2, warmup_steps=10,
                                       end_lr_ratio=0.1, weight_decay=0.1, b1=0.9, b2=0.95,
                                       clip_norm=1.0))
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


def test_log_scale_lr_equal_to_lr_is_the_single_adamw_update_for_update():
    cfg = _optim_cfg(lr=3e-3, log_scale_lr=3e-3)
    single = optax.chain(  # one AdamW over model and s, s undecayed
        optax.clip_by_global_norm(cfg.clip_norm),
        optax.adamw(opt.learning_rate_schedule(cfg, 50), b1=cfg.b1, b2=cfg.b2,
                    weight_decay=cfg.weight_decay, mask=opt.weight_decay_mask))
    split = opt.make_optimizer(cfg, 50)
    params = {opt.LOG_SCALE_KEY: jnp.zeros((10, 7)), "model": {"kernel": jnp.ones((4, 3)),
                                                              "bias": jnp.ones((3,))}}
    p1, p2, s1, s2 = params, params, single.init(params), split.init(params)
    for i in range(20):
        g = jax.tree.map(lambda x: jax.random.normal(jax.random.key(i), x.shape), params)
        u1, s1 = single.update(g, s1, p1)
        u2, s2 = split.update(g, s2, p2)
        p1, p2 = optax.apply_updates(p1, u1), optax.apply_updates(p2, u2)
    # to float rounding (eager ops; the jitted debug run logs the same losses bit for bit)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8), p1, p2)


H, D = 10, embodiment.ACTION_DIM
SMOOTH = np.asarray(embodiment.SMOOTH_DIMS, bool)


def _s_on_a_fixed_field(log_scale_lr, steps=200, batch=32):
    """s after `steps` updates of the real optimizer (the debug schedule: 20 warmup steps, lr
    1e-3) on a fixed velocity field: Gaussian errors, each example scaled at random (as the error
    varies with t), with E[l_bar] log-spaced over 1e-3..1. -> (s, s* = log E[l_bar])."""
    spec = flow.FlowSpec()
    power = np.logspace(0, -4, H)[:, None] * np.ones((1, D), np.float32)
    mean_lbar = np.logspace(-3, 0, H * D).reshape(H, D).astype(np.float32)
    sigma = np.sqrt(mean_lbar * np.where(SMOOTH, (power + spec.eps) ** spec.rho, 1.0))
    cfg = _optim_cfg(lr=1e-3, log_scale_lr=log_scale_lr, warmup_steps=20, weight_decay=1e-4)
    tx = opt.make_optimizer(cfg, steps)
    params = {"model": {"w": jnp.ones((2, 2))}, opt.LOG_SCALE_KEY: jnp.zeros((H, D))}

    def step(carry, key):
        params, opt_state = carry
        k1, k2 = jax.random.split(key)
        scale = jnp.sqrt(jax.random.exponential(k1, (batch, 1, 1)))
        err = sigma * scale * jax.random.normal(k2, (batch, H, D))

        def loss(p):
            adaptive = flow.flow_loss(err, jnp.zeros_like(err), power, p[opt.LOG_SCALE_KEY],
                                      spec, SMOOTH)[0]
            return adaptive + jnp.sum(p["model"]["w"] ** 2)  # a model gradient to clip with

        updates, opt_state = tx.update(jax.grad(loss)(params), opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), None

    keys = jax.random.split(jax.random.key(0), steps)
    (params, _), _ = jax.lax.scan(step, (params, tx.init(params)), keys)
    return np.asarray(params[opt.LOG_SCALE_KEY]), np.asarray(flow.optimal_log_scale(mean_lbar))


def test_log_scales_reach_log_mean_lbar_at_their_own_learning_rate():
    # the debug config's log_scale_lr: within its 200 steps every smooth s is within 0.25 of
    # log E[l_bar] (exp(-s) within 28% of 1 / E[l_bar]); s of the gripper dim is never trained
    s, s_star = _s_on_a_fixed_field(0.1)
    assert np.abs(s - s_star)[:, SMOOTH].max() < 0.25, np.abs(s - s_star).max()
    np.testing.assert_array_equal(s[:, ~SMOOTH], 0.0)


def test_log_scales_at_the_model_learning_rate_do_not_reach_log_mean_lbar():
    # Adam moves s by about the summed learning rate (~0.1 here): the old shared rate stalls
    s, s_star = _s_on_a_fixed_field(1e-3)
    assert np.abs(s).max() < 0.2
    assert np.abs(s - s_star)[:, SMOOTH].max() > 5.0
