"""Metrics to stdout (through tqdm) and to workdir/metrics.jsonl, one JSON object per line.

The file is strict JSON: a non-finite value is written as the string "nan", "inf" or "-inf"
(`read_metrics` turns those back into floats). A record is complete when its newline is written:
a line torn by a kill is the last one, and `read_metrics` skips it; a resumed run rewrites the
file without it (atomically, so a kill then loses nothing).
"""
import json
import math
import os
import warnings

import numpy as np

from freqfm_jax import embodiment, files

FILE = "metrics.jsonl"
_NON_FINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


def _plain(value):
    value = np.asarray(value)
    return _finite_json(value.item() if value.ndim == 0 else value.tolist())


def _finite_json(value):
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, list):
        return [_finite_json(v) for v in value]
    return value


def _from_json(value):
    if isinstance(value, str):
        return _NON_FINITE.get(value, value)
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


class MetricsLogger:
    def __init__(self, workdir: str, resume_from=None):
        """resume_from: the restored step; records logged after it (by the killed run) are
        dropped, so the file reads as one uninterrupted run."""
        os.makedirs(workdir, exist_ok=True)
        self.path = os.path.join(workdir, FILE)
        if resume_from is not None and os.path.exists(self.path):
            kept = [r for r in read_metrics(workdir) if r["step"] <= resume_from]
            files.write_atomic(self.path, "".join(_dumps(r) + "\n" for r in kept))
            self._file = open(self.path, "a")
        else:
            self._file = open(self.path, "w")

    def log(self, step: int, metrics: dict, progress=None) -> None:
        record = {"step": int(step), **{k: _plain(v) for k, v in metrics.items()}}
        self._file.write(_dumps(record) + "\n")
        self._file.flush()
        if progress is not None:
            scalars = {k: f"{v:.4g}" for k, v in record.items()
                       if k != "step" and isinstance(v, float)}
            progress.set_postfix(scalars, refresh=False)

    def close(self) -> None:
        self._file.close()


def _dumps(record: dict) -> str:
    return json.dumps({k: _finite_json(v) for k, v in record.items()}, allow_nan=False)


def read_metrics(workdir: str) -> list[dict]:
    """The records of workdir/metrics.jsonl, non-finite values as floats. A torn last line (a
    kill mid-write) is skipped with a warning; a bad line before it is an error."""
    path = os.path.join(workdir, FILE)
    with open(path) as f:
        lines = f.read().split("\n")
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            if number == len(lines):  # no newline after it: the write never finished
                warnings.warn(f"{path}: skipping the torn last line {number} (a run killed "
                              "mid-write)", RuntimeWarning, stacklevel=2)
                continue
            raise ValueError(f"{path}, line {number}: not a JSON record ({line[:80]!r}); "
                             "remove the line (or the file) to continue") from None
        records.append({k: _from_json(v) for k, v in record.items()})
    return records


def plot_metrics(records: list[dict], path, title: str = "training") -> None:
    """The run at a glance as a PNG: loss and grad norm against step; the per-frequency loss of
    the last record; the learned s[k, d] (eq. adaptive loss), averaged over the smooth dims d,
    per k against step, beside its target log E[l_bar] (dotted)."""
    # Imported here: only the plots need matplotlib, and it is slow to import.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    train = [r for r in records if "loss" in r]
    if not train:
        raise ValueError("no training records (with 'loss') to plot")
    steps = np.array([r["step"] for r in train])
    fig = Figure(figsize=(10.0, 6.5))
    FigureCanvasAgg(fig)
    (loss_ax, grad_ax), (freq_ax, s_ax) = fig.subplots(2, 2)
    loss_ax.plot(steps, [r["loss"] for r in train])
    loss_ax.set(xlabel="step", ylabel="loss", title=title)
    grad_ax.semilogy(steps, [r["grad_norm"] for r in train])
    grad_ax.set(xlabel="step", ylabel="grad norm (before clipping)")
    per_freq = np.asarray(train[-1]["per_freq_loss"])
    freq_ax.plot(np.arange(per_freq.size), per_freq, "o-")
    freq_ax.set(xlabel="frequency k (horizon index if temporal)",
                ylabel=f"loss at step {int(steps[-1])}")
    log_scale = np.array([r["log_scale"] for r in train])  # [T, H, D]
    smooth = np.asarray(embodiment.SMOOTH_DIMS, bool)  # s of the gripper dim is never trained
    mean_s = log_scale[..., smooth].mean(axis=2)
    # Its target, the inner optimum s* = log E[l_bar] (eq. adaptive_loss), from the logged batch
    # means of l_bar; not drawn where s is not trained (the mse objective) or not logged.
    target = None
    if np.any(log_scale) and all("lbar" in r for r in train):
        lbar = np.array([r["lbar"] for r in train])  # [T, H, D]
        target = np.log(np.maximum(lbar[..., smooth], 1e-30)).mean(axis=2)
    for k in range(mean_s.shape[1]):
        s_ax.plot(steps, mean_s[:, k], color=f"C{k % 10}", label=f"k={k}")
        if target is not None:
            s_ax.plot(steps, target[:, k], color=f"C{k % 10}", ls=":", lw=1)
    s_ax.set(xlabel="step", ylabel="learned s[k, d] (mean over smooth d)",
             title=None if target is None else "dotted: log of the batch mean of l_bar")
    s_ax.legend(fontsize=7, ncol=2)
    for ax in (loss_ax, grad_ax, freq_ax, s_ax):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png", dpi=100)
