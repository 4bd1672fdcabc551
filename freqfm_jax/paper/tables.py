"""The tables' numbers from the finished runs of a record: success per suite, LIBERO's average
of the suites and overall (mean ± sd over seeds, Wilson intervals), differences on identical
initial states (evaluation/paired.py: clustered paired bootstrap, McNemar, minimum detectable
effect), and the jerk of the method's policy under both guidances (both jerk measures, the
sampler's clip rate), with a jerk study the grid of lambda0 x beta, its rows of comparable
success and the floors. Rendering is render.py's.

Records whose evaluations lack per-episode outcomes cannot be paired by state: their differences
fall back to Newcombe's unpaired interval of the pooled counts ("interval": "newcombe"), no
McNemar test, and a minimum detectable effect at the discordance independent outcomes would have.
"""
import numpy as np

from freqfm_jax.evaluation import metrics
from freqfm_jax.evaluation import paired as paired_lib
from freqfm_jax.evaluation import report, robustness
from freqfm_jax.paper import plan as plan_lib
from freqfm_jax.paper.plan import JERK_GUIDANCES, MAIN_VARIANTS, METHOD, REFERENCE
from freqfm_jax.sim import perturb as perturb_lib


def _evals(runs, variant, backbone, seeds, guidance=None):
    """[evaluation record] of the finished runs of (variant, backbone) in seed order, under
    `guidance` (default: each run's own), and the seeds they cover."""
    out, got = [], []
    for seed in seeds:
        r = runs.get(f"{variant}_{backbone}_s{seed}")
        if r is None:
            continue
        g = guidance or r["main_guidance"]
        if g in r["evals"]:
            out.append(r["evals"][g])
            got.append(seed)
    return out, got


def _summaries(runs, variant, backbone, seeds, guidance=None):
    evals, got = _evals(runs, variant, backbone, seeds, guidance)
    return [e["summary"] for e in evals], got


def _paired(runs, a, b, backbone, seeds, guidance_a=None, guidance_b=None):
    """Evaluations of a and b on the seeds both have (so deltas pair seed by seed)."""
    sa, seeds_a = _evals(runs, a, backbone, seeds, guidance_a)
    sb, seeds_b = _evals(runs, b, backbone, seeds, guidance_b)
    common = [s for s in seeds_a if s in seeds_b]
    return ([sa[seeds_a.index(s)] for s in common], [sb[seeds_b.index(s)] for s in common],
            common)


def delta(evals_a, evals_b, group):
    """a - b in success on `group`: paired on the initial states when every evaluation stored
    its episodes (paired.compare; report.AVG, the mean of the suites' rates: paired.compare_mean
    over the suites of b's first summary), else unpaired (report.paired_delta: per-seed
    differences, Newcombe interval) with the mde of independent outcomes at b's success rate p0
    (discordant rate 2 p0 (1 - p0); none for AVG). None if a pair lacks the group."""
    if evals_a and all(e.get("episodes") for e in evals_a + evals_b):
        episodes_a, episodes_b = ([e["episodes"] for e in evals_a],
                                  [e["episodes"] for e in evals_b])
        if group == report.AVG:
            return paired_lib.compare_mean(episodes_a, episodes_b,
                                           list(evals_b[0]["summary"]["suites"]))
        return paired_lib.compare(episodes_a, episodes_b, group)
    d = report.paired_delta([e["summary"] for e in evals_a], [e["summary"] for e in evals_b],
                            group)
    if d is None:
        return None
    if group == report.AVG:
        return {**d, "interval": "newcombe", "p_mcnemar": None, "discordant": None,
                "pairs": None, "seeds": len(evals_b), "discordant_rate": None, "mde": None,
                "mde_bootstrap": None}
    rows = [report.group_row(e["summary"], group) for e in evals_b]
    n = sum(r["episodes"] for r in rows)
    p0 = sum(r["successes"] for r in rows) / n if n else None
    return {**d, "interval": "newcombe", "p_mcnemar": None, "discordant": None, "pairs": None,
            "episodes": n, "seeds": len(rows), "discordant_rate": None,
            "mde": None if p0 is None else paired_lib.mde(n, 2 * p0 * (1 - p0)),
            "mde_bootstrap": None}


def compute_tables(record):
    runs, plan = record["runs"], record["plan"]
    groups = table_groups(plan["suites"])
    seeds = plan["seeds"]
    tables = {"groups": groups, "main": {}, "ablations": {}, "jerk": {}}
    for bb in plan["backbones"]:
        main = {"rows": {}, "delta": {}}
        for v in MAIN_VARIANTS:
            s, got = _summaries(runs, v, bb, seeds)
            main["rows"][v] = {"seeds": got, **{g: report.seed_stats(s, g) for g in groups}}
        fa, tb, common = _paired(runs, METHOD, REFERENCE, bb, seeds)
        main["delta"] = {"seeds": common, **{g: delta(fa, tb, g) for g in groups}}
        tables["main"][bb] = main

        abl = {}
        for v in plan["variants"]:
            s, got = _summaries(runs, v, bb, seeds)
            row = {"seeds": got, **{g: report.seed_stats(s, g) for g in groups}}
            for ref in (METHOD, REFERENCE):
                a, b, _ = _paired(runs, v, ref, bb, seeds)
                row[f"delta_vs_{ref}"] = delta(a, b, "overall") if v != ref else None
            abl[v] = row
        tables["ablations"][bb] = abl

        cfg_e, stb_e, common = _paired(runs, METHOD, METHOD, bb, seeds, *JERK_GUIDANCES)
        jerk = {"seeds": common}
        for g, e in zip(JERK_GUIDANCES, (cfg_e, stb_e)):
            jerk[g] = {grp: report.seed_stats([x["summary"] for x in e], grp) for grp in groups}
            jerk[f"{g}_sampler"] = sampler_stats(e)
        # relative change of each mean jerk, STB-CFG vs CFG
        jerk["stb_vs_cfg_jerk"] = jerk_change(jerk["stb"]["overall"], jerk["cfg"]["overall"])
        jerk["stb_minus_cfg_success"] = delta(stb_e, cfg_e, "overall")
        jerk["scales"] = _scales_used(record, METHOD, bb, "stb")
        jerk["study"] = study_table(record, bb, groups)
        tables["jerk"][bb] = jerk
    tables["robustness"] = robustness_table(record)
    return tables


def table_groups(suites):
    """The tables' columns: the suites in LIBERO's order (Spatial, Object, Goal, Long), with
    several of them LIBERO's average (report.AVG, the mean of the suites' rates, as LIBERO's
    tables give it), then "overall" (the pooled episodes: the average weighted by each suite's
    episodes, the same number when every suite has as many)."""
    suites = sorted(dict.fromkeys(suites), key=plan_lib.suite_order)
    return suites + ([report.AVG] if len(suites) > 1 else []) + ["overall"]


def jerk_change(a, b):
    """{measure: a's mean jerk / b's - 1} of two seed_stats (None where either lacks it)."""
    out = {}
    for m in metrics.JERK_MEASURES:
        x = a and a.get(f"mean_jerk_{m}")
        y = b and b.get(f"mean_jerk_{m}")
        out[m] = x / y - 1 if x is not None and y else None
    return out


def sampler_stats(evals):
    """The sampler diagnostics of evaluations (one per seed) -> per frequency k the mean over
    seeds of each metrics.sampler_diagnostics field, "clip_rate_mean" (over k) and
    "budget_ratio_mean": the mean over k of w0_norm_minv / reference_radius (b_k / R_k: the
    beta below which STB-CFG clips on average); None if no evaluation has them."""
    found = [e["sampler"] for e in evals if e.get("sampler")]
    if not found:
        return None

    def mean(values):
        values = [v for v in values if v is not None]
        return sum(values) / len(values) if values else None
    out = {"seeds": len(found)}
    for key in ("clip_rate", "w0_norm_minv", "w0_norm_l2", "reference_radius"):
        if all(key in f for f in found):
            out[key] = [mean(col) for col in zip(*(f[key] for f in found))]
    out["clip_rate_mean"] = mean(out["clip_rate"])
    ratio = None
    if "reference_radius" in out:
        ratio = [b / r if b is not None and r else None
                 for b, r in zip(out["w0_norm_minv"], out["reference_radius"])]
    out["budget_ratio"] = ratio
    out["budget_ratio_mean"] = mean(ratio) if ratio else None
    return out


def _primary_jerk(stat):
    """The jerk a study row is matched on: the action jerk (the paper's), else the joints'."""
    if stat is None:
        return None
    action = stat.get("mean_jerk_action")
    return action if action is not None else stat.get("mean_jerk_joint")


def study_table(record, backbone, groups):
    """The jerk study of the METHOD policy of one backbone, or None without one:
    {"seeds", "points": [{"guidance", "lambda0", "beta", "stats" {group: seed_stats},
    "sampler" (sampler_stats), and against standard CFG at the same lambda0 "jerk_vs_cfg"
    (jerk_change), "success_vs_cfg" (delta, paired)}], "matched": [per lambda0 > 0 {"lambda0",
    "cfg" (its point index), "stb" (index or None)}], "expert" {group: seed_stats}}.

    Comparable success: at each lambda0 the STB-CFG beta of the lowest action jerk among those
    whose success is not significantly below standard CFG's there (the upper end of the 95%
    paired interval of STB-CFG − CFG reaches 0); None if no beta qualifies. The rows are chosen
    on the evaluation split itself: a description of the grid, not a selection."""
    grids = record["plan"].get("jerk_study")
    if not grids:
        return None
    runs = [record["runs"].get(f"{METHOD}_{backbone}_s{seed}") for seed in record["plan"]["seeds"]]
    runs = [r for r in runs if r and r.get("study")]
    if not runs:
        return None
    points = plan_lib.study_points(grids)

    def evals_at(point):
        key = plan_lib.point_name(point)
        out = []
        for r in runs:
            by_name = {plan_lib.point_name((p["guidance"], p["lambda0"], float(p["beta"]))): p
                       for p in r["study"]}
            if key in by_name:
                out.append(by_name[key])
        return out

    rows, cfg_at = [], {}
    for point in points:
        e = evals_at(point)
        rows.append({"guidance": point[0], "lambda0": point[1], "beta": plan_lib.round_trip(
            point[2]), "stats": {g: report.seed_stats([x["summary"] for x in e], g)
                                 for g in groups},
            "sampler": sampler_stats(e), "evals": e})
        if point[0] == "cfg":
            cfg_at[point[1]] = len(rows) - 1
    for row in rows:
        c = rows[cfg_at[row["lambda0"]]]
        own = row is c
        row["jerk_vs_cfg"] = None if own else jerk_change(row["stats"]["overall"],
                                                          c["stats"]["overall"])
        row["success_vs_cfg"] = (None if own or not row["evals"] or not c["evals"]
                                 else delta(row["evals"], c["evals"], "overall"))
    matched = []
    for lam, ci in cfg_at.items():
        if lam == 0:
            continue
        ok = [i for i, r in enumerate(rows) if r["guidance"] == "stb" and r["lambda0"] == lam
              and r["success_vs_cfg"] is not None and r["success_vs_cfg"]["ci95"][1] >= 0
              and _primary_jerk(r["stats"]["overall"]) is not None]
        best = min(ok, key=lambda i: _primary_jerk(rows[i]["stats"]["overall"]), default=None)
        matched.append({"lambda0": lam, "cfg": ci, "stb": best})
    for row in rows:
        del row["evals"]  # in the runs already; the table keeps the numbers
    expert = record.get("expert")
    return {"seeds": [r["seed"] for r in runs], "points": rows, "matched": matched,
            "unguided": cfg_at.get(0.0),
            "expert": ({g: report.seed_stats([expert["summary"]], g) for g in groups}
                       if expert else None)}


def _scales_used(record, variant, backbone, guidance):
    """[{"seed", "lambda0", "beta"}] the variant's evaluations under `guidance` ran at (chosen by
    --sweep, or the config's)."""
    out = []
    for seed in record["plan"]["seeds"]:
        r = record["runs"].get(f"{variant}_{backbone}_s{seed}")
        ev = r and r["evals"].get(guidance)
        if ev:
            scales = ev.get("scales") or record["sampling_of"][variant]  # older records: config
            out.append({"seed": seed, "lambda0": scales["lambda0"], "beta": scales["beta"]})
    return out


# --- the LIBERO-Plus table (--perturb) ---------------------------------------------------------
TOTAL = "total"  # the robustness table's row of every family's perturbed episodes
UNPERTURBED = "unperturbed"  # and of level 0, the plain evaluation


def _perturbed_levels(entry):
    """A family's perturbed levels (not 0) of a robustness record, in level order."""
    return sorted((lv for lv in entry["levels"] if lv != "0"), key=int)


def _pooled_summary(rows):
    """Summary rows -> a summary whose "overall" pools their episodes (report.seed_stats')."""
    k, n = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    return {"overall": {"successes": k, "episodes": n, "success_rate": k / n if n else None},
            "suites": {}}


def _family_summary(record, families):
    """The pooled success of `families`' perturbed levels of one robustness record."""
    rob = record["robustness"]
    return _pooled_summary([rob[f]["levels"][lv]["summary"]["overall"] for f in families
                            for lv in _perturbed_levels(rob[f])])


def _family_episodes(record, families):
    """The per-episode columns of `families`' perturbed levels, concatenated, each episode keyed
    by its instance "family:level" besides (task, seed): what pairs two policies' episodes."""
    rob, out = record["robustness"], {"task_id": [], "seed": [], "success": [], "instance": []}
    for f in families:
        for lv in _perturbed_levels(rob[f]):
            ep = rob[f]["levels"][lv]["episodes"]
            for key in ("task_id", "seed", "success"):
                out[key] += list(ep[key])
            out["instance"] += [f"{f}:{lv}"] * len(ep["task_id"])
    out["init_states"] = record["episodes"].get("init_states", "registry")
    return out


def check_instances(a, b, where):
    """Refuses (paired.PairingError, naming `where`) two robustness records that did not meet
    the same perturbed instances: another spec, other families, levels, magnitudes or tasks.
    The (task, seed, instance) keys themselves are paired.pair's check."""
    sa, sb = a["settings"].get("perturb"), b["settings"].get("perturb")
    if sa != sb:
        raise paired_lib.PairingError(f"{where}: perturbations differ ({sa!r} vs {sb!r})")
    ra, rb = a["robustness"], b["robustness"]
    if list(ra) != list(rb):
        raise paired_lib.PairingError(f"{where}: families differ ({list(ra)} vs {list(rb)})")
    for f in ra:
        la, lb = ra[f]["levels"], rb[f]["levels"]
        if sorted(la, key=int) != sorted(lb, key=int):
            raise paired_lib.PairingError(f"{where}: {f}'s levels differ ({sorted(la)} vs "
                                          f"{sorted(lb)})")
        if ra[f]["task_ids"] != rb[f]["task_ids"]:
            raise paired_lib.PairingError(f"{where}: {f}'s tasks differ ({ra[f]['task_ids']} vs "
                                          f"{rb[f]['task_ids']})")
        for lv in la:
            if la[lv]["magnitude"] != lb[lv]["magnitude"]:
                raise paired_lib.PairingError(
                    f"{where}: {f} level {lv}'s magnitudes differ ({la[lv]['magnitude']} vs "
                    f"{lb[lv]['magnitude']})")


def _robust_delta(recs_a, recs_b, families, where):
    """a - b in the pooled success of `families`' perturbed episodes (None: level 0's),
    paired on identical instances (paired.compare over the (task, seed, family:level) keys),
    one record pair per training seed; PairingError naming `where` otherwise."""
    try:
        if families is None:
            return paired_lib.compare([r["episodes"] for r in recs_a],
                                      [r["episodes"] for r in recs_b])
        return paired_lib.compare([_family_episodes(r, families) for r in recs_a],
                                  [_family_episodes(r, families) for r in recs_b])
    except paired_lib.PairingError as e:
        raise paired_lib.PairingError(f"{where}: {e}") from None


def pearson(x, y):
    """Pearson's r of two equal-length sequences; None for fewer than 3 points or a constant."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def _robustness_of(record, variant, backbone, seed):
    r = record["runs"].get(f"{variant}_{backbone}_s{seed}")
    return r and r.get("robustness")


def robustness_table(record):
    """The LIBERO-Plus table of a --perturb plan, or None without one: {"families" (evaluated,
    perturb.FAMILIES order), "left_out" (the spec's families no policy met: the image families
    of state policies), "inapplicable" (the spec's families that perturb none of the plan's
    tasks: robustness.inapplicable_families), "tasks_left_out" {family: [task ids]},
    "backbones": {bb: {"seeds" (both
    policies finished), "rows": {UNPERTURBED | family | TOTAL: {REFERENCE, METHOD: seed_stats
    of the pooled perturbed episodes, "delta": METHOD - REFERENCE paired on identical
    instances}}, "correlation": {"r": Pearson's r over the families of the delta against
    REFERENCE's success, "n"}}}, "levels": {bb: {variant: {family: [seed_stats of level
    0..5]}}}} (the figure's). PairingError when two records' instances differ."""
    spec = record["plan"].get("perturb")
    if not spec:
        return None
    plan = record["plan"]
    recs = [rec for bb in plan["backbones"] for v in MAIN_VARIANTS for s in plan["seeds"]
            if (rec := _robustness_of(record, v, bb, s))]
    evaluated = {f for rec in recs for f in rec["robustness"]}
    families = [f for f in perturb_lib.FAMILIES if f in evaluated]
    asked = dict.fromkeys(f for f, _ in perturb_lib.check_spec(spec["spec"]))
    inapplicable = robustness.inapplicable_families(perturb_lib.check_spec(spec["spec"]),
                                                    plan["selection"]["task_ids"])
    out = {"spec": spec, "families": families,
           "left_out": [f for f in asked if f not in evaluated and f not in inapplicable],
           "inapplicable": inapplicable,
           "tasks_left_out": {f: rec["robustness"][f]["left_out"] for rec in recs
                              for f in rec["robustness"] if rec["robustness"][f]["left_out"]},
           "backbones": {}, "levels": {}}
    for bb in plan["backbones"]:
        pairs = [(s, _robustness_of(record, REFERENCE, bb, s),
                  _robustness_of(record, METHOD, bb, s)) for s in plan["seeds"]]
        pairs = [(s, a, b) for s, a, b in pairs if a and b]
        for s, ref, met in pairs:
            check_instances(met, ref, f"robustness, {bb} seed {s}, {METHOD} vs {REFERENCE}")
        rows = {}
        groups = [(UNPERTURBED, None)] + [(f, [f]) for f in families] + [(TOTAL, families)]
        for name, fams in groups:
            row = {}
            for v in MAIN_VARIANTS:
                own = [rec for s in plan["seeds"] if (rec := _robustness_of(record, v, bb, s))
                       and (fams is None or all(f in rec["robustness"] for f in fams))]
                row[v] = report.seed_stats([r["summary"] if fams is None else
                                            _family_summary(r, fams) for r in own], "overall")
            row["delta"] = (_robust_delta([b for _, _, b in pairs], [a for _, a, _ in pairs],
                                          fams, f"robustness, {bb}, {name}")
                            if pairs and families else None)
            rows[name] = row
        fam_rows = [rows[f] for f in families if rows[f]["delta"] and rows[f][REFERENCE]]
        gains = [r["delta"]["delta"] for r in fam_rows]
        base = [r[REFERENCE]["success_rate"] for r in fam_rows]
        out["backbones"][bb] = {"seeds": [s for s, _, _ in pairs], "rows": rows,
                                "correlation": {"r": pearson(base, gains), "n": len(fam_rows)}}
        out["levels"][bb] = {v: _level_stats(record, v, bb, families) for v in MAIN_VARIANTS}
    return out


def _level_stats(record, variant, backbone, families):
    """{family: [(level, seed_stats of its level's summaries over seeds)]} of one policy."""
    recs = [rec for s in record["plan"]["seeds"]
            if (rec := _robustness_of(record, variant, backbone, s))]
    out = {}
    for f in families:
        have = [r["robustness"][f] for r in recs if f in r["robustness"]]
        if have:
            levels = sorted(have[0]["levels"], key=int)
            out[f] = [(int(lv), report.seed_stats([h["levels"][lv]["summary"] for h in have],
                                                  "overall")) for lv in levels]
    return out
