"""Robustness evaluation (LIBERO-Plus style): success per perturbation family and level.

    specs = check(perturb_spec, task_ids)               # before anything compiles
    result = evaluate(make_agent, task_ids, episodes, specs, envs=envs)
    paths = write(out, result)                          # results.{json,md}, robustness.png

Level 0 is the plain evaluation, run once: its summary and episodes are the result's own
"summary" and "episodes", as a plain evaluation's (so evaluation/paired.py pairs it), and each
family's level 0 is its rows of the tasks the family perturbs. Each (family, level) keeps its
summary and per-episode outcomes under result["robustness"][family]["levels"][level]. The
families, levels, magnitudes and instances are sim/perturb.py's. The image families need an agent
that sees images: `check` refuses one named for a state agent, and `evaluate` leaves them out of
"all" for it (result["families_left_out"], a note under the table). So it does with a family
that perturbs none of the tasks (result["families_inapplicable"]: distractors on tasks that park
no objects), which `check` refuses where it is named.

LIBERO-Plus's "Layout" family is two of ours: layout (the target displaced) and distractors
(parked objects put on the table), reported apart (docs/decisions.md, "Robustness
perturbations").
"""
import os

import numpy as np

from freqfm_jax import observation as observation_lib
from freqfm_jax.evaluation import metrics
from freqfm_jax.evaluation import report
from freqfm_jax.evaluation import rollout as rollout_lib
from freqfm_jax.sim import perturb

FIGURE = "robustness.png"


def left_out_families(spec: str, observation) -> list:
    """The image families (perturb.IMAGE_FAMILIES) of a --perturb spec that an agent of
    `observation` cannot meet: all of them unless it reads pixels (None: not known yet, none)."""
    if observation is None or observation_lib.uses_pixels(observation):
        return []
    return [f for f in dict.fromkeys(f for f, _ in perturb.check_spec(spec))
            if perturb.needs_pixels(f)]


def inapplicable_families(specs, task_ids) -> list:
    """The families of `specs` [(family, level)] that perturb none of task_ids (perturb.applies:
    layout where no target starts on the table, distractors where no task parks objects)."""
    return [f for f in dict.fromkeys(f for f, _ in specs)
            if not any(perturb.applies(f, int(t)) for t in task_ids)]


def check(spec: str, task_ids, observation=None) -> list:
    """A --perturb spec -> [(family, level)]; ValueError for a bad spec, a family named that
    perturbs none of task_ids, or an image family named for an agent of `observation`
    ("state", "pixels", "pixels+state"; the scripted expert's is "state"; None: not known yet)
    that sees no image. "all" keeps them: `evaluate` leaves them out, saying so."""
    specs = perturb.check_spec(spec)
    named = spec.strip().partition(":")[0] != "all"
    dropped = left_out_families(spec, observation)
    if dropped and named:
        raise ValueError(f"the {dropped[0]} perturbation changes camera images: a policy of "
                         f"observation {observation!r} sees none (image families need "
                         "model.observation pixels or pixels+state)")
    inapplicable = inapplicable_families(specs, task_ids)
    if inapplicable and named:
        raise ValueError(f"the {inapplicable[0]} perturbation applies to none of tasks "
                         f"{[int(t) for t in task_ids]}")
    return specs


def _level(rollouts, family, level, init_states):
    return {"magnitude": perturb.magnitude(family, level),
            "summary": metrics.summarize(rollouts),
            "episodes": metrics.episode_outcomes(rollouts, init_states=init_states)}


def evaluate(make_agent, task_ids, episodes: int, specs, split: str = "test", max_steps=None,
             envs=None, log=None, deterministic: bool = True, init_states: str = "registry",
             baseline=None, observation=None) -> dict:
    """rollout.evaluate at level 0 (or `baseline`, its Rollouts) and at each (family, level) of
    `specs` -> {"summary", "episodes" (level 0's), "robustness": {family: {"task_ids",
    "left_out", "levels": {"0".."5": {"magnitude", "summary", "episodes"(, "instructions":
    {task id: the reworded text} for language)}}}}, "families_left_out": the image families
    of `specs` that an agent of `observation` (None: unknown, none left out) cannot meet, and
    "families_inapplicable": those that perturb none of task_ids ("all" on tasks without a
    parked object has no distractors), each left out with a log line}."""
    task_ids = [int(t) for t in task_ids]
    envs = envs or rollout_lib.EnvCache()
    log = log or (lambda *_: None)
    dropped = [] if observation is None or observation_lib.uses_pixels(observation) else list(
        dict.fromkeys(f for f, _ in specs if perturb.needs_pixels(f)))
    if dropped:
        log(f"[robustness] observation {observation!r} sees no camera image: the image families "
            f"{', '.join(dropped)} are left out (state families only)")
        specs = [(f, lv) for f, lv in specs if f not in dropped]
    inapplicable = inapplicable_families(specs, task_ids)
    if inapplicable:
        log(f"[robustness] {', '.join(inapplicable)} perturb none of tasks {task_ids}: left out")
        specs = [(f, lv) for f, lv in specs if f not in inapplicable]
    common = dict(split=split, max_steps=max_steps, envs=envs, log=log,
                  deterministic=deterministic, init_states=init_states)
    if baseline is None:
        baseline = rollout_lib.evaluate(make_agent, task_ids, episodes, **common)
    out = {"summary": metrics.summarize(baseline),
           "episodes": metrics.episode_outcomes(baseline, init_states=init_states),
           "robustness": {}, "families_left_out": dropped,
           "families_inapplicable": inapplicable}
    for family in dict.fromkeys(f for f, _ in specs):
        ids = [t for t in task_ids if perturb.applies(family, t)]
        keep = np.isin(baseline.task_id, ids)
        levels = {"0": _level(rollout_lib.select(baseline, keep), family, 0, init_states)}
        for f, level in specs:
            if f != family:
                continue
            log(f"[robustness] {family} level {level}: {perturb.magnitude(family, level)}")
            r = rollout_lib.evaluate(make_agent, ids, episodes, perturbation=(family, level),
                                     **common)
            levels[str(level)] = _level(r, family, level, init_states)
            if family == "language":  # what the policy was told, per task
                texts = perturb.instructions(level)
                levels[str(level)]["instructions"] = {str(t): texts[t] for t in ids}
        out["robustness"][family] = {"task_ids": ids,
                                     "left_out": [t for t in task_ids if t not in ids],
                                     "levels": levels}
    return out


def _cell(row):
    return f"{100 * row['success_rate']:.1f} ({row['successes']}/{row['episodes']})"


def _magnitude_text(mag):
    return ", ".join(f"{k} {v:g}" for k, v in mag.items())


# Why a family leaves tasks out (perturb.applies), for the table's notes.
LEFT_OUT_REASON = {"layout": "perturb.layout_target: no target starting on the table",
                   "distractors": "perturb.parked_objects: no parked object"}


def markdown(robustness: dict, families_left_out=(), families_inapplicable=()) -> str:
    """One table: a row per family (and per suite of it), success % (successes / episodes) per
    level, then the magnitudes of each level; a note per family left out, or that leaves tasks
    out."""
    levels = sorted({int(lv) for fam in robustness.values() for lv in fam["levels"]})
    head = "| family | " + " | ".join(f"level {lv}" for lv in levels) + " |"
    lines = ["### Robustness (success %, by perturbation level)", "", head,
             "|---|" + "---|" * len(levels)]
    for family, entry in robustness.items():
        lv = entry["levels"]
        rows = [(f"**{family}**", lambda s: s["overall"])]
        rows += [(f"{family} {suite}", lambda s, suite=suite: s["suites"][suite])
                 for suite in lv["0"]["summary"]["suites"]]
        for name, pick in rows:
            cells = [_cell(pick(lv[str(k)]["summary"])) if str(k) in lv else "-" for k in levels]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "| family | " + " | ".join(f"level {lv}" for lv in levels) + " |",
              "|---|" + "---|" * len(levels)]
    for family, entry in robustness.items():
        cells = [_magnitude_text(perturb.magnitude(family, k)) for k in levels]
        lines.append(f"| {family} | " + " | ".join(cells) + " |")
    notes = [f"- {family} leaves out tasks {e['left_out']} ({LEFT_OUT_REASON[family]})"
             for family, e in robustness.items() if e["left_out"]]
    if families_left_out:
        notes.append(f"- left out: {', '.join(families_left_out)} (image families; this agent "
                     "sees no camera image)")
    if families_inapplicable:
        notes.append(f"- left out: {', '.join(families_inapplicable)} (perturbs none of these "
                     "tasks)")
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


def figure(robustness: dict, path: str, title: str = "") -> str:
    """Success (overall, with its 95% Wilson interval) vs level, a line per family -> PNG."""
    # Imported here: only the figure needs matplotlib, and it is slow to import.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for family, entry in robustness.items():
        levels = sorted(int(k) for k in entry["levels"])
        rows = [entry["levels"][str(k)]["summary"]["overall"] for k in levels]
        rate = np.array([r["success_rate"] for r in rows]) * 100
        ci = np.array([r["ci95"] for r in rows]).T * 100
        # Wilson's bounds can miss 0% or 100% by a rounding error: no negative bar
        yerr = np.maximum(0.0, [rate - ci[0], ci[1] - rate])
        ax.errorbar(levels, rate, yerr=yerr, marker="o", capsize=3, label=family)
    ax.set_xlabel("perturbation level (0: none)")
    ax.set_ylabel("success %")
    ax.set_ylim(-2, 102)
    ax.set_xticks(range(perturb.LEVELS + 1))
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def write(out_dir: str, result: dict) -> dict:
    """report.write's results.{json,md} (the markdown with the robustness table after level 0's
    table) and the figure FIGURE beside them -> their paths."""
    paths = report.write(out_dir, result)
    with open(paths["markdown"], "a") as f:
        f.write("\n" + markdown(result["robustness"], result.get("families_left_out", ()),
                                 result.get("families_inapplicable", ())))
    paths["figure"] = figure(result["robustness"], os.path.join(out_dir, FIGURE),
                             result.get("title", ""))
    return paths
