"""The tables as markdown (main.md, ablations.md, jerk.md, sweep.md, robustness.md), the sweep
and the robustness levels as figures (sweep.png, robustness.png), and results.json: every output
file of a record, rewritten after each finished run."""
import json
import os

import numpy as np

from freqfm_jax import files
from freqfm_jax.evaluation import report, robustness
from freqfm_jax.paper.plan import METHOD, REFERENCE
from freqfm_jax.paper import tables as tables_lib
from freqfm_jax.paper.tables import compute_tables

BACKBONE_LABELS = {"pi0": "π0", "pi05": "π0.5"}
# ablations.md rows in the paper's order (Table framework_ablation); {bb} is the backbone label.
ABLATION_LABELS = {
    "temporal": "{bb} (Temporal FM)",
    "time_components": "&emsp;+ Time-Domain Components",
    "freqfm": "FreqFM",
    "no_source": "&emsp;w/o Matched Source",
    "no_objective": "&emsp;w/o Adaptive Objective",
    "no_budget": "&emsp;w/o Transport Budget",
}


def _scale_text(scales, key):
    """'1' or '1, 2 (seeds 0, 1)' for one of lambda0 / beta."""
    values = [f"{s[key]:g}" if isinstance(s[key], (int, float)) else str(s[key]) for s in scales]
    if not values:
        return "?"
    if len(set(values)) == 1:
        return values[0]
    return f"{', '.join(values)} (seeds {', '.join(str(s['seed']) for s in scales)})"


def _header(record, title):
    plan, sel = record["plan"], record["plan"]["selection"]
    done = sum(1 for r in record["runs"].values() if r.get("evals"))
    git = record["git"]
    max_steps = f" (at most {sel['max_steps']} agent steps)" if sel["max_steps"] else ""
    # Runs finished by other commands (earlier calls, or all of them under --tables_only).
    others = {json.dumps(m, sort_keys=True): m for r in record["runs"].values()
              if (m := r.get("made_by")) and m["command"] != record["command"]}
    made = [f"runs made by `{m['command']}` (commit {m['commit'][:12]}, {m['date']})"
            for m in others.values()]
    if any(not r.get("made_by") for r in record["runs"].values()):
        made.append("some runs record no command (finished before runs recorded theirs)")
    lines = [f"`{record['command']}`", "", *[f"- {m}" for m in made], *([""] if made else []),
             (f"commit {git['commit'][:12]}{' (uncommitted changes)' if git['dirty'] else ''} · "
             f"{record['date']} · seeds {', '.join(map(str, plan['seeds']))} · "
             f"{plan['steps']} train steps · {sel['split']} split, "
             f"{sel['episodes_per_task']} episodes per task of tasks "
             f"{', '.join(map(str, sel['task_ids']))}{max_steps} · "
             f"{done}/{record['plan']['num_runs']} runs finished"), "", f"# {title}", "", ""]
    return "\n".join(lines)


def _group_label(g):
    return {"overall": "Overall", report.AVG: "Avg"}.get(g, g.capitalize())


GROUPS_TEXT = (
    "Columns: LIBERO's suites in its order (Long: LIBERO-10); Avg: LIBERO's average, the mean of "
    "the suites' success rates, as LIBERO's tables report it (its interval: Wilson's at the "
    "stratified mean's effective sample size, metrics.mean_rate_interval); Overall: the pooled "
    "episodes, i.e. the suites weighted by their episode counts. The two are the same number when "
    "every suite has as many episodes (whole suites of ten tasks) and differ when the counts "
    "differ (a --tasks selection covering part of a suite).")


MAIN_LEGEND = (
    "Success rate (%) [95% Wilson interval of the pooled episodes]; with several training seeds "
    "the mean ± sample sd over seeds. Δ: {method} − {ref} in percentage points (mean ± sd over "
    "seeds of the per-seed difference when several); {interval} † the paired temporal Flow "
    "Matching baseline: same architecture, data, optimizer, training budget and evaluation "
    "protocol. Each policy is evaluated with its variant's own guidance (in parentheses); "
    "{scales}.\n")
PAIRED_TEXT = (
    "[95% paired bootstrap interval: both policies on identical initial states, tasks resampled, "
    "then episodes within each task and training seed, pooled over seeds; conservative where "
    "episode noise dominates the task-to-task variation; results.json's ci95_fixed_tasks keeps "
    "the tasks]. McNemar p: exact "
    "two-sided test on the discordant pairs (a succeeds where b fails / the reverse, pooled over "
    "seeds). MDE: the smallest difference detectable at two-sided α = 0.05 with power 0.8 "
    "(evaluation/paired.py: McNemar's approximation at the observed discordant rate; in "
    "parentheses the same from the clustered bootstrap's standard error).")
SUITE_MEAN_TEXT = (
    "Avg's Δ: the mean of the suites' paired differences, its interval a stratified paired "
    "bootstrap (each suite's tasks resampled within the suite, then its episodes; the suites' "
    "replicates averaged), with no McNemar test or MDE (those test the pooled difference: "
    "Overall's).")
UNPAIRED_TEXT = (
    "‡ [95% Newcombe interval of the pooled episodes, unpaired]: these evaluations stored no "
    "per-episode outcomes, so they cannot be paired by initial state; no McNemar test, and the "
    "MDE assumes independent outcomes (discordant rate 2 p0 (1 − p0), p0 the reference's "
    "success rate).")


def _interval_text(deltas):
    """The legend's sentences for the interval kinds among `deltas`."""
    kinds = {d["interval"] for d in deltas if d is not None}
    text = [PAIRED_TEXT] if "paired bootstrap" in kinds else []
    text += [SUITE_MEAN_TEXT] if "paired bootstrap, suite mean" in kinds else []
    text += [UNPAIRED_TEXT] if "newcombe" in kinds else []
    return " ".join(text) or "[no comparison finished yet]."


def delta_cell(d):
    """report.delta_cell, with ‡ on an unpaired (Newcombe) interval."""
    return report.delta_cell(d) + ("‡" if d and d.get("interval") == "newcombe" else "")


def p_cell(d):
    """"0.031 (12/4)": McNemar's exact p (a-only / b-only successes); "-" when unpaired."""
    if d is None or d.get("p_mcnemar") is None:
        return "-"
    p = d["p_mcnemar"]
    return f"{'<0.001' if p < 0.001 else f'{p:.3f}'} ({d['discordant'][0]}/{d['discordant'][1]})"


def mde_cell(d):
    """"4.1 (5.0)": MDE in percentage points (McNemar approximation (clustered bootstrap))."""
    if d is None or d.get("mde") is None:
        return "-"
    boot = f" ({100 * d['mde_bootstrap']:.1f})" if d.get("mde_bootstrap") is not None else ""
    return f"{100 * d['mde']:.1f}{boot}"


def mde_line(d, what):
    """The sentence under a table: its design and minimum detectable effect."""
    if d is None or d.get("mde") is None:
        return f"MDE ({what}): no finished comparison.\n"
    if d["interval"] == "newcombe":
        design = (f"{d['episodes']} episodes per policy over {d['seeds']} seed(s), independent "
                  "outcomes‡")
    else:
        design = (f"{d['pairs']} pairs = {d['tasks']} task(s) × {d['episodes_per_task']:g} "
                  f"episodes × {d['seeds']} seed(s), observed discordant rate "
                  f"{d['discordant_rate']:.3f}")
    return (f"MDE ({what}; α = 0.05 two-sided, power 0.8): {mde_cell(d)} points, for "
            f"{design}.\n")


def _scales_legend(record):
    if record["plan"].get("sweep"):
        return ("guided policies at the λ0, then β, each selected on the validation split "
                "(sweep.md)")
    s = record["sampling_of"].get(METHOD) or next(iter(record["sampling_of"].values()))
    return f"guidance scales λ0 = {s['lambda0']:g}, β = {s['beta']:g} as configured (no sweep)"


def main_markdown(record, tables):
    text = _header(record, "Success rate per suite: temporal Flow Matching vs FreqFM")
    groups = tables["groups"]
    for bb in record["plan"]["backbones"]:
        m, label = tables["main"][bb], BACKBONE_LABELS[bb]
        g_ref = record["guidance_of"].get(REFERENCE, "?")
        g_met = record["guidance_of"].get(METHOD, "?")
        rows = [[f"{label}† (temporal FM, {g_ref})"] + [report.rate_cell(m["rows"][REFERENCE][g])
                                                          for g in groups],
                [f"FreqFM ({label}, {g_met})"] + [report.rate_cell(m["rows"][METHOD][g])
                                                   for g in groups],
                ["**Δ**"] + [delta_cell(m["delta"][g]) for g in groups],
                ["McNemar p (FreqFM-only / temporal-only)"] + [p_cell(m["delta"][g])
                                                                for g in groups],
                ["MDE (points)"] + [mde_cell(m["delta"][g]) for g in groups]]
        text += f"## {label}\n\n" + report.markdown_table(
            ["Method"] + [_group_label(g) for g in groups], rows) + "\n"
        text += mde_line(m["delta"]["overall"], "overall, FreqFM vs temporal") + "\n"
    deltas = [tables["main"][bb]["delta"][g] for bb in record["plan"]["backbones"]
              for g in groups]
    return text + MAIN_LEGEND.format(method=METHOD, ref=REFERENCE, scales=_scales_legend(record),
                                     interval=_interval_text(deltas)) + _groups_text(groups)


def _groups_text(groups):
    """The legend's sentence on the columns when there is an Avg column."""
    return ("\n" + GROUPS_TEXT + "\n") if report.AVG in groups else ""


def ablations_markdown(record, tables):
    text = _header(record, "Ablations")
    groups = tables["groups"]
    all_deltas = []
    for bb in record["plan"]["backbones"]:
        label = BACKBONE_LABELS[bb]
        rows = []
        for v in sorted(record["plan"]["variants"],
                        key=lambda v: list(ABLATION_LABELS).index(v) if v in ABLATION_LABELS
                        else len(ABLATION_LABELS)):
            row = tables["ablations"][bb][v]
            deltas = [("—" if v == ref else delta_cell(row[f"delta_vs_{ref}"]))
                      for ref in (METHOD, REFERENCE)]
            # vs FreqFM for every variant, and FreqFM itself vs temporal
            ref = REFERENCE if v == METHOD else METHOD
            main_d = row[f"delta_vs_{ref}"]
            all_deltas += [row[f"delta_vs_{r}"] for r in (METHOD, REFERENCE)]
            rows.append([ABLATION_LABELS.get(v, v).format(bb=label),
                         record["guidance_of"].get(v, "?")]
                        + [report.rate_cell(row[g]) for g in groups] + deltas
                        + [p_cell(row[f"delta_vs_{r}"]) if v != r else "—"
                           for r in (METHOD, REFERENCE)]
                        + [mde_cell(main_d)])
        text += f"## {label}\n\n" + report.markdown_table(
            ["Variant", "guidance"] + [_group_label(g) for g in groups]
            + ["Δ vs FreqFM (overall)", "Δ vs temporal (overall)", "McNemar p vs FreqFM",
               "McNemar p vs temporal", "MDE vs FreqFM (points)"], rows) + "\n"
    return text + (
        "Success rate (%) [95% Wilson interval]; mean ± sd over seeds when several. Δ columns: "
        "percentage points of overall success, the variant minus the reference; "
        + _interval_text(all_deltas) + " MDE vs FreqFM: of each variant's comparison with "
        "FreqFM (FreqFM's own row: with temporal). "
        "Time-Domain Components: time coordinates with the per-timestep counterparts of all "
        "three stages; each w/o variant removes one component from FreqFM "
        "(config.VARIANT_SWITCHES);"
        " w/o Transport Budget is standard CFG, the β → ∞ limit of STB-CFG at the same λ0.\n"
        + _groups_text(groups))


def _rel_cell(x):
    return "-" if x is None else f"{100 * x:+.1f}%"


def _clip_cell(sampler, guidance):
    """The mean clip rate over k in %: "0 (no budget)" for standard CFG; "-" without
    diagnostics."""
    if guidance == "cfg":
        return "0 (no budget)"
    if not sampler or sampler.get("clip_rate_mean") is None:
        return "-"
    return f"{100 * sampler['clip_rate_mean']:.1f}"


def _ratio_cell(sampler):
    if not sampler or sampler.get("budget_ratio_mean") is None:
        return "-"
    return f"{sampler['budget_ratio_mean']:.3g}"


def _beta_text(beta):
    return "∞" if beta == "inf" or beta == float("inf") else f"{beta:g}"


JERK_LEGEND = (
    "Jerk, two measures per episode over the executed agent steps, then averaged over episodes "
    "(freqfm_jax/evaluation/metrics.py): **action jerk**, the paper's (its 0.442 under CFG -> "
    "0.193 under STB-CFG), the time average of ||Δ³a_t||₂ over the executed normalised actions "
    "a_t in LIBERO's [-1, 1] units (six arm dims, the gripper left out), per control step; "
    "**joint jerk**, the time average of ||Δ³q_t||₂ / dt³ over the commanded arm joint "
    "targets, in rad/s³. Mean ± sd over seeds when several. Clip rate: the fraction of "
    "(chunk × Euler step) solver evaluations with γ_k < 1 (eq. stb_scale), averaged over the "
    "frequencies k (standard CFG applies no budget); b/R: the mean over k of the mean "
    "||w0_k||_{M_k⁻¹} / R_k of the CFG residual (eqs. cfg_residual, reference_radius), the β "
    "below which STB-CFG clips on average. Success: % [95% Wilson interval]. Δ success: STB-CFG "
    "− CFG in percentage points; ")


def jerk_markdown(record, tables):
    text = _header(record, "Trajectory smoothness: standard CFG vs STB-CFG (the FreqFM policy)")
    groups = tables["groups"]
    deltas = []
    for bb in record["plan"]["backbones"]:
        j, label = tables["jerk"][bb], BACKBONE_LABELS[bb]
        lam, beta = _scale_text(j["scales"], "lambda0"), _scale_text(j["scales"], "beta")
        chosen = " (selected on the validation split)" if record["plan"].get("sweep") else ""
        rel, d = j["stb_vs_cfg_jerk"], j["stb_minus_cfg_success"]
        rows = [["Standard CFG (β → ∞)"] + [report.rate_cell(j["cfg"][g]) for g in groups]
                + [report.jerk_cell(j["cfg"]["overall"], "action"),
                   report.jerk_cell(j["cfg"]["overall"], "joint"), "—", "—",
                   _clip_cell(j.get("cfg_sampler"), "cfg"), _ratio_cell(j.get("cfg_sampler")),
                   "—", "—"],
                [f"STB-CFG (β = {beta})"]
                + [report.rate_cell(j["stb"][g]) for g in groups]
                + [report.jerk_cell(j["stb"]["overall"], "action"),
                   report.jerk_cell(j["stb"]["overall"], "joint"),
                   _rel_cell(rel["action"]), _rel_cell(rel["joint"]),
                   _clip_cell(j.get("stb_sampler"), "stb"), _ratio_cell(j.get("stb_sampler")),
                   delta_cell(d), p_cell(d)]]
        text += (f"## FreqFM ({label}), λ0 = {lam}{chosen}\n\n" + report.markdown_table(
            ["Guidance"] + [f"{_group_label(g)} success %" for g in groups]
            + ["Action jerk", "Joint jerk (rad/s³)", "Action jerk vs CFG", "Joint jerk vs CFG",
               "Clip rate %", "b/R", "Δ success vs CFG (overall)",
               "McNemar p (STB-only / CFG-only)"], rows) + "\n")
        text += mde_line(d, "overall success, STB-CFG vs CFG") + "\n"
        deltas.append(d)
        if j.get("study"):
            study_text, study_deltas = study_markdown(j["study"], label)
            text += study_text
            deltas += study_deltas
    study = any(tables["jerk"][bb].get("study") for bb in record["plan"]["backbones"])
    return text + (
        "One trained FreqFM policy per seed, evaluated on the same initial states under each "
        "guidance. " + JERK_LEGEND + _interval_text(deltas) + "\n"
        + (STUDY_LEGEND if study else "") + _groups_text(groups))


STUDY_LEGEND = (
    "\nThe study evaluates the policy on the evaluation split at every λ0 of the grid: standard "
    "CFG (β = ∞) and STB-CFG at each finite β (paper.plan.study_points); λ0 = 0 (conditional "
    "sampling, w0 = 0) and the scripted experts on the same initial states are the floors. "
    "**Comparable success** (◆, and the second table): at each λ0 the β of the lowest action "
    "jerk among those whose success is not significantly below standard CFG's at that λ0 (the "
    "upper end of the 95% paired interval of STB-CFG − CFG reaches 0); the rows are chosen on "
    "the evaluation split itself, so they describe the grid rather than select a setting. The "
    "paper gives neither grid: λ0 and β are \"selected on validation\" "
    "(freqfm_jax/evaluation/sweep.py: DEFAULT_LAMBDA0S, DEFAULT_BETAS).\n")


def study_markdown(study, label):
    """The jerk study of one backbone: the grid with its floors, the rows of comparable success,
    the per-frequency clip rate. -> (markdown, [the success deltas shown])."""
    points, matched = study["points"], study["matched"]
    chosen = {m["stb"] for m in matched if m["stb"] is not None}

    def cells(stat):
        o = stat["overall"] if stat else None
        return [report.rate_cell(o), report.jerk_cell(o, "action"), report.jerk_cell(o, "joint")]

    rows = []
    if study.get("expert"):
        rows.append(["Scripted expert (floor)", "—", "—"] + cells(study["expert"])
                    + ["—"] * 5)
    for i, p in enumerate(points):
        if p["lambda0"] == 0:
            name, lam = "Conditional, λ0 = 0 (floor)", "0"
        else:
            name = ("Standard CFG" if p["guidance"] == "cfg" else "STB-CFG") + (
                " ◆" if i in chosen else "")
            lam = f"{p['lambda0']:g}"
        rel, d = p["jerk_vs_cfg"], p["success_vs_cfg"]  # None on a CFG row: itself
        rows.append([name, lam, _beta_text(p["beta"])] + cells(p["stats"])
                    + [_rel_cell(rel["action"]) if rel else "—", delta_cell(d) if d else "—",
                       _clip_cell(p["sampler"], p["guidance"]) if p["lambda0"] else "—",
                       _ratio_cell(p["sampler"]) if p["lambda0"] else "—",
                       p_cell(d) if d else "—"])
    seeds = ", ".join(map(str, study["seeds"]))
    text = (f"### Jerk study, FreqFM ({label}): λ0 × β on the evaluation split "
            f"(seeds {seeds})\n\n" + report.markdown_table(
                ["Sampling", "λ0", "β", "Overall success %", "Action jerk",
                 "Joint jerk (rad/s³)", "Action jerk vs CFG", "Δ success vs CFG",
                 "Clip rate %", "b/R", "McNemar p"], rows) + "\n")
    match_rows = []
    for m in matched:
        c = points[m["cfg"]]
        s = points[m["stb"]] if m["stb"] is not None else None
        co, so = c["stats"]["overall"], s and s["stats"]["overall"]
        match_rows.append(
            [f"{m['lambda0']:g}", report.rate_cell(co), report.jerk_cell(co, "action"),
             report.jerk_cell(co, "joint"), "none" if s is None else _beta_text(s["beta"]),
             report.rate_cell(so), report.jerk_cell(so, "action"), report.jerk_cell(so, "joint"),
             _rel_cell(s and s["jerk_vs_cfg"]["action"]),
             _rel_cell(s and s["jerk_vs_cfg"]["joint"]),
             delta_cell(s["success_vs_cfg"]) if s else "-"])
    text += ("#### CFG against STB-CFG at comparable success\n\n" + report.markdown_table(
        ["λ0", "CFG success %", "CFG action jerk", "CFG joint jerk", "STB-CFG β",
         "STB-CFG success %", "STB-CFG action jerk", "STB-CFG joint jerk", "Action jerk change",
         "Joint jerk change", "Δ success"], match_rows) + "\n")
    guided = [p for p in points if p["lambda0"] > 0 and p["sampler"]]
    if guided:
        horizon = len(guided[0]["sampler"]["clip_rate"])
        clip_rows = []
        for p in guided:
            values = (p["sampler"]["clip_rate"] if p["guidance"] == "stb"
                      else p["sampler"].get("budget_ratio") or [None] * horizon)
            fmt = ((lambda x: "-" if x is None else f"{100 * x:.1f}") if p["guidance"] == "stb"
                   else (lambda x: "-" if x is None else f"{x:.3g}"))
            clip_rows.append([f"{p['lambda0']:g}", _beta_text(p["beta"]),
                              "clip rate %" if p["guidance"] == "stb" else "b_k / R_k"]
                             + [fmt(x) for x in values])
        text += ("#### Per frequency k: STB-CFG's clip rate, standard CFG's b_k / R_k\n\n"
                 + report.markdown_table(["λ0", "β", "quantity"]
                                         + [f"k = {k}" for k in range(horizon)], clip_rows)
                 + "\n")
    return text, [p["success_vs_cfg"] for p in points if p["success_vs_cfg"]]


def _swept_policies(record, backbone):
    """(variant, seed, sweep) of every finished swept policy of one backbone, in plan order."""
    for v in record["plan"]["variants"]:
        for seed in record["plan"]["seeds"]:
            r = record["runs"].get(f"{v}_{backbone}_s{seed}")
            ev = r and r["evals"].get("stb")
            if ev and "sweep" in ev:
                yield v, seed, ev["sweep"]


def _variant_label(variant, backbone):
    return (ABLATION_LABELS.get(variant, variant).format(bb=BACKBONE_LABELS[backbone])
            .replace("&emsp;", ""))


def _sweep_episodes(record):
    """Validation episodes per task at each sweep point (--sweep_episodes, else the plan's)."""
    plan = record["plan"]
    return plan["sweep"].get("episodes_per_task") or plan["selection"]["episodes_per_task"]


def sweep_markdown(record, tables):
    """Validation success (%) of every swept policy at each lambda0 (stage 1, beta = inf) and
    each beta (stage 2, at the chosen lambda0); * marks the choice."""
    grids = record["plan"]["sweep"]
    text = _header(record, "Guidance scales selected on the validation split")
    head = (["Variant", "seed"] + [f"λ0 = {x:g}" for x in grids["lambda0s"]]
            + [f"β = {x}" if isinstance(x, str) else f"β = {x:g}" for x in grids["betas"]])
    for bb in record["plan"]["backbones"]:
        rows, clip_rows = [], []
        for v, seed, sw in _swept_policies(record, bb):
            cells = []
            for stage, key in (("lambda0", "lambda0"), ("beta", "beta")):
                for row in sw[stage]:
                    mark = "*" if row[key] == sw["selected"][key] else ""
                    cells.append(f"{100 * row['success_rate']:.1f}{mark}")
            rows.append([_variant_label(v, bb), str(seed)] + cells)
            if all(r.get("sampler") for r in sw["beta"]):  # sweeps from before had none
                clip_rows.append([_variant_label(v, bb), str(seed)] + [
                    f"{100 * np.mean(r['sampler']['clip_rate']):.2f}" for r in sw["beta"]])
        text += f"## {BACKBONE_LABELS[bb]}\n\n" + (
            report.markdown_table(head, rows) if rows else "no swept run finished yet\n") + "\n"
        if clip_rows:
            text += ("Stage 2's clip rate (% of solver evaluations with γ_k < 1, mean over k; "
                     "0: β never acted, the point is standard CFG's):\n\n"
                     + report.markdown_table(head[:2] + head[2 + len(grids["lambda0s"]):],
                                             clip_rows) + "\n")
    per_point = _sweep_episodes(record)
    return text + (
        "Stage 1 runs STB-CFG at β = ∞ (standard CFG) over the λ0 grid; stage 2 freezes the best "
        "λ0 and runs the β grid (freqfm_jax/evaluation/sweep.py; ties go to the smaller value). "
        "Standard CFG evaluations (jerk.md, w/o Transport Budget) use the same λ0. "
        f"Validation split, {per_point} episodes per task at each point (sweep.png: their 95% "
        "Wilson intervals).\n")


def _scale_order(scale):
    return float("inf") if scale == "inf" else float(scale)  # beta = inf (standard CFG) last


def sweep_figure(record, path):
    """sweep.md as a PNG: validation success against lambda0 (stage 1, beta = inf) and against
    beta at the chosen lambda0 (stage 2), one line per swept policy, each choice ringed. Returns
    the matplotlib Figure, or None when no swept policy has finished. The two stages of a backbone
    share their y axis, so a flat beta row looks flat."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    backbones = [bb for bb in record["plan"]["backbones"] if any(_swept_policies(record, bb))]
    if not backbones:
        return None
    betas = sorted({r["beta"] for bb in backbones for _, _, sw in _swept_policies(record, bb)
                    for r in sw["beta"]}, key=_scale_order)
    several_seeds = len(record["plan"]["seeds"]) > 1
    fig = Figure(figsize=(11.0, 3.8 * len(backbones)))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(backbones), 2, squeeze=False, sharey="row")
    for (lam_ax, beta_ax), bb in zip(axes, backbones):
        for i, (v, seed, sw) in enumerate(_swept_policies(record, bb)):
            style = {"color": f"C{i % 10}"}
            label = _variant_label(v, bb) + (f", seed {seed}" if several_seeds else "")
            for ax, stage, x_of in ((lam_ax, "lambda0", float),
                                    (beta_ax, "beta", betas.index)):
                rows = sorted(sw[stage], key=lambda r: _scale_order(r[stage]))
                xs = [x_of(r[stage]) for r in rows]
                ys = [100 * r["success_rate"] for r in rows]
                ax.plot(xs, ys, "o-", label=label, **style)
                ci = [r.get("summary", {}).get("overall", {}).get("ci95") for r in rows]
                if all(ci):  # each point's 95% Wilson interval
                    ax.errorbar(xs, ys, yerr=[[y - 100 * c[0] for y, c in zip(ys, ci)],
                                              [100 * c[1] - y for y, c in zip(ys, ci)]],
                                fmt="none", capsize=3, alpha=0.6, **style)
                chosen = next(r for r in rows if r[stage] == sw["selected"][stage])
                ax.plot([x_of(chosen[stage])], [100 * chosen["success_rate"]], "o", ms=13,
                        mfc="none", mew=1.5, **style)
        lam_ax.set(xlabel="λ0 (stage 1, β = ∞)", ylabel="validation success %",
                   title=f"{BACKBONE_LABELS[bb]}: guidance strength")
        beta_ax.set(xlabel="β (stage 2, at the chosen λ0)", ylabel="validation success %",
                    title=f"{BACKBONE_LABELS[bb]}: transport budget")
        beta_ax.set_xticks(range(len(betas)),
                           ["∞ (CFG)" if b == "inf" else f"{b:g}" for b in betas])
        beta_ax.legend(fontsize=7)
        for ax in (lam_ax, beta_ax):
            ax.grid(True, alpha=0.3)
    per_point = _sweep_episodes(record)
    fig.suptitle(f"Guidance scales selected on the validation split (ringed; {per_point} "
                 "episodes per task a point, 95% Wilson intervals)")
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png", dpi=100)
    return fig


ROBUSTNESS_LEGEND = (
    "LIBERO-Plus-style robustness (freqfm_jax/sim/perturb.py, evaluation/robustness.py), "
    "zero-shot: success % [95% Wilson interval] over a family's perturbed episodes, its levels "
    "pooled (1-5, or the one --perturb names: its tasks x {episodes} episodes x its levels); "
    "**Total**: every family's perturbed episodes pooled; Unperturbed: level 0, the plain "
    "evaluation (every task). Mean ± sd over seeds when several. Each policy at its main "
    "evaluation's guidance and scales (in parentheses). Δ: FreqFM − temporal in percentage "
    "points, paired on identical instances: the same task, test seed, family and level, from "
    "which sim/perturb.py alone draws the perturbed initial state, camera, light or noise (the "
    "tables refuse records whose instances differ); {interval} r: Pearson's correlation over "
    "the families of Δ against the temporal baseline's success (n families; none below 3), the "
    "paper's gain-vs-baseline correlation (it reports −0.81 and −0.95).\n")


def _policy_label(variant, backbone, guidance):
    label = BACKBONE_LABELS[backbone]
    return (f"{label}† temporal ({guidance})" if variant == REFERENCE
            else f"FreqFM ({label}, {guidance})")


def robustness_markdown(record, tables):
    """robustness.md: the LIBERO-Plus table, a row per family (and the unperturbed, total and
    correlation rows), per backbone temporal, FreqFM, their paired Δ and McNemar p."""
    rob = tables["robustness"]
    text = _header(record, "Robustness (LIBERO-Plus style): temporal Flow Matching vs FreqFM")
    backbones = record["plan"]["backbones"]
    head = ["Family"]
    for bb in backbones:
        head += [_policy_label(v, bb, record["guidance_of"].get(v, "?")) for v in
                 (REFERENCE, METHOD)] + [f"Δ ({BACKBONE_LABELS[bb]})",
                                          f"McNemar p ({BACKBONE_LABELS[bb]})"]
    names = ([("Unperturbed (level 0)", tables_lib.UNPERTURBED)] + [(f, f) for f in rob["families"]]
             + [("**Total** (perturbed)", tables_lib.TOTAL)])
    rows, deltas = [], []
    for label, key in names:
        cells = [label]
        for bb in backbones:
            row = rob["backbones"][bb]["rows"][key]
            cells += [report.rate_cell(row[REFERENCE]), report.rate_cell(row[METHOD]),
                      delta_cell(row["delta"]), p_cell(row["delta"])]
            deltas.append(row["delta"])
        rows.append(cells)
    corr = ["r (Δ vs temporal success, over families)"]
    for bb in backbones:
        c = rob["backbones"][bb]["correlation"]
        corr += ["—", "—", ("-" if c["r"] is None else f"{c['r']:+.2f}") + f" (n = {c['n']})",
                 "—"]
    rows.append(corr)
    text += report.markdown_table(head, rows) + "\n"
    for bb in backbones:
        total = rob["backbones"][bb]["rows"][tables_lib.TOTAL]["delta"]
        text += mde_line(total, f"{BACKBONE_LABELS[bb]}, total, FreqFM vs temporal")
    notes = []
    if rob["left_out"]:
        notes.append(f"Left out: {', '.join(rob['left_out'])} (image families: these policies "
                     "read no camera image; sim/perturb.py IMAGE_FAMILIES).")
    if rob.get("inapplicable"):
        notes.append(f"Left out: {', '.join(rob['inapplicable'])} (perturbs none of these "
                     "tasks: perturb.applies).")
    notes += [f"{f} leaves out tasks {', '.join(map(str, t))} "
              f"({robustness.LEFT_OUT_REASON[f]})." for f, t in rob["tasks_left_out"].items()]
    text += "\n" + "".join(f"- {n}\n" for n in notes) + ("\n" if notes else "")
    return text + ROBUSTNESS_LEGEND.format(episodes=rob["spec"]["episodes_per_task"],
                                           interval=_interval_text(deltas))


FIGURE_DODGE = 0.06  # levels, between the policies' points at one level


def robustness_figure(record, path):
    """robustness.md's levels as a PNG: success (%, 95% Wilson interval of the pooled seeds)
    against level (0: unperturbed) per family, one panel each, a line per policy (variant x
    backbone; temporal dashed), the policies' points dodged FIGURE_DODGE apart. Returns the
    Figure, or None before any robustness result."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rob = record["tables"]["robustness"]
    if not rob or not rob["families"]:
        return None
    families = rob["families"]
    cols = min(4, len(families))
    nrows = -(-len(families) // cols)
    fig = Figure(figsize=(3.6 * cols, 3.2 * nrows))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, cols, squeeze=False).ravel()
    policies = [(bb, v) for bb in record["plan"]["backbones"] for v in (REFERENCE, METHOD)]
    for ax, family in zip(axes, families):
        for i, (bb, v) in enumerate(policies):
            points = [(lv, st) for lv, st in rob["levels"][bb][v].get(family, []) if st]
            if not points:
                continue
            dodge = FIGURE_DODGE * (i - (len(policies) - 1) / 2)  # overlapping intervals apart
            x = np.array([lv for lv, _ in points]) + dodge
            y = np.array([100 * st["success_rate"] for _, st in points])
            ci = np.array([st["ci95"] for _, st in points]).T * 100
            yerr = np.maximum(0.0, [y - ci[0], ci[1] - y])  # no negative bar at 0% / 100%
            ax.errorbar(x, y, yerr=yerr, marker="o", ms=4, capsize=2, color=f"C{i % 10}",
                        linestyle="--" if v == REFERENCE else "-",
                        label=_policy_label(v, bb, record["guidance_of"].get(v, "?")))
        ax.set(title=family, xlabel="level (0: none)", ylabel="success %", ylim=(-2, 102))
        ax.set_xticks(range(6))
        ax.grid(alpha=0.3)
    for ax in axes[len(families):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Robustness per family ({rob['spec']['episodes_per_task']} episodes per task "
                 "and level)")
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png", dpi=100)
    return fig


def write_outputs(out, record):
    record["tables"] = compute_tables(record)
    os.makedirs(out, exist_ok=True)
    writers = [("main.md", main_markdown), ("ablations.md", ablations_markdown),
               ("jerk.md", jerk_markdown)]
    if record["plan"].get("sweep"):
        writers.append(("sweep.md", sweep_markdown))
    if record["plan"].get("perturb"):
        writers.append(("robustness.md", robustness_markdown))
    for name, fn in writers:
        with open(os.path.join(out, name), "w") as f:
            f.write(fn(record, record["tables"]))
    figure = os.path.join(out, "sweep.png")
    if record["plan"].get("sweep") and sweep_figure(record, figure) is None and \
            os.path.exists(figure):
        os.remove(figure)  # an earlier command's figure of runs no longer finished
    if record["plan"].get("perturb"):
        robustness_figure(record, os.path.join(out, "robustness.png"))
    files.write_atomic(os.path.join(out, "results.json"), report.dumps(record))
