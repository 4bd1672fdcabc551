"""Metrics to stdout (through tqdm) and to workdir/metrics.jsonl, one JSON object per line."""
import json
import os

import numpy as np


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
