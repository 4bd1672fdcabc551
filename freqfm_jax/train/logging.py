"""Metrics to stdout (through tqdm) and to workdir/metrics.jsonl, one JSON object per line."""
import json
import os

import numpy as np

from freqfm_jax import embodiment


def _plain(value):
    value = np.asarray(value)
    return value.item() if value.ndim == 0 else value.tolist()


class MetricsLogger:
    def __init__(self, workdir: str, resume_from=None):
        """resume_from: the restored step; records logged after it (by the killed run) are
        dropped, so the file reads as one uninterrupted run."""
        os.makedirs(workdir, exist_ok=True)
        self.path = os.path.join(workdir, "metrics.jsonl")
        kept = []
        if resume_from is not None and os.path.exists(self.path):
            kept = [r for r in read_metrics(workdir) if r["step"] <= resume_from]
        self._file = open(self.path, "w")
        for record in kept:
            self._file.write(json.dumps(record) + "\n")

    def log(self, step: int, metrics: dict, progress=None) -> None:
        record = {"step": int(step), **{k: _plain(v) for k, v in metrics.items()}}
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if progress is not None:
            scalars = {k: f"{v:.4g}" for k, v in record.items()
                       if k != "step" and isinstance(v, float)}
            progress.set_postfix(scalars, refresh=False)

    def close(self) -> None:
        self._file.close()


def read_metrics(workdir: str) -> list[dict]:
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_metrics(records: list[dict], path, title: str = "training") -> None:
    """The run at a glance as a PNG: loss and grad norm against step; the per-frequency loss of
    the last record; the learned s[k, d] (eq. adaptive loss), averaged over the smooth dims d,
    per k against step."""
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
    for k in range(mean_s.shape[1]):
        s_ax.plot(steps, mean_s[:, k], color=f"C{k % 10}", label=f"k={k}")
    s_ax.set(xlabel="step", ylabel="learned s[k, d] (mean over smooth d)")
    s_ax.legend(fontsize=7, ncol=2)
    for ax in (loss_ax, grad_ax, freq_ax, s_ax):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png", dpi=100)
