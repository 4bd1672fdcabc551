import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.fft

from freqfm_jax import dct

MASK = np.array([True] * 6 + [False])


@pytest.mark.parametrize("horizon", [2, 5, 10, 16])
def test_orthonormal_and_matches_scipy(horizon):
    c = dct.dct_matrix(horizon)
    assert c.dtype == np.float64 and c.shape == (horizon, horizon)
    np.testing.assert_allclose(c @ c.T, np.eye(horizon), atol=1e-12)
    np.testing.assert_allclose(c.T @ c, np.eye(horizon), atol=1e-12)
    x = np.random.default_rng(horizon).normal(size=(3, horizon, 4))
    np.testing.assert_allclose(np.einsum("kh,bhd->bkd", c, x),
                               scipy.fft.dct(x, type=2, norm="ortho", axis=1), atol=1e-12)
    assert dct.dct_matrix(horizon) is c  # cached


def test_to_freq_numpy_matches_scipy_on_smooth_dims_only():
    a = np.random.default_rng(0).normal(size=(2, 3, 10, 7))
    f = dct.to_freq(a, MASK)
    np.testing.assert_allclose(f[..., :6], scipy.fft.dct(a[..., :6], norm="ortho", axis=-2),
                               atol=1e-12)
    np.testing.assert_array_equal(f[..., 6], a[..., 6])
    back = dct.from_freq(f, MASK)
    np.testing.assert_allclose(back, a, atol=1e-12)
    np.testing.assert_array_equal(back[..., 6], a[..., 6])


def test_to_freq_jax_round_trip_and_jit():
    a = jax.random.normal(jax.random.key(0), (4, 10, 7))
    f = jax.jit(lambda x: dct.to_freq(x, MASK))(a)
    np.testing.assert_allclose(np.asarray(f[..., :6]),
                               scipy.fft.dct(np.asarray(a, np.float64)[..., :6], norm="ortho",
                                             axis=-2), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(f[..., 6]), np.asarray(a[..., 6]))
    back = dct.from_freq(f, MASK)
    assert isinstance(back, jax.Array) and back.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(back), np.asarray(a), atol=1e-5)


def test_invalid_inputs():
    a = np.zeros((3, 10, 7))
    with pytest.raises(ValueError, match="smooth_mask"):
        dct.to_freq(a, MASK[:6])
    with pytest.raises(ValueError, match="smooth_mask"):
        dct.to_freq(a, np.ones(7, int))
    with pytest.raises(ValueError, match="H"):
        dct.to_freq(np.zeros((3, 1, 7)), MASK)
    with pytest.raises(ValueError, match="a_freq"):
        dct.from_freq(np.zeros(7), MASK)
    with pytest.raises(ValueError, match="H"):
        dct.dct_matrix(1)
