import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from freqfm_jax import dct, flow

H, D = 10, 7
MASK = np.array([True] * 6 + [False])
SMOOTH = np.broadcast_to(MASK, (H, D))


def _power(seed=0):
    """A LIBERO-like spectrum: decaying over k by ~3 decades, per-dim scale."""
    rng = np.random.default_rng(seed)
    k = np.arange(H)[:, None]
    return (10.0 ** (-3.0 * k / (H - 1))) * np.exp(rng.normal(size=(1, D)) * 0.3)


def _target(rng, n, power):
    """z1 with raw second moment P but non-zero mean (mu² + sigma² = P): tests the RAW moment."""
    mu = np.sqrt(0.5 * power)
    return mu + np.sqrt(0.5 * power) * rng.normal(size=(n, H, D))


@pytest.mark.parametrize("source", ["matched", "white"])
def test_path_second_moments(source):
    n = 40000
    power = _power()
    spec = flow.FlowSpec(source=source)
    z0 = np.asarray(flow.sample_source(jax.random.key(1), (n, H, D), power, spec, MASK),
                    np.float64)
    z1 = _target(np.random.default_rng(2), n, power)
    src_power = np.where(SMOOTH, power, 1.0) if source == "matched" else np.ones((H, D))
    np.testing.assert_allclose((z0 ** 2).mean(0), src_power, rtol=0.05)
    for t0 in (0.0, 0.3, 0.7):
        zt, u = flow.linear_path(jnp.asarray(z0), jnp.asarray(z1), jnp.full((n,), t0))
        zt, u = np.asarray(zt, np.float64), np.asarray(u, np.float64)
        if source == "matched":  # eq. matched_path_spectrum on smooth dims, white on the gripper
            want = np.where(SMOOTH, ((1 - t0) ** 2 + t0 ** 2) * power,
                            (1 - t0) ** 2 + t0 ** 2 * power)
        else:
            want = (1 - t0) ** 2 + t0 ** 2 * power
        np.testing.assert_allclose((zt ** 2).mean(0), want, rtol=0.05)
    want_u = np.where(SMOOTH, 2 * power, 1 + power) if source == "matched" else 1 + power
    np.testing.assert_allclose((u ** 2).mean(0), want_u, rtol=0.05)  # eq. reference_transport


def test_sample_time():
    tu = np.asarray(flow.sample_time(jax.random.key(0), 50000, "uniform"))
    assert tu.min() >= 0 and tu.max() < 1 and abs(tu.mean() - 0.5) < 0.01
    tb = np.asarray(flow.sample_time(jax.random.key(0), 50000, "beta"))
    assert tb.min() >= 0 and tb.max() <= 0.999 + 1e-6
    # tau = Beta(1.5, 1) * 0.999 + 0.001 has mean 0.6 * 0.999 + 0.001; t = 1 - tau.
    assert abs(tb.mean() - (1 - (0.6 * 0.999 + 0.001))) < 0.01
    assert abs(np.median(tb) - (1 - (0.5 ** (1 / 1.5) * 0.999 + 0.001))) < 0.01


def test_model_coords_round_trip():
    a = jax.random.normal(jax.random.key(0), (3, H, D))
    dspec, tspec = flow.FlowSpec(coords="dct"), flow.FlowSpec(coords="time")
    f = flow.to_model_coords(a, dspec, MASK)
    np.testing.assert_allclose(np.asarray(f), np.asarray(dct.to_freq(a, MASK)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(flow.from_model_coords(f, dspec, MASK)), np.asarray(a),
                               atol=1e-5)
    assert flow.to_model_coords(a, tspec, MASK) is a
    assert flow.from_model_coords(a, tspec, MASK) is a


def test_losses_match_formulas_and_bf16():
    rng = np.random.default_rng(0)
    power = _power()
    v = rng.normal(size=(16, H, D)).astype(np.float32)
    u = rng.normal(size=(16, H, D)).astype(np.float32)
    s = rng.normal(size=(H, D)).astype(np.float32) * 0.3
    err2 = (v.astype(np.float64) - u) ** 2
    loss, aux = flow.flow_loss(v, u, power, None, flow.FlowSpec(objective="mse"), MASK)
    assert loss.dtype == jnp.float32
    np.testing.assert_allclose(float(loss), err2.mean(), rtol=1e-5)
    spec = flow.FlowSpec(objective="adaptive", rho=0.25, eps=1e-6)
    loss, aux = flow.flow_loss(v, u, power, s, spec, MASK)
    lbar = err2 / (power + 1e-6) ** 0.25
    term = np.where(SMOOTH, 0.5 * np.exp(-s) * lbar + 0.5 * s, err2)
    np.testing.assert_allclose(float(loss), term.sum((1, 2)).mean() / (H * D), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(aux["per_coef_mse"]), err2.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(aux["per_freq_loss"]), term.mean(0).mean(-1), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(aux["per_coef_lbar"]),
                               np.where(SMOOTH, lbar, err2).mean(0), rtol=1e-5)
    loss_bf16, _ = flow.flow_loss(jnp.asarray(v, jnp.bfloat16), u, power, s, spec, MASK)
    assert loss_bf16.dtype == jnp.float32
    np.testing.assert_allclose(float(loss_bf16), float(loss), rtol=2e-2)
    # eq. adaptive_loss_initial_gradients: dL/ds at s = 0 is ½ (1 - E l̄) per smooth term.
    grad_s = jax.grad(lambda s_: flow.flow_loss(v, u, power, s_, spec, MASK)[0])(
        jnp.zeros((H, D)))
    want = np.where(SMOOTH, 0.5 * (1 - lbar.mean(0)), 0.0) / (H * D)
    np.testing.assert_allclose(np.asarray(grad_s), want, rtol=1e-4, atol=1e-8)


def test_optimal_log_scale_is_log_mean_lbar():
    rng = np.random.default_rng(1)
    power = _power()
    # A fixed velocity field with per-coefficient error scales spread over decades.
    scale = np.exp(rng.normal(size=(H, D)))
    v = (rng.normal(size=(256, H, D)) * scale).astype(np.float32)
    u = np.zeros_like(v)
    spec = flow.FlowSpec()
    f = jax.jit(lambda s: flow.flow_loss(v, u, power, s, spec, MASK)[0])
    g = jax.jit(jax.grad(lambda s: flow.flow_loss(v, u, power, s, spec, MASK)[0]))
    res = scipy.optimize.minimize(
        lambda x: float(f(jnp.asarray(x.reshape(H, D), jnp.float32))),
        np.zeros(H * D), jac=lambda x: np.asarray(g(jnp.asarray(x.reshape(H, D), jnp.float32)),
                                                  np.float64).ravel() * 1.0,
        method="L-BFGS-B", options={"gtol": 1e-12, "ftol": 1e-15, "maxiter": 500})
    s_num = res.x.reshape(H, D)
    _, aux = flow.flow_loss(v, u, power, jnp.zeros((H, D)), spec, MASK)
    s_star = np.asarray(flow.optimal_log_scale(aux["per_coef_lbar"]))
    np.testing.assert_allclose(s_num[:, :6], s_star[:, :6], atol=2e-3)
    assert np.ptp(s_star[:, :6]) > 2  # the test spans a real range of scales


def test_per_example_under_vmap():
    """The train step draws t, z0 and the path per example under vmap: [H, D] and scalar t."""
    power = _power()
    spec = flow.FlowSpec()
    z1 = jnp.asarray(np.random.default_rng(0).normal(size=(5, H, D)), jnp.float32)

    def one(key, a):
        t = flow.sample_time(key, 1, "beta")[0]
        z0 = flow.sample_source(key, a.shape, power, spec, MASK)
        return flow.linear_path(z0, a, t) + (z0, t)

    keys = jax.random.split(jax.random.key(0), 5)
    zt, u, z0, t = jax.vmap(one)(keys, z1)
    zt_b, u_b = flow.linear_path(z0, z1, t)
    np.testing.assert_allclose(np.asarray(zt), np.asarray(zt_b), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(u), np.asarray(z1 - z0), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="t must"):
        flow.linear_path(z0, z1, t[:3])


def test_drop_mask_rate():
    m = np.asarray(flow.drop_mask(jax.random.key(0), 100000, 0.05))
    assert m.dtype == bool and abs(m.mean() - 0.05) < 0.003
    assert not np.asarray(flow.drop_mask(jax.random.key(0), 100, 0.0)).any()


def test_invalid_inputs():
    power = _power()
    spec = flow.FlowSpec()
    with pytest.raises(ValueError, match="rho"):
        flow.FlowSpec(rho=1.5)
    with pytest.raises(ValueError, match="coords"):
        flow.FlowSpec(coords="freq")
    with pytest.raises(ValueError, match="eps"):
        flow.FlowSpec(eps=0.0)
    with pytest.raises(ValueError, match="smooth_mask"):
        flow.sample_source(jax.random.key(0), (2, H, D), power, spec, MASK[:6])
    with pytest.raises(ValueError, match="power"):
        flow.sample_source(jax.random.key(0), (2, H, D), power[:5], spec, MASK)
    with pytest.raises(ValueError, match="power"):
        flow.sample_source(jax.random.key(0), (2, H, D), -power, spec, MASK)
    with pytest.raises(ValueError, match="H"):
        flow.sample_source(jax.random.key(0), (2, 1, D), power[:1], spec, MASK)
    v = np.zeros((2, H, D), np.float32)
    with pytest.raises(ValueError, match="log_scale"):
        flow.flow_loss(v, v, power, None, spec, MASK)
    with pytest.raises(ValueError, match="log_scale"):
        flow.flow_loss(v, v, power, np.zeros((H, 3)), spec, MASK)
    with pytest.raises(ValueError, match="smooth_mask"):
        flow.flow_loss(v, v, power, np.zeros((H, D)), spec, np.ones(8, bool))
    with pytest.raises(ValueError, match="schedule"):
        flow.sample_time(jax.random.key(0), 4, "logit")
    with pytest.raises(ValueError, match="p_drop"):
        flow.drop_mask(jax.random.key(0), 4, 1.0)
    with pytest.raises(ValueError, match="smooth_mask"):
        flow.to_model_coords(v, flow.FlowSpec(coords="time"), MASK[:3])
