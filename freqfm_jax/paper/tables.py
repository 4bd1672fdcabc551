"""The tables' numbers from the finished runs of a record: success per suite and overall (mean ±
sd over seeds, Wilson intervals), differences on identical initial states (evaluation/paired.py:
clustered paired bootstrap, McNemar, minimum detectable effect), and the jerk of the method's
policy under both guidances. Rendering is render.py's.

Records whose evaluations lack per-episode outcomes cannot be paired by state: their differences
fall back to Newcombe's unpaired interval of the pooled counts ("interval": "newcombe"), no
McNemar test, and a minimum detectable effect at the discordance independent outcomes would have.
"""
from freqfm_jax.evaluation import paired as paired_lib
from freqfm_jax.evaluation import report
from freqfm_jax.paper.plan import JERK_GUIDANCES, MAIN_VARIANTS, METHOD, REFERENCE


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
    its episodes (paired.compare), else unpaired (report.paired_delta: per-seed differences,
    Newcombe interval) with the mde of independent outcomes at b's success rate p0
    (discordant rate 2 p0 (1 - p0)). None if a pair lacks the group."""
    if evals_a and all(e.get("episodes") for e in evals_a + evals_b):
        return paired_lib.compare([e["episodes"] for e in evals_a],
                                  [e["episodes"] for e in evals_b], group)
    d = report.paired_delta([e["summary"] for e in evals_a], [e["summary"] for e in evals_b],
                            group)
    if d is None:
        return None
    rows = [report.group_row(e["summary"], group) for e in evals_b]
    n = sum(r["episodes"] for r in rows)
    p0 = sum(r["successes"] for r in rows) / n if n else None
    return {**d, "interval": "newcombe", "p_mcnemar": None, "discordant": None, "pairs": None,
            "episodes": n, "seeds": len(rows), "discordant_rate": None,
            "mde": None if p0 is None else paired_lib.mde(n, 2 * p0 * (1 - p0)),
            "mde_bootstrap": None}


def compute_tables(record):
    runs, plan = record["runs"], record["plan"]
    groups = list(dict.fromkeys(plan["suites"])) + ["overall"]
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
        c, b = jerk["cfg"]["overall"], jerk["stb"]["overall"]
        jerk["stb_vs_cfg_jerk"] = None  # relative change of the mean jerk, STB-CFG vs CFG
        if c and b and c["mean_jerk"] and b["mean_jerk"] is not None:
            jerk["stb_vs_cfg_jerk"] = b["mean_jerk"] / c["mean_jerk"] - 1
        jerk["stb_minus_cfg_success"] = delta(stb_e, cfg_e, "overall")
        jerk["scales"] = _scales_used(record, METHOD, bb, "stb")
        tables["jerk"][bb] = jerk
    return tables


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
