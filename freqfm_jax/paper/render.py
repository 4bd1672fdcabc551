"""The tables as markdown (main.md, ablations.md, jerk.md, sweep.md), the sweep as a figure
(sweep.png), and results.json: every output file of a record, rewritten after each finished run."""
import json
import os

from freqfm_jax import files
from freqfm_jax.evaluation import report
from freqfm_jax.paper.plan import METHOD, REFERENCE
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
    return "Overall" if g == "overall" else g.capitalize()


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
UNPAIRED_TEXT = (
    "‡ [95% Newcombe interval of the pooled episodes, unpaired]: these evaluations stored no "
    "per-episode outcomes, so they cannot be paired by initial state; no McNemar test, and the "
    "MDE assumes independent outcomes (discordant rate 2 p0 (1 − p0), p0 the reference's "
    "success rate).")


def _interval_text(deltas):
    """The legend's sentences for the interval kinds among `deltas`."""
    kinds = {d["interval"] for d in deltas if d is not None}
    text = [PAIRED_TEXT] if "paired bootstrap" in kinds else []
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
                                     interval=_interval_text(deltas))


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
        " w/o Transport Budget is standard CFG, the β → ∞ limit of STB-CFG at the same λ0.\n")


def jerk_markdown(record, tables):
    text = _header(record, "Trajectory smoothness: standard CFG vs STB-CFG at the same λ0 "
                           "(the FreqFM policy)")
    groups = tables["groups"]
    deltas = []
    for bb in record["plan"]["backbones"]:
        j, label = tables["jerk"][bb], BACKBONE_LABELS[bb]
        lam, beta = _scale_text(j["scales"], "lambda0"), _scale_text(j["scales"], "beta")
        chosen = " (selected on the validation split)" if record["plan"].get("sweep") else ""
        rel, d = j["stb_vs_cfg_jerk"], j["stb_minus_cfg_success"]
        rows = [["Standard CFG (β → ∞)"] + [report.rate_cell(j["cfg"][g]) for g in groups]
                + [report.jerk_cell(j["cfg"]["overall"]), "—", "—", "—"],
                [f"STB-CFG (β = {beta})"]
                + [report.rate_cell(j["stb"][g]) for g in groups]
                + [report.jerk_cell(j["stb"]["overall"]),
                   "-" if rel is None else f"{100 * rel:+.1f}%", delta_cell(d), p_cell(d)]]
        text += (f"## FreqFM ({label}), λ0 = {lam}{chosen}\n\n" + report.markdown_table(
            ["Guidance"] + [f"{_group_label(g)} success %" for g in groups]
            + ["Mean abs. jerk (rad/s³)", "Jerk vs CFG", "Δ success vs CFG (overall)",
               "McNemar p (STB-only / CFG-only)"], rows) + "\n")
        text += mde_line(d, "overall success, STB-CFG vs CFG") + "\n"
        deltas.append(d)
    return text + (
        "One trained FreqFM policy per seed, evaluated twice on the same initial states. Jerk: "
        "per episode the time average of ||Δ³q|| / dt³ over the commanded arm joint targets of "
        "the executed agent steps, averaged over episodes (freqfm_jax/evaluation/metrics.py); "
        "mean ± sd over seeds when several. Success: % [95% Wilson interval]. Δ success: "
        "STB-CFG − CFG in percentage points; " + _interval_text(deltas) + "\n")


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


def sweep_markdown(record, tables):
    """Validation success (%) of every swept policy at each lambda0 (stage 1, beta = inf) and
    each beta (stage 2, at the chosen lambda0); * marks the choice."""
    grids = record["plan"]["sweep"]
    text = _header(record, "Guidance scales selected on the validation split")
    head = (["Variant", "seed"] + [f"λ0 = {x:g}" for x in grids["lambda0s"]]
            + [f"β = {x}" if isinstance(x, str) else f"β = {x:g}" for x in grids["betas"]])
    for bb in record["plan"]["backbones"]:
        rows = []
        for v, seed, sw in _swept_policies(record, bb):
            cells = []
            for stage, key in (("lambda0", "lambda0"), ("beta", "beta")):
                for row in sw[stage]:
                    mark = "*" if row[key] == sw["selected"][key] else ""
                    cells.append(f"{100 * row['success_rate']:.1f}{mark}")
            rows.append([_variant_label(v, bb), str(seed)] + cells)
        text += f"## {BACKBONE_LABELS[bb]}\n\n" + (
            report.markdown_table(head, rows) if rows else "no swept run finished yet\n") + "\n"
    return text + (
        "Stage 1 runs STB-CFG at β = ∞ (standard CFG) over the λ0 grid; stage 2 freezes the best "
        "λ0 and runs the β grid (freqfm_jax/evaluation/sweep.py; ties go to the smaller value). "
        "Standard CFG evaluations (jerk.md, w/o Transport Budget) use the same λ0. "
        f"Validation split, {record['plan']['selection']['episodes_per_task']} episodes per "
        "task.\n")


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
                ax.plot([x_of(r[stage]) for r in rows], [100 * r["success_rate"] for r in rows],
                        "o-", label=label, **style)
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
    fig.suptitle(f"Guidance scales selected on the validation split (ringed; "
                 f"{record['plan']['selection']['episodes_per_task']} episodes per task)")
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
    for name, fn in writers:
        with open(os.path.join(out, name), "w") as f:
            f.write(fn(record, record["tables"]))
    if record["plan"].get("sweep"):
        sweep_figure(record, os.path.join(out, "sweep.png"))
    files.write_atomic(os.path.join(out, "results.json"), report.dumps(record))
