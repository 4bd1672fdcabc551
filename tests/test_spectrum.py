import os

import jax
import numpy as np
import pytest
import scipy.fft

from freqfm_jax import spectrum

H, D, S = 10, 7, 8
MASK = np.array([True] * 6 + [False])


def _raw_batches(seed=0, n_batches=5, n=300):
    """Smooth random-walk chunks with per-dim offsets and scales far from normalised."""
    rng = np.random.default_rng(seed)
    offsets = rng.normal(size=D) * 5.0
    scales = np.exp(rng.normal(size=D))
    out = []
    for _ in range(n_batches):
        walk = np.cumsum(rng.normal(size=(n, H, D)) * 0.1, axis=1) + rng.normal(size=(n, 1, D))
        actions = offsets + scales * walk
        actions[..., 6] = np.sign(rng.normal(size=(n, 1)))  # gripper-like switch
        out.append({"actions": actions.astype(np.float32),
                    "state": (rng.normal(size=(n, S)) * 3 + 1).astype(np.float32)})
    return out


@pytest.mark.parametrize("mode", ["zscore", "quantile"])
def test_power_matches_brute_force(mode):
    batches = _raw_batches()
    stats = spectrum.compute_stats(iter(batches), MASK, mode, H)
    actions = np.concatenate([b["actions"] for b in batches]).astype(np.float64)
    states = np.concatenate([b["state"] for b in batches]).astype(np.float64)
    assert stats.num_chunks == actions.shape[0] and stats.normalization == mode
    first = actions[:, 0]
    np.testing.assert_allclose(stats.action.mean, first.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(stats.action.std, first.std(0), rtol=1e-6)
    np.testing.assert_allclose(stats.action.q01, np.quantile(first, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats.state.q99, np.quantile(states, 0.99, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats.state.mean, states.mean(0), rtol=1e-6, atol=1e-6)

    normed = stats.action.normalize(actions, mode)  # float64 numpy path
    brute_freq = (scipy.fft.dct(normed, norm="ortho", axis=1) ** 2).mean(0)
    np.testing.assert_allclose(stats.power_freq, brute_freq, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(stats.power_time, (normed ** 2).mean(0), rtol=1e-9, atol=1e-12)
    assert stats.coordinate_power("dct") is stats.power_freq
    assert stats.coordinate_power("time") is stats.power_time
    # Parseval: the DCT is orthonormal, so total power is the same in both coordinates.
    np.testing.assert_allclose(stats.power_freq.sum(0), stats.power_time.sum(0), rtol=1e-9)
    # Smooth chunks concentrate power at low frequency.
    assert stats.power_freq[0, :6].min() > 10 * stats.power_freq[-1, :6].max()


def test_normalize_jit_and_round_trip():
    stats = spectrum.compute_stats(_raw_batches(n_batches=1), MASK, "quantile", H)
    x = np.random.default_rng(1).normal(size=(4, H, D)).astype(np.float32)
    for mode in ("zscore", "quantile"):
        f = jax.jit(lambda v, m=mode: stats.action.normalize(v, m))
        y = f(x)
        np.testing.assert_allclose(np.asarray(y), stats.action.normalize(x, mode), rtol=1e-5,
                                   atol=1e-6)
        back = jax.jit(lambda v, m=mode: stats.action.unnormalize(v, m))(y)
        np.testing.assert_allclose(np.asarray(back), x, rtol=1e-5, atol=1e-5)
    q = stats.action
    np.testing.assert_allclose(q.normalize(q.q01.astype(np.float64), "quantile"), -1, atol=1e-5)
    np.testing.assert_allclose(q.normalize(q.q99.astype(np.float64), "quantile"), 1, atol=1e-5)
    assert q.normalize(q.q99 + 100 * (q.q99 - q.q01), "quantile").min() > 100  # not clipped


def test_reservoir_quantiles_beyond_capacity():
    rng = np.random.default_rng(3)
    batches = [{"actions": rng.normal(size=(2000, H, D)), "state": rng.normal(size=(2000, S))}
               for _ in range(10)]
    stats = spectrum.compute_stats(batches, MASK, "zscore", H, max_quantile_samples=5000)
    np.testing.assert_allclose(stats.action.q01, -2.326, atol=0.2)
    np.testing.assert_allclose(stats.state.q99, 2.326, atol=0.2)
    np.testing.assert_allclose(stats.action.std, 1.0, atol=0.03)  # exact over all 20000


def test_json_round_trip_and_save(tmp_path):
    stats = spectrum.compute_stats(_raw_batches(n_batches=2), MASK, "quantile", H)
    again = spectrum.DatasetStats.from_json(stats.to_json())
    assert again == stats
    assert again.power_freq.dtype == np.float64 and again.action.q01.dtype == np.float32
    path = tmp_path / "sub" / "stats.json"
    stats.save(path)
    assert spectrum.DatasetStats.load(path) == stats
    assert os.listdir(path.parent) == ["stats.json"]  # no temporary left behind
    with pytest.raises(ValueError, match="format"):
        spectrum.DatasetStats.from_json('{"format": "other"}')


def _manual_stats(power):
    z = np.zeros(D, np.float32)
    norm = spectrum.NormStats(mean=z, std=z + 1, q01=z - 1, q99=z + 1)
    return spectrum.DatasetStats(action=norm, state=spectrum.NormStats(
        mean=np.zeros(S), std=np.ones(S), q01=-np.ones(S), q99=np.ones(S)),
        power_freq=power, power_time=power, smooth_mask=MASK, normalization="zscore",
        num_chunks=1)


def test_dynamic_range_and_figure(tmp_path):
    power = np.full((H, D), 1.0)
    power[0, 2] = 1e3
    power[-1, 4] = 1e-1
    power[-1, 6] = 1e-9  # gripper: excluded
    stats = _manual_stats(power)
    assert stats.dynamic_range_decades() == pytest.approx(4.0)
    path = tmp_path / "spectrum.png"
    spectrum.plot_spectrum(stats, path, title="test")
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_invalid_inputs():
    batches = _raw_batches(n_batches=1, n=8)
    with pytest.raises(ValueError, match="no training chunks"):
        spectrum.compute_stats(iter([]), MASK, "zscore", H)
    with pytest.raises(ValueError, match="smooth_mask"):
        spectrum.compute_stats(batches, MASK[:5], "zscore", H)
    with pytest.raises(ValueError, match="normalization"):
        spectrum.compute_stats(batches, MASK, "minmax", H)
    with pytest.raises(ValueError, match="horizon"):
        spectrum.compute_stats(batches, MASK, "zscore", 1)
    with pytest.raises(ValueError, match="actions"):
        spectrum.compute_stats(batches, MASK, "zscore", H + 1)
    with pytest.raises(ValueError, match="coords"):
        _manual_stats(np.ones((H, D))).coordinate_power("freq")
    with pytest.raises(ValueError, match="smooth_mask"):
        spectrum.DatasetStats(**{**_manual_stats(np.ones((H, D))).__dict__,
                                 "smooth_mask": MASK[:3]})
    with pytest.raises(ValueError, match="mode"):
        _manual_stats(np.ones((H, D))).action.normalize(np.zeros(D), "minmax")


def test_non_finite_statistics_are_refused():
    rng = np.random.default_rng(0)
    good = dict(mean=np.zeros(3), std=np.ones(3), q01=-np.ones(3), q99=np.ones(3))
    with pytest.raises(spectrum.NonFiniteStatsError, match=r"NormStats\.std holds a non-finite "
                                                           r"value \(inf\) at \[1\]"):
        spectrum.NormStats(**dict(good, std=np.array([1.0, np.inf, 1.0])))
    actions = rng.normal(size=(5, 4, 7))
    actions[2, 1, 3] = np.nan
    batches = [{"actions": rng.normal(size=(5, 4, 7)), "state": rng.normal(size=(5, 8))},
               {"actions": actions, "state": rng.normal(size=(5, 8))}]
    with pytest.raises(spectrum.NonFiniteStatsError,
                       match=r"batch 1: actions hold a non-finite value at \[2, 1, 3\]"):
        spectrum.compute_stats(iter(batches), np.ones(7, bool), "quantile", 4)


def test_norm_stats_are_a_pytree_traced_under_jit():
    """Traced statistics normalise exactly as the numpy ones baked into a program would."""
    import jax

    rng = np.random.default_rng(1)
    stats = spectrum.NormStats(mean=rng.normal(size=4), std=rng.uniform(0.5, 2, 4),
                               q01=-rng.uniform(1, 2, 4), q99=rng.uniform(1, 2, 4))
    x = rng.normal(size=(6, 4)).astype(np.float32)
    for mode in spectrum.NORMALIZATIONS:
        traced = jax.jit(lambda s, v: s.unnormalize(s.normalize(v, mode), mode))(stats, x)
        baked = jax.jit(lambda v: stats.unnormalize(stats.normalize(v, mode), mode))(x)
        np.testing.assert_array_equal(np.asarray(traced), np.asarray(baked))
    leaves = jax.tree.leaves(stats)
    assert len(leaves) == 4 and jax.tree.unflatten(jax.tree.structure(stats), leaves) == stats
