"""Action statistics from one streaming pass: normalisation stats and the action spectrum P[k, d].

`P[k, d] = E[ã_{k,d}²]` is the raw second moment (not the variance, paper eq.
spectral_amplitude) of the DCT-II coefficients of NORMALISED training chunks. The normalisation is
only known after the pass, but it is a per-dim affine map `a_n = α a + c`, so

    C a_n = α (C a) + c (C 1)   =>   E[(C a_n)²] = α² E[(Ca)²] + 2 α c (C1)_k E[Ca] + c² (C1)_k²,

and accumulating E[Ca] and E[(Ca)²] (and E[a], E[a²] for the per-timestep counterpart) in
float64 recovers P of the normalised chunks exactly. The stats are stored with the dataset and
inside every checkpoint (JSON).

One module of ~420 lines: the statistics, their one estimator, their file format and their figure
(the paper's Figure 1) are one concept, read together whenever one of them changes.
"""
import dataclasses
import json
import math
import os

import jax
import numpy as np

from freqfm_jax import dct, files

NORMALIZATIONS = ("zscore", "quantile")
_NORM_EPS = 1e-6  # as openpi: std + 1e-6, q99 - q01 + 1e-6
_FORMAT = "freqfm_jax.DatasetStats"
_VERSION = 1
_NORM_FIELDS = ("mean", "std", "q01", "q99")


class NonFiniteStatsError(ValueError):
    """Statistics with a NaN or an infinity: every chunk normalised with them would be too."""


def _check_finite(value, name):
    bad = ~np.isfinite(value)
    if np.any(bad):
        raise NonFiniteStatsError(f"{name} holds a non-finite value ({value[bad].flat[0]}) at "
                                  f"{np.argwhere(bad)[0].tolist()}")


def _check_mode(mode, name="normalization"):
    if mode not in NORMALIZATIONS:
        raise ValueError(f"{name} must be one of {NORMALIZATIONS}, got {mode!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """Per-dim statistics of per-step vectors (actions or states), each numpy float32 [D]."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    def __post_init__(self):
        shape = None
        for field in _NORM_FIELDS:
            value = np.asarray(getattr(self, field), np.float32)
            if value.ndim != 1:
                raise ValueError(f"NormStats.{field} must be 1-D [D], got shape {value.shape}")
            if shape is not None and value.shape != shape:
                raise ValueError(f"NormStats.{field} has shape {value.shape}, expected {shape}")
            _check_finite(value, f"NormStats.{field}")
            shape = value.shape
            value.setflags(write=False)
            object.__setattr__(self, field, value)

    def __eq__(self, other):
        return isinstance(other, NormStats) and all(
            np.array_equal(getattr(self, f), getattr(other, f))
            for f in _NORM_FIELDS)

    __hash__ = None

    def _check_x(self, x, mode):
        _check_mode(mode, "mode")
        if np.ndim(x) < 1 or np.shape(x)[-1] != self.mean.shape[0]:
            raise ValueError(f"x must have shape [..., D={self.mean.shape[0]}], got {np.shape(x)}")

    def _denominator(self, mode: str) -> np.ndarray:
        # float32, shared by normalize and affine so that compute_stats' P describes exactly the
        # chunks that normalize produces.
        if mode == "zscore":
            return self.std + np.float32(_NORM_EPS)
        return self.q99 - self.q01 + np.float32(_NORM_EPS)

    def affine(self, mode: str):
        """(alpha, offset), float64 [D]: normalize(x) = alpha * x + offset (up to rounding)."""
        _check_mode(mode, "mode")
        denom = self._denominator(mode).astype(np.float64)
        if mode == "zscore":
            return 1.0 / denom, -self.mean.astype(np.float64) / denom
        return 2.0 / denom, -2.0 * self.q01.astype(np.float64) / denom - 1.0

    def normalize(self, x, mode: str):
        """[..., D] raw -> normalised. "zscore": (x - mean) / (std + 1e-6); "quantile": the affine
        map sending q01 -> -1 and q99 -> 1 (as pi05), NOT clipped so that moments transform
        exactly. numpy in -> numpy out; jax arrays (also inside jit) -> jax."""
        self._check_x(x, mode)
        if mode == "zscore":
            return (x - self.mean) / self._denominator(mode)
        return (x - self.q01) / self._denominator(mode) * 2.0 - 1.0

    def unnormalize(self, x, mode: str):
        """Inverse of `normalize`, [..., D] -> [..., D]."""
        self._check_x(x, mode)
        if mode == "zscore":
            return x * self._denominator(mode) + self.mean
        return (x + 1.0) * 0.5 * self._denominator(mode) + self.q01

    def to_dict(self):
        return {f: getattr(self, f).tolist() for f in _NORM_FIELDS}

    @classmethod
    def from_dict(cls, d):
        return cls(**{f: np.asarray(d[f], np.float32) for f in _NORM_FIELDS})



def _unflatten_norm_stats(_, leaves):
    # Inside jit the leaves are tracers: bypass __post_init__'s numpy conversion.
    stats = object.__new__(NormStats)
    for field, value in zip(_NORM_FIELDS, leaves):
        object.__setattr__(stats, field, value)
    return stats


# A pytree, so that jitted programs take the statistics as traced arguments: programs of bundles
# that differ only in their statistics are one compiled program.
jax.tree_util.register_pytree_node(
    NormStats, lambda s: (tuple(getattr(s, f) for f in _NORM_FIELDS), None),
    _unflatten_norm_stats)


@dataclasses.dataclass(frozen=True, eq=False)
class DatasetStats:
    """Everything the flow stages and the data pipeline need about the training data.

    action / state: per-step normalisation stats. power_freq: float64 [H, D], P[k, d] of the DCT-II
    coefficients of normalised chunks (all D dims computed; only smooth dims are used).
    power_time: float64 [H, D], E[a_{h,d}²] of normalised chunks (the per-timestep counterpart used
    by the `time_components` control). smooth_mask: bool [D].
    """

    action: NormStats
    state: NormStats
    power_freq: np.ndarray
    power_time: np.ndarray
    smooth_mask: np.ndarray
    normalization: str
    num_chunks: int

    def __post_init__(self):
        _check_mode(self.normalization)
        for field in ("power_freq", "power_time"):
            value = np.asarray(getattr(self, field), np.float64)
            if value.ndim != 2:
                raise ValueError(f"DatasetStats.{field} must be [H, D], got shape {value.shape}")
            dct.check_horizon(value.shape[0], f"DatasetStats.{field}.shape[0] (H)")
            if value.shape[1] != self.action.mean.shape[0]:
                raise ValueError(f"DatasetStats.{field} has D={value.shape[1]} but action stats "
                                 f"have D={self.action.mean.shape[0]}")
            _check_finite(value, f"DatasetStats.{field}")
            value.setflags(write=False)
            object.__setattr__(self, field, value)
        if self.power_time.shape != self.power_freq.shape:
            raise ValueError("DatasetStats.power_time and power_freq shapes differ")
        mask = dct.check_smooth_mask(self.smooth_mask, self.power_freq.shape[1],
                                     "DatasetStats.smooth_mask").copy()
        mask.setflags(write=False)
        object.__setattr__(self, "smooth_mask", mask)
        object.__setattr__(self, "num_chunks", int(self.num_chunks))

    def __eq__(self, other):
        return isinstance(other, DatasetStats) and (
            self.action == other.action and self.state == other.state
            and np.array_equal(self.power_freq, other.power_freq)
            and np.array_equal(self.power_time, other.power_time)
            and np.array_equal(self.smooth_mask, other.smooth_mask)
            and self.normalization == other.normalization and self.num_chunks == other.num_chunks)

    __hash__ = None

    @property
    def horizon(self) -> int:
        return self.power_freq.shape[0]

    def coordinate_power(self, coords: str) -> np.ndarray:
        """The P [H, D] the flow stages use in the model's coordinates: power_freq for "dct",
        power_time for "time"."""
        if coords == "dct":
            return self.power_freq
        if coords == "time":
            return self.power_time
        raise ValueError(f"coords must be 'dct' or 'time', got {coords!r}")

    def dynamic_range_decades(self) -> float:
        """log10(max P / min P) of power_freq over smooth dims (inf if some P is 0)."""
        p = self.power_freq[:, self.smooth_mask]
        if p.size == 0:
            raise ValueError("smooth_mask selects no dims: no dynamic range")
        lo, hi = float(p.min()), float(p.max())
        if lo <= 0:
            return math.inf
        return math.log10(hi / lo)

    def to_json(self) -> str:
        return json.dumps({
            "format": _FORMAT, "version": _VERSION,
            "action": self.action.to_dict(), "state": self.state.to_dict(),
            "power_freq": self.power_freq.tolist(), "power_time": self.power_time.tolist(),
            "smooth_mask": self.smooth_mask.tolist(), "normalization": self.normalization,
            "num_chunks": self.num_chunks})

    @classmethod
    def from_json(cls, s: str) -> "DatasetStats":
        d = json.loads(s)
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise ValueError(f"not a {_FORMAT} JSON document (format="
                             f"{d.get('format') if isinstance(d, dict) else None!r})")
        groups = {}
        for group in ("action", "state"):
            try:
                groups[group] = NormStats.from_dict(d[group])
            except NonFiniteStatsError as e:  # name the group: action or state
                raise NonFiniteStatsError(f"DatasetStats.{group}: {e}") from None
        return cls(action=groups["action"], state=groups["state"],
                   power_freq=np.asarray(d["power_freq"], np.float64),
                   power_time=np.asarray(d["power_time"], np.float64),
                   smooth_mask=np.asarray(d["smooth_mask"], bool),
                   normalization=d["normalization"], num_chunks=d["num_chunks"])

    def save(self, path) -> None:
        """Atomic: a reader (or a kill) never sees half a file."""
        files.write_atomic(path, self.to_json())

    @classmethod
    def load(cls, path) -> "DatasetStats":
        """The statistics saved at `path`; errors (unreadable, not statistics, non-finite
        values) name the file (NonFiniteStatsError for the last)."""
        path = os.fspath(path)
        with open(path) as f:
            text = f.read()
        try:
            return cls.from_json(text)
        except NonFiniteStatsError as e:
            raise NonFiniteStatsError(f"statistics file {path}: {e}") from None
        except (ValueError, KeyError, TypeError) as e:  # JSONDecodeError is a ValueError
            raise ValueError(f"statistics file {path}: not readable statistics "
                             f"({type(e).__name__}: {e})") from None


class _Moments:
    """Mergeable float64 (count, mean, M2) per dim (Chan et al. parallel update)."""

    def __init__(self):
        self.n, self.mean, self.m2 = 0, None, None

    def update(self, x):  # x [n, D] float64
        nb = x.shape[0]
        mb = x.mean(axis=0)
        m2b = ((x - mb) ** 2).sum(axis=0)
        if self.n == 0:
            self.n, self.mean, self.m2 = nb, mb, m2b
            return
        n = self.n + nb
        delta = mb - self.mean
        self.mean = self.mean + delta * nb / n
        self.m2 = self.m2 + m2b + delta ** 2 * self.n * nb / n
        self.n = n

    def std(self):
        return np.sqrt(self.m2 / self.n)  # population std


class _Reservoir:
    """Uniform row sample of bounded size (Vitter's algorithm R, vectorised per batch)."""

    def __init__(self, capacity, rng):
        self.capacity, self.rng, self.seen = capacity, rng, 0
        self.buffer = None

    def update(self, x):  # x [n, D]
        x = np.asarray(x, np.float32)
        if self.buffer is None:
            self.buffer = np.empty((self.capacity, x.shape[1]), np.float32)
        fill = min(self.capacity - min(self.seen, self.capacity), x.shape[0])
        if fill > 0:
            self.buffer[self.seen:self.seen + fill] = x[:fill]
        rest = x[fill:]
        if rest.shape[0]:
            index = self.seen + fill + np.arange(rest.shape[0])  # global index of each row
            slot = (self.rng.random(rest.shape[0]) * (index + 1)).astype(np.int64)
            keep = slot < self.capacity
            # Repeated slots: numpy assigns in order, the last row wins, as sequential algorithm R.
            self.buffer[slot[keep]] = rest[keep]
        self.seen += x.shape[0]

    def sample(self):
        return self.buffer[:min(self.seen, self.capacity)]


def _norm_stats(moments: _Moments, reservoir: _Reservoir) -> NormStats:
    q01, q99 = np.quantile(reservoir.sample().astype(np.float64), [0.01, 0.99], axis=0)
    return NormStats(mean=moments.mean, std=moments.std(), q01=q01, q99=q99)


def compute_stats(batches, smooth_mask, normalization: str, horizon: int, *,
                  max_quantile_samples: int = 1_000_000, seed: int = 0) -> DatasetStats:
    """One streaming pass over `batches`, an iterable of dicts {"actions": [n, H, D] raw chunks,
    "state": [n, S] raw states}.

    Per-step stats use the FIRST action of every chunk (with one chunk per episode step, every
    recorded action counts once, instead of being weighted by how many chunks overlap it) and the
    state of every chunk. mean / std are exact (float64 mergeable moments). q01 / q99 are exact
    while at most `max_quantile_samples` chunks are seen; beyond that they come from a seeded
    uniform reservoir sample of that many rows (rank error ~ sqrt(q (1-q) / n) ~ 1e-4), which keeps
    memory bounded at 4 (D + S) bytes per kept row. P and power_time use all H steps of every chunk
    and are exact (see the module docstring).
    """
    _check_mode(normalization)
    horizon = dct.check_horizon(horizon)
    if max_quantile_samples < 1:
        raise ValueError(f"max_quantile_samples must be >= 1, got {max_quantile_samples}")
    rng = np.random.default_rng(seed)
    act_moments, state_moments = _Moments(), _Moments()
    act_res = _Reservoir(max_quantile_samples, rng)
    state_res = _Reservoir(max_quantile_samples, rng)
    mask = shift = None
    n_total, action_dim, state_dim = 0, None, None
    sums = {}
    for i, batch in enumerate(batches):
        actions = np.asarray(batch["actions"], np.float64)
        state = np.asarray(batch["state"], np.float64)
        if actions.ndim != 3 or actions.shape[1] != horizon:
            raise ValueError(f"batch {i}: actions must be [n, H={horizon}, D], got {actions.shape}")
        if state.ndim != 2 or state.shape[0] != actions.shape[0]:
            raise ValueError(
                f"batch {i}: state must be [n={actions.shape[0]}, S], got {state.shape}")
        if action_dim is None:
            action_dim, state_dim = actions.shape[2], state.shape[1]
            mask = dct.check_smooth_mask(smooth_mask, action_dim)
        elif actions.shape[2] != action_dim or state.shape[1] != state_dim:
            raise ValueError(f"batch {i}: D or S differ from the first batch "
                             f"({actions.shape[2]}, {state.shape[1]} vs {action_dim}, {state_dim})")
        if actions.shape[0] == 0:
            continue
        for name, array in (("actions", actions), ("state", state)):
            if not np.all(np.isfinite(array)):
                raise NonFiniteStatsError(f"batch {i}: {name} hold a non-finite value at "
                                          f"{np.argwhere(~np.isfinite(array))[0].tolist()}")
        if shift is None:
            # A provisional per-dim offset keeps the raw sums well conditioned when |mean| >> std.
            shift = actions[:, 0].mean(axis=0)
            sums = {k: np.zeros((horizon, action_dim)) for k in ("ca", "ca2", "a", "a2")}
        centred = actions - shift
        coeffs = dct.to_freq(centred, np.ones(action_dim, bool))  # all D dims
        sums["ca"] += coeffs.sum(axis=0)
        sums["ca2"] += (coeffs ** 2).sum(axis=0)
        sums["a"] += centred.sum(axis=0)
        sums["a2"] += (centred ** 2).sum(axis=0)
        act_moments.update(actions[:, 0])
        state_moments.update(state)
        act_res.update(actions[:, 0])
        state_res.update(state)
        n_total += actions.shape[0]
    if n_total == 0:
        raise ValueError("no training chunks: compute_stats got an empty iterable of batches")

    action_stats = _norm_stats(act_moments, act_res)
    state_stats = _norm_stats(state_moments, state_res)
    alpha, offset = action_stats.affine(normalization)
    offset = offset + alpha * shift  # normalised = alpha * (a - shift) + offset
    ones_freq = dct.dct_matrix(horizon).sum(axis=1)[:, None]  # (C 1)_k, [H, 1]
    mean = {k: v / n_total for k, v in sums.items()}
    power_freq = (alpha ** 2 * mean["ca2"] + 2 * alpha * offset * ones_freq * mean["ca"]
                  + offset ** 2 * ones_freq ** 2)
    power_time = alpha ** 2 * mean["a2"] + 2 * alpha * offset * mean["a"] + offset ** 2
    return DatasetStats(action=action_stats, state=state_stats,
                        power_freq=np.maximum(power_freq, 0.0),  # rounding can give -1e-17
                        power_time=np.maximum(power_time, 0.0), smooth_mask=mask,
                        normalization=normalization, num_chunks=n_total)


def plot_spectrum(stats: DatasetStats, path, title: str = "Action spectrum") -> None:
    """The paper's Figure 1 as a PNG: top, log10 P[k, d] / max P over smooth dims (dynamic range in
    decades in the title); bottom, the aggregate P_k / P_0 with P_k = Σ_{smooth d} P[k, d]."""
    # Imported here: only the plots need matplotlib, and it is slow to import.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    p = stats.power_freq[:, stats.smooth_mask]
    if p.size == 0:
        raise ValueError("stats.smooth_mask selects no dims: nothing to plot")
    tiny = np.finfo(np.float64).tiny
    rel = np.log10(np.maximum(p / max(p.max(), tiny), tiny))
    aggregate = p.sum(axis=1)
    ks = np.arange(p.shape[0])

    fig = Figure(figsize=(6.0, 6.5))
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, gridspec_kw={"height_ratios": [3, 2]})
    image = top.imshow(rel, aspect="auto", origin="lower", cmap="viridis")
    fig.colorbar(image, ax=top, label="log10 P[k,d] / max P")
    top.set_xlabel("smooth action dim d")
    top.set_ylabel("frequency k")
    top.set_xticks(np.arange(p.shape[1]), [str(d) for d in np.flatnonzero(stats.smooth_mask)])
    top.set_title(f"{title}: dynamic range {stats.dynamic_range_decades():.2f} decades")
    bottom.semilogy(ks, np.maximum(aggregate / max(aggregate[0], tiny), tiny), "o-")
    bottom.set_xlabel("frequency k")
    bottom.set_ylabel("P_k / P_0")
    bottom.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png", dpi=100)
