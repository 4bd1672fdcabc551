"""Evaluation results as JSON and markdown tables (one run; comparisons over training seeds);
episodes to GIF with both cameras' images (sim/cameras.py)."""
import json
import math
import os

import numpy as np

from freqfm_jax import files, provenance
from freqfm_jax.evaluation import metrics


def _pct(x):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _num(x, fmt="{:.1f}"):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def row_jerk(row: dict, measure: str):
    """A summary row's mean jerk of `measure` (metrics.JERK_MEASURES): "mean_jerk_<measure>";
    rows written before the action jerk hold the joints' as "mean_jerk" and no action jerk
    (None)."""
    if measure not in metrics.JERK_MEASURES:
        raise ValueError(f"jerk measure must be one of {metrics.JERK_MEASURES}, got {measure!r}")
    key = f"mean_jerk_{measure}"
    if key in row:
        return row[key]
    return row.get("mean_jerk") if measure == "joint" else None


def _row(name, instruction, r):
    low, high = r["ci95"]
    return (f"| {name} | {instruction} | {_pct(r['success_rate'])} | "
            f"[{_pct(low)}, {_pct(high)}] | {r['successes']}/{r['episodes']} | "
            f"{_num(row_jerk(r, 'action'), '{:.4g}')} | {_num(row_jerk(r, 'joint'))} | "
            f"{_num(r['mean_length'])} |")


def markdown(summary: dict, title: str = "") -> str:
    """Task rows (instruction, success %, 95% Wilson CI, action and joint jerk, mean length),
    then suites, overall."""
    lines = [f"### {title}", ""] if title else []
    lines += ["| task | instruction | success % | 95% CI | n | action jerk | "
              "joint jerk (rad/s^3) | mean length |",
              "|---|---|---|---|---|---|---|---|"]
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


def json_plain(x):
    """A JSON-safe copy: numpy to lists / scalars, nan -> None, inf -> "inf" (as write() does)."""
    return _plain(x)


def dumps(x, indent: int = 2, _level: int = 0) -> str:
    """json.dumps(json_plain(x), indent=indent), except that a list of scalars stays on one line:
    the per-episode columns would otherwise take a line per episode."""
    x = _plain(x) if _level == 0 else x
    pad, inner = " " * (indent * _level), " " * (indent * (_level + 1))
    if isinstance(x, dict) and x:
        items = [f"{inner}{json.dumps(k if isinstance(k, str) else json.dumps(k))}: "
                 f"{dumps(v, indent, _level + 1)}" for k, v in x.items()]  # keys as json.dump
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(x, list) and any(isinstance(v, (dict, list)) for v in x):
        items = [inner + dumps(v, indent, _level + 1) for v in x]
        return "[\n" + ",\n".join(items) + "\n" + pad + "]"
    return json.dumps(x, allow_nan=False)


def write(out_dir: str, result: dict, name: str = "results") -> dict:
    """result: {"summary": ..., "settings": ..., "episodes" (per-episode columns), ...} ->
    out_dir/{name}.json and {name}.md. The JSON also holds "provenance" (versions, device,
    commit, date): the result's own if it has one (taken when its run began), else
    provenance.record() now."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {"json": os.path.join(out_dir, f"{name}.json"),
             "markdown": os.path.join(out_dir, f"{name}.md")}
    files.write_atomic(paths["json"], dumps(
        {**result, "provenance": result.get("provenance") or provenance.record()}))
    text = markdown(result["summary"], result.get("title", ""))
    if "sweep" in result:
        text += "\n" + sweep_markdown(result["sweep"])
    if result.get("sampler"):
        text += "\n" + sampler_markdown(result["sampler"])
    with open(paths["markdown"], "w") as f:
        f.write(text)
    return paths


def sampler_markdown(sampler: dict) -> str:
    """metrics.sampler_diagnostics as a table, one column per frequency k."""
    k = range(len(sampler["clip_rate"]))
    rows = [("clip rate (γ_k < 1) %", [_pct(x) for x in sampler["clip_rate"]]),
            ("mean ‖w0_k‖_{M_k⁻¹}", [_num(x, "{:.3g}") for x in sampler["w0_norm_minv"]]),
            ("mean ‖w0_k‖_2", [_num(x, "{:.3g}") for x in sampler["w0_norm_l2"]])]
    if sampler.get("reference_radius"):
        rows.append(("R_k", [_num(x, "{:.3g}") for x in sampler["reference_radius"]]))
    lines = [f"### sampler diagnostics ({sampler['chunks']} chunks)", "",
             "| | " + " | ".join(f"k = {i}" for i in k) + " |",
             "|---|" + "---|" * len(k)]
    lines += [f"| {name} | " + " | ".join(cells) + " |" for name, cells in rows]
    return "\n".join(lines) + "\n"


def sweep_markdown(sweep: dict) -> str:
    lines = ["### validation sweep", "", "| stage | lambda0 | beta | success % |", "|---|---|---|---|"]
    for stage in ("lambda0", "beta"):
        for r in sweep.get(stage, []):
            lines.append(f"| {stage} | {r['lambda0']:g} | {r['beta']:g} | "
                         f"{_pct(r['success_rate'])} |")
    lines.append(f"\nselected: lambda0 = {sweep['selected']['lambda0']:g}, "
                 f"beta = {sweep['selected']['beta']:g}")
    return "\n".join(lines) + "\n"


VIDEO_IMAGE_SIZE = 128  # px per camera for a state policy's videos (a pixel policy: its own)
VIDEO_SCALE = 2  # each camera image is shown at this many screen pixels per image pixel


def _caption(width: int, lines, colour, height: int):
    """A black band [height, width, 3] uint8 with `lines` of text in `colour`."""
    from PIL import Image, ImageDraw

    band = Image.new("RGB", (width, height))
    draw = ImageDraw.Draw(band)
    for i, line in enumerate(lines):
        draw.text((4, 2 + 12 * i), line, fill=colour)
    return np.asarray(band)


def _wrap(text: str, chars: int) -> list:
    lines, line = [], ""
    for word in text.split():
        if line and len(line) + 1 + len(word) > chars:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return lines + [line]


def episode_video(cams, qpos, task_id: int, success: bool, length: int) -> np.ndarray:
    """One recorded episode (qpos [T + 1, nq]) -> frames uint8 [length + 1, h, w, 3]: the images
    its cameras saw (sim/cameras.py, agentview then wrist, side by side, each pixel shown as
    VIDEO_SCALE x VIDEO_SCALE) above the task's instruction and, on every frame, the step and the
    episode's outcome."""
    from freqfm_jax.sim import perturb
    from freqfm_jax.sim import tasks as tasks_lib

    qpos = np.asarray(qpos)[:int(length) + 1]
    # the episode's presence at its start: its task's, and any distractor put on the table
    present = perturb.episode_presence(cams.scene, [task_id], qpos[:1])[0]
    images = cams.of_episode(qpos, present)  # [T, C, S, S, 3]
    images = images.repeat(VIDEO_SCALE, axis=2).repeat(VIDEO_SCALE, axis=3)
    steps, n_cams, size = images.shape[0], images.shape[1], images.shape[2]
    row = np.concatenate(list(images.transpose(1, 0, 2, 3, 4)), axis=2)  # [T, S, C * S, 3]
    width = n_cams * size
    instruction = _wrap(tasks_lib.instruction(task_id), width // 6)
    text = _caption(width, instruction, (255, 255, 255), height=12 * len(instruction) + 4)
    outcome = (f"success at step {length}" if success else f"failure after {length} steps")
    colour = (80, 220, 80) if success else (240, 80, 80)
    frames = []
    for t in range(steps):
        status = _wrap(f"task {task_id}, step {t}/{length}: {outcome}", width // 6)
        frames.append(np.concatenate(
            [row[t], text, _caption(width, status, colour, height=12 * 2 + 4)], axis=0))
    return np.stack(frames)


def write_videos(out_dir: str, rollouts, image_size: int = VIDEO_IMAGE_SIZE,
                 fps: int = 20) -> list:
    """rollouts.videos ((scene, task_id, seed, qpos [T+1, nq]), ...) -> GIF paths, each showing
    both cameras' images (episode_video), rendered on device; no GL needed."""
    from freqfm_jax.sim import cameras as cameras_lib
    from freqfm_jax.sim import viewer

    os.makedirs(out_dir, exist_ok=True)
    cams, paths = {}, []
    for scene, task_id, seed, qpos in rollouts.videos:
        if scene not in cams:
            cams[scene] = cameras_lib.Cameras.of_scene(scene, int(image_size))
        at = np.flatnonzero((rollouts.task_id == task_id) & (rollouts.seed == seed))[0]
        frames = episode_video(cams[scene], qpos, task_id, bool(rollouts.success[at]),
                               int(rollouts.length[at]))
        path = os.path.join(out_dir, f"task{task_id:02d}_seed{seed}.gif")
        tmp = os.path.join(out_dir, f".task{task_id:02d}_seed{seed}.tmp.gif")
        os.replace(viewer.write_video(frames, tmp, fps=fps), path)  # no half-written GIF
        paths.append(path)
    return paths


# --- comparison tables over training seeds (scripts/paper_tables.py) --------------------------
# The inputs are metrics.summarize summaries (or the same read back from results.json, where nan
# became None), one per training seed of one evaluation.
AVG = "avg"  # the group of LIBERO's average: the mean of the suites' success rates


def group_row(summary: dict, group: str):
    """The row of `group` ("overall", AVG or a suite name) of a summary; None if absent. AVG's:
    {"success_rate": the mean of the suites' rates, "successes" / "episodes": pooled, "suites":
    their number, "ci95": metrics.mean_rate_interval's} (no jerk: LIBERO averages success);
    it equals "overall"'s rate when every suite has as many episodes."""
    if group == AVG:
        rows = list(summary["suites"].values())
        if not rows:
            return None
        rate, low, high = metrics.mean_rate_interval([r["successes"] for r in rows],
                                                     [r["episodes"] for r in rows])
        return {"success_rate": rate, "successes": sum(r["successes"] for r in rows),
                "episodes": sum(r["episodes"] for r in rows), "suites": len(rows),
                "ci95": [low, high]}
    return summary["overall"] if group == "overall" else summary["suites"].get(group)


def _suite_counts(summaries):
    """([successes], [episodes]) per suite pooled over the summaries (one per training seed), in
    the first summary's suite order: AVG's strata."""
    suites = list(summaries[0]["suites"])
    return ([sum(s["suites"][g]["successes"] for s in summaries) for g in suites],
            [sum(s["suites"][g]["episodes"] for s in summaries) for g in suites])


def _finite(x):
    return x is not None and not (isinstance(x, float) and math.isnan(x))


def _mean_sd(values):
    values = [float(v) for v in values if _finite(v)]
    if not values:
        return None, None
    mean = sum(values) / len(values)
    sd = float(np.std(values, ddof=1)) if len(values) > 1 else None
    return mean, sd


def seed_stats(summaries, group: str):
    """One evaluation of several training seeds -> {"success_rate": mean over seeds, "sd": sample
    sd over seeds (None for one seed), "per_seed": [rates], "successes" / "episodes": pooled
    counts, "ci95": Wilson interval of the pooled counts (AVG: metrics.mean_rate_interval of
    each suite's pooled counts), "seeds", and per jerk measure m
    (metrics.JERK_MEASURES) "mean_jerk_<m>" (mean over seeds), "jerk_<m>_sd",
    "per_seed_jerk_<m>"}; None if no summary has the group."""
    present = [(s, r) for s in summaries if (r := group_row(s, group)) is not None]
    if not present:
        return None
    rows = [r for _, r in present]
    rates = [r["success_rate"] for r in rows]
    k, n = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    if group == AVG:  # the mean of the suites' rates, each suite's counts pooled over seeds
        ci = metrics.mean_rate_interval(*_suite_counts([s for s, _ in present]))[1:]
    else:
        ci = metrics.wilson_interval(k, n)
    out = {"success_rate": sum(rates) / len(rates), "sd": _mean_sd(rates)[1], "per_seed": rates,
           "successes": k, "episodes": n, "ci95": list(ci), "seeds": len(rows)}
    for m in metrics.JERK_MEASURES:
        jerks = [row_jerk(r, m) for r in rows]
        out[f"mean_jerk_{m}"], out[f"jerk_{m}_sd"] = _mean_sd(jerks)
        out[f"per_seed_jerk_{m}"] = jerks
    return out


def paired_delta(summaries_a, summaries_b, group: str):
    """a - b in success rate, paired seed by seed (equal-length lists, same seed order):
    {"delta": mean of the per-seed differences, "sd" (None for one seed), "per_seed",
    "ci95": Newcombe interval of the pooled counts (metrics.difference_interval; AVG: of the
    suites' pooled counts, metrics.mean_rate_difference_interval)}; None if a pair lacks the
    group."""
    pairs = [(group_row(a, group), group_row(b, group)) for a, b in zip(summaries_a, summaries_b)]
    if not pairs or any(a is None or b is None for a, b in pairs):
        return None
    diffs = [a["success_rate"] - b["success_rate"] for a, b in pairs]
    if group == AVG:
        ci = metrics.mean_rate_difference_interval(*_suite_counts(summaries_a),
                                                   *_suite_counts(summaries_b))
    else:
        ci = metrics.difference_interval(sum(a["successes"] for a, _ in pairs),
                                         sum(a["episodes"] for a, _ in pairs),
                                         sum(b["successes"] for _, b in pairs),
                                         sum(b["episodes"] for _, b in pairs))
    return {"delta": sum(diffs) / len(diffs), "sd": _mean_sd(diffs)[1], "per_seed": diffs,
            "ci95": list(ci)}


def _stat_cell(value, sd, ci95, fmt) -> str:
    """fmt(value) [± fmt(sd)] [fmt(low), fmt(high)], all in percent."""
    spread = f" ± {100 * sd:.1f}" if sd is not None else ""
    low, high = ci95
    return f"{fmt(value)}{spread} [{fmt(low)}, {fmt(high)}]"


def rate_cell(stat) -> str:
    """"58.0 [44.2, 70.6]" (one seed) or "58.0 ± 3.1 [44.2, 70.6]" (mean ± sd over seeds)."""
    if stat is None:
        return "-"
    return _stat_cell(stat["success_rate"], stat.get("sd"), stat["ci95"], _pct)


def delta_cell(delta) -> str:
    """Percentage points with sign: "+2.6 [-1.0, 6.0]" or "+2.6 ± 1.1 [-1.0, 6.0]"."""
    if delta is None:
        return "-"
    return _stat_cell(delta["delta"], delta.get("sd"), delta["ci95"], lambda x: f"{100 * x:+.1f}")


def jerk_cell(stat, measure: str) -> str:
    """A seed_stats' mean jerk of `measure` [± sd over seeds], 4 significant digits."""
    if stat is None or not _finite(stat.get(f"mean_jerk_{measure}")):
        return "-"
    def num(x):  # 4 significant digits, no exponent for the large rad/s^3 of short runs
        return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.0f}"
    sd = stat.get(f"jerk_{measure}_sd")
    return f"{num(stat[f'mean_jerk_{measure}'])}{f' ± {num(sd)}' if sd is not None else ''}"


def markdown_table(header, rows) -> str:
    """header [str], rows [[str]] -> a GitHub markdown table (first column left-aligned)."""
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"
