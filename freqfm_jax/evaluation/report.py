"""Evaluation results as JSON and a markdown table; episodes to GIF through sim/viewer.py."""
import json
import math
import os

import numpy as np


def _pct(x):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _num(x, fmt="{:.1f}"):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def _row(name, instruction, r):
    low, high = r["ci95"]
    return (f"| {name} | {instruction} | {_pct(r['success_rate'])} | "
            f"[{_pct(low)}, {_pct(high)}] | {r['successes']}/{r['episodes']} | "
            f"{_num(r['mean_jerk'])} | {_num(r['mean_length'])} |")


def markdown(summary: dict, title: str = "") -> str:
    """Task rows (instruction, success %, 95% Wilson CI, jerk, mean length), then suites, overall."""
    lines = [f"### {title}", ""] if title else []
    lines += ["| task | instruction | success % | 95% CI | n | jerk (rad/s^3) | mean length |",
              "|---|---|---|---|---|---|---|"]
    for r in summary["tasks"]:
        lines.append(_row(f"{r['suite']} {r['task_id']}", r["instruction"], r))
    for s, r in summary["suites"].items():
        lines.append(_row(f"**{s}**", "suite (pooled)", r))
    lines.append(_row("**overall**", "all episodes (pooled)", summary["overall"]))
    return "\n".join(lines) + "\n"


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.generic, np.ndarray)):
        return _plain(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def write(out_dir: str, result: dict, name: str = "results") -> dict:
    """result: {"summary": ..., "settings": ..., ...} -> out_dir/{name}.json and {name}.md."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {"json": os.path.join(out_dir, f"{name}.json"),
             "markdown": os.path.join(out_dir, f"{name}.md")}
    with open(paths["json"], "w") as f:
        json.dump(_plain(result), f, indent=2)
    text = markdown(result["summary"], result.get("title", ""))
    if "sweep" in result:
        text += "\n" + sweep_markdown(result["sweep"])
    with open(paths["markdown"], "w") as f:
        f.write(text)
    return paths


def sweep_markdown(sweep: dict) -> str:
    lines = ["### validation sweep", "", "| stage | lambda0 | beta | success % |", "|---|---|---|---|"]
    for stage in ("lambda0", "beta"):
        for r in sweep.get(stage, []):
            lines.append(f"| {stage} | {r['lambda0']:g} | {r['beta']:g} | "
                         f"{_pct(r['success_rate'])} |")
    lines.append(f"\nselected: lambda0 = {sweep['selected']['lambda0']:g}, "
                 f"beta = {sweep['selected']['beta']:g}")
    return "\n".join(lines) + "\n"


def write_videos(out_dir: str, videos, envs, fps: int = 20) -> list:
    """videos: Rollouts.videos ((scene, task_id, seed, qpos [T+1, nq]), ...) -> GIF paths."""
    from freqfm_jax.sim import viewer

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for scene, task_id, seed, qpos in videos:
        path = os.path.join(out_dir, f"task{task_id:02d}_seed{seed}.gif")
        viewer.render_episode(envs.get(scene).model, qpos, path, fps=fps)
        paths.append(path)
    return paths
