"""Flow-Matching formulations as switches (docs/design.md §3): coordinates, source, path, time
sampling, objective and condition dropout. Temporal FM, FreqFM and every control share this code.

Convention (paper): t = 0 is the source, t = 1 the data; z_t = (1 - t) z0 + t z1, u = z1 - z0.
All arrays are [B, H, D] in MODEL coordinates (see `to_model_coords`); `power` is the P [H, D] of
those coordinates, i.e. `DatasetStats.coordinate_power(spec.coords)`.
"""
import dataclasses
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from freqfm_jax import dct

COORDS = ("dct", "time")
SOURCES = ("matched", "white")
OBJECTIVES = ("adaptive", "mse")
TIME_SAMPLINGS = ("beta", "uniform")


def _one_of(name, value, options):
    if value not in options:
        raise ValueError(f"{name} must be one of {options}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class FlowSpec:
    """The static flow switches (hashable: pass it as a static jit argument)."""

    coords: str = "dct"
    source: str = "matched"
    objective: str = "adaptive"
    rho: float = 0.25
    eps: float = 1e-6
    time_sampling: str = "beta"
    p_drop: float = 0.05

    def __post_init__(self):
        _one_of("FlowSpec.coords", self.coords, COORDS)
        _one_of("FlowSpec.source", self.source, SOURCES)
        _one_of("FlowSpec.objective", self.objective, OBJECTIVES)
        _one_of("FlowSpec.time_sampling", self.time_sampling, TIME_SAMPLINGS)
        for field in ("rho", "eps", "p_drop"):
            object.__setattr__(self, field, float(getattr(self, field)))
        if not 0.0 <= self.rho <= 1.0:
            raise ValueError(f"FlowSpec.rho (rho) must lie in [0, 1], got {self.rho}")
        if not self.eps > 0.0:
            raise ValueError(f"FlowSpec.eps must be > 0, got {self.eps}")
        if not 0.0 <= self.p_drop < 1.0:
            raise ValueError(f"FlowSpec.p_drop must lie in [0, 1), got {self.p_drop}")

    @classmethod
    def from_config(cls, flow_cfg) -> "FlowSpec":
        """From the `config.flow` group."""
        return cls(coords=flow_cfg.coords, source=flow_cfg.source, objective=flow_cfg.objective,
                   rho=flow_cfg.rho, eps=flow_cfg.eps, time_sampling=flow_cfg.time_sampling,
                   p_drop=flow_cfg.p_drop)


def check_power(power, horizon: int, action_dim: int, name: str = "power") -> None:
    """power must be [H, D]; concrete numpy values must also be finite and >= 0."""
    if tuple(np.shape(power)) != (horizon, action_dim):
        raise ValueError(f"{name} must have shape [H, D] = {(horizon, action_dim)}, "
                         f"got {tuple(np.shape(power))}")
    if isinstance(power, np.ndarray) and not (np.all(np.isfinite(power)) and np.all(power >= 0)):
        raise ValueError(f"{name} must be finite and >= 0")


def _check_chunk_shape(shape, name, min_ndim=3, max_ndim=3):
    shape = tuple(shape)
    if not min_ndim <= len(shape) <= max_ndim:
        want = "[B, H, D]" if min_ndim == max_ndim == 3 else "[..., H, D]"
        raise ValueError(f"{name} must be {want}, got shape {shape}")
    dct.check_horizon(shape[-2], f"{name} H (shape[-2])")
    return shape


def to_model_coords(a, spec: FlowSpec, smooth_mask):
    """[..., H, D] time coordinates -> model coordinates (DCT on smooth dims if coords == "dct")."""
    if spec.coords == "dct":
        return dct.to_freq(a, smooth_mask)
    dct.check_smooth_mask(smooth_mask, np.shape(a)[-1])
    return a


def from_model_coords(a, spec: FlowSpec, smooth_mask):
    """Inverse of `to_model_coords`."""
    if spec.coords == "dct":
        return dct.from_freq(a, smooth_mask)
    dct.check_smooth_mask(smooth_mask, np.shape(a)[-1])
    return a


def sample_time(rng, batch: int, schedule: str):
    """t [batch] float32 in the paper's convention (t = 0 source).

    "uniform": U(0, 1). "beta": pi0's schedule. openpi samples tau = Beta(1.5, 1) * 0.999 + 0.001
    with tau = 1 the NOISE end; in our convention t = 1 - tau, so t lies in [0, 0.999] and is
    concentrated towards the source (density ∝ (1 - t)^0.5).
    """
    _one_of("schedule", schedule, TIME_SAMPLINGS)
    if schedule == "uniform":
        return jax.random.uniform(rng, (batch,), jnp.float32)
    tau = jax.random.beta(rng, 1.5, 1.0, (batch,), jnp.float32) * 0.999 + 0.001
    return 1.0 - tau


def sample_source(rng, shape, power, spec: FlowSpec, smooth_mask):
    """z0 float32 of `shape` = [..., H, D] (e.g. [B, H, D], or [H, D] per example under vmap) in
    model coordinates.

    "white": N(0, I). "matched": sqrt(P[k, d]) eps on smooth dims (eq. colored_source), white on
    the others, so that E[z0²] = P and the path keeps its relative spectrum
    (eq. matched_path_spectrum).
    """
    *_, horizon, action_dim = _check_chunk_shape(shape, "shape", min_ndim=2, max_ndim=64)
    mask = dct.check_smooth_mask(smooth_mask, action_dim)
    check_power(power, horizon, action_dim)
    noise = jax.random.normal(rng, shape, jnp.float32)
    if spec.source == "white":
        return noise
    scale = jnp.where(mask, jnp.sqrt(jnp.asarray(power, jnp.float32)), 1.0)
    return noise * scale


def linear_path(z0, z1, t):
    """z0, z1 [..., H, D], t of the leading shape [...] (e.g. [B], or a scalar per example under
    vmap) -> (z_t, u), both [..., H, D]: z_t = (1 - t) z0 + t z1, u = z1 - z0."""
    if np.shape(z0) != np.shape(z1):
        raise ValueError(f"z0 and z1 shapes differ: {np.shape(z0)} vs {np.shape(z1)}")
    _check_chunk_shape(np.shape(z0), "z0", min_ndim=2, max_ndim=64)
    if tuple(np.shape(t)) != tuple(np.shape(z0)[:-2]):
        raise ValueError(f"t must have the leading shape of z0 {tuple(np.shape(z0)[:-2])}, "
                         f"got {tuple(np.shape(t))}")
    t = jnp.asarray(t)[..., None, None]
    return (1.0 - t) * z0 + t * z1, z1 - z0


def flow_loss(v_pred, u, power, log_scale, spec: FlowSpec, smooth_mask):
    """Velocity-regression loss -> (loss scalar float32, aux dict).

    v_pred, u: [B, H, D] model coordinates (v_pred may be bf16; the loss is computed in float32).
    power: P [H, D] of the model coordinates. log_scale: the learned s [H, D] (zero-init; ignored,
    may be None, for objective "mse"; its entries on non-smooth dims get zero gradient).

    "mse": mean over (B, H, D) of (v - u)².
    "adaptive": on smooth dims l̄ = (v - u)² / (P + eps)^rho (eq. psd_normalized_error) and the
    Kendall term ½ exp(-s) l̄ + ½ s (eq. adaptive_loss); non-smooth dims plain (v - u)².
    Normalisation: the sum over (h, d) of eq. adaptive_loss divided by H * D, averaged over the
    batch (= mean over all entries), so it is on the scale of the MSE at s = 0 (up to the ½).

    aux: "per_coef_mse" [H, D] (batch mean of raw (v - u)²), "per_coef_lbar" [H, D] (batch mean of
    l̄; raw (v - u)² where l̄ is not used), "per_coef_loss" [H, D] (batch mean of the summed terms)
    and "per_freq_loss" [H] (per_coef_loss averaged over d).
    """
    _, horizon, action_dim = _check_chunk_shape(np.shape(v_pred), "v_pred")
    if np.shape(u) != np.shape(v_pred):
        raise ValueError(f"u must have the shape of v_pred {np.shape(v_pred)}, got {np.shape(u)}")
    mask = dct.check_smooth_mask(smooth_mask, action_dim)
    check_power(power, horizon, action_dim)
    err2 = (jnp.asarray(v_pred, jnp.float32) - jnp.asarray(u, jnp.float32)) ** 2
    if spec.objective == "mse":
        lbar = term = err2
    else:
        if log_scale is None:
            raise ValueError("log_scale is required for objective 'adaptive'")
        if tuple(np.shape(log_scale)) != (horizon, action_dim):
            raise ValueError(f"log_scale must have shape [H, D] = {(horizon, action_dim)}, "
                             f"got {tuple(np.shape(log_scale))}")
        s = jnp.asarray(log_scale, jnp.float32)
        denom = (jnp.asarray(power, jnp.float32) + spec.eps) ** spec.rho
        lbar = jnp.where(mask, err2 / denom, err2)
        term = jnp.where(mask, 0.5 * jnp.exp(-s) * lbar + 0.5 * s, err2)
    per_coef_loss = term.mean(axis=0)
    aux = {"per_coef_mse": err2.mean(axis=0), "per_coef_lbar": lbar.mean(axis=0),
           "per_coef_loss": per_coef_loss, "per_freq_loss": per_coef_loss.mean(axis=-1)}
    return per_coef_loss.mean(), aux


def optimal_log_scale(lbar_mean):
    """s* = log E[l̄], the inner optimum of E[eq. adaptive_loss] for a fixed velocity field."""
    return jnp.log(lbar_mean)


def drop_mask(rng, batch: int, p_drop):
    """bool [batch]: True = replace the prefix by the learned null prefix (probability p_drop)."""
    if isinstance(p_drop, numbers.Real) and not 0.0 <= p_drop < 1.0:
        raise ValueError(f"p_drop must lie in [0, 1), got {p_drop}")
    return jax.random.bernoulli(rng, p_drop, (batch,))
