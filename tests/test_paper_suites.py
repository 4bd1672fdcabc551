"""The paper tables over LIBERO's four suites (no training): the columns Spatial, Object, Goal,
Long in LIBERO's order, LIBERO's average (Avg, the mean of the suites' rates) beside the pooled
Overall, their numbers and intervals on a small synthetic record whose suites have unequal
episode counts (so Avg and Overall differ), and the runner's defaults (the four suites)."""
import math
import os

import numpy as np
import pytest

from freqfm_jax.evaluation import metrics, paired, report
from freqfm_jax.evaluation import rollout as rollout_lib
from freqfm_jax.paper import cli, plan, render, tables
from freqfm_jax.sim import tasks
from tests.test_paper_tables import _row

STEPS = 8  # agent steps of a synthetic episode


def evaluation(outcomes):
    """{task id: [0/1 per episode]} -> an evaluation record {"summary", "episodes"} as
    metrics.summarize / episode_outcomes write them (episode b of a task at its test seed b)."""
    task = np.array([t for t, o in outcomes.items() for _ in o], np.int32)
    seed = np.concatenate([tasks.seeds(t, "test", len(o)) for t, o in outcomes.items()])
    n = len(task)
    r = rollout_lib.Rollouts(task, seed, np.array([x for o in outcomes.values() for x in o], bool),
                             np.zeros(n, bool), np.full(n, STEPS), np.zeros((n, STEPS, 7)),
                             np.ones((n, STEPS), bool), 2, action=np.zeros((n, STEPS, 7)))
    return {"summary": metrics.summarize(r), "episodes": metrics.episode_outcomes(r)}


def record_of(runs, task_ids, episodes, perturb=None):
    """A paper_tables record of temporal and freqfm on pi0, seed 0, with these runs."""
    return {"command": "python scripts/paper_tables.py", "date": "2026-12-24",
            "git": {"commit": "0" * 40, "dirty": False},
            "plan": {"variants": ["temporal", "freqfm"], "backbones": ["pi0"], "seeds": [0],
                     "steps": 30, "selection": {"task_ids": task_ids,
                                                "episodes_per_task": episodes, "split": "test",
                                                "max_steps": None},
                     "suites": sorted({plan.suite_of(t) for t in task_ids},
                                      key=plan.suite_order),
                     "num_runs": 2, "sweep": None, "jerk_study": None, "perturb": perturb},
            "guidance_of": {"temporal": "none", "freqfm": "stb"},
            "sampling_of": {v: {"lambda0": 1.0, "beta": 0.5, "num_steps": 10}
                            for v in ("temporal", "freqfm")},
            "runs": runs}


def run_of(variant, evals, **extra):
    return {"name": f"{variant}_pi0_s0", "variant": variant, "backbone": "pi0", "seed": 0,
            "main_guidance": "none" if variant == "temporal" else "stb",
            "evals": {g: {**e, "scales": {"lambda0": 1.0, "beta": 0.5}} for g, e in evals.items()},
            **extra}


# Spatial: tasks 0 and 1, Object 20, Goal 10, Long 30; 2 episodes each, so Spatial has 4
# episodes and the others 2: Avg (the mean of the four rates) is not the pooled Overall.
TEMPORAL = {0: [1, 1], 1: [1, 0], 20: [0, 0], 10: [1, 0], 30: [0, 0]}  # 3/4, 0/2, 1/2, 0/2
FREQFM = {0: [1, 1], 1: [1, 1], 20: [1, 0], 10: [1, 1], 30: [0, 1]}  # 4/4, 1/2, 2/2, 1/2
COLUMNS = ["Spatial", "Object", "Goal", "Long", "Avg", "Overall"]


def test_four_suites_avg_and_overall_columns(tmp_path):
    temporal, freqfm = evaluation(TEMPORAL), evaluation(FREQFM)
    record = record_of({"temporal_pi0_s0": run_of("temporal", {"none": temporal}),
                        "freqfm_pi0_s0": run_of("freqfm", {"stb": freqfm, "cfg": temporal})},
                       [0, 1, 20, 10, 30], 2)
    render.write_outputs(str(tmp_path), record)
    t = record["tables"]
    assert t["groups"] == ["spatial", "object", "goal", "long", "avg", "overall"]
    rows = t["main"]["pi0"]["rows"]
    # Avg: the mean of the suites' rates; Overall: the pooled episodes.
    assert rows["temporal"]["avg"]["success_rate"] == pytest.approx((0.75 + 0 + 0.5 + 0) / 4)
    assert rows["temporal"]["overall"]["success_rate"] == pytest.approx(4 / 10)
    assert rows["freqfm"]["avg"]["success_rate"] == pytest.approx((1 + 0.5 + 1 + 0.5) / 4)
    assert rows["freqfm"]["overall"]["success_rate"] == pytest.approx(8 / 10)
    assert [rows["freqfm"][g]["success_rate"] for g in ("spatial", "object", "goal", "long")] \
        == [1.0, 0.5, 1.0, 0.5]
    assert rows["temporal"]["avg"]["ci95"] == pytest.approx(
        metrics.mean_rate_interval([3, 0, 1, 0], [4, 2, 2, 2])[1:])
    # Δ: Avg's is the mean of the suites' paired differences (0.25, 0.5, 0.5, 0.5).
    d = t["main"]["pi0"]["delta"]
    assert d["overall"]["delta"] == pytest.approx(0.4) and d["avg"]["delta"] == pytest.approx(
        0.4375)
    assert [d[g]["delta"] for g in ("spatial", "object", "goal", "long")] == pytest.approx(
        [0.25, 0.5, 0.5, 0.5])
    assert d["avg"]["interval"] == "paired bootstrap, suite mean" and d["avg"]["p_mcnemar"] is None
    assert d["avg"]["discordant"] == [4, 0] and d["avg"]["ci95"][0] <= 0.4375 <= d["avg"]["ci95"][1]
    text = (tmp_path / "main.md").read_text()
    assert _row(text, "Method") == ["Method"] + COLUMNS
    f_row, delta_row = _row(text, "FreqFM (π0"), _row(text, "**Δ**")
    assert [c.split(" [")[0] for c in f_row[1:]] == ["100.0", "50.0", "100.0", "50.0", "75.0",
                                                      "80.0"]
    assert delta_row[5].startswith("+43.8 [") and delta_row[6].startswith("+40.0 [")
    assert _row(text, "McNemar p")[5] == "-" and "Avg: LIBERO's average" in text
    assert "stratified paired bootstrap" in text
    header = _row((tmp_path / "ablations.md").read_text(), "Variant")
    assert header[2:8] == COLUMNS
    assert _row((tmp_path / "jerk.md").read_text(), "Guidance")[1:7] == [
        f"{c} success %" for c in COLUMNS]


def test_one_suite_has_no_avg_column():
    assert tables.table_groups(["spatial"]) == ["spatial", "overall"]
    assert tables.table_groups(["long", "spatial", "goal"]) == ["spatial", "goal", "long", "avg",
                                                                "overall"]


def test_mean_rate_interval():
    # Equal episode counts: the mean is the pooled rate, its interval the pooled Wilson's.
    p, low, high = metrics.mean_rate_interval([9, 5, 0, 10], [10, 10, 10, 10])
    assert p == pytest.approx(0.6)
    assert (low, high) == pytest.approx(metrics.wilson_interval(24, 40), abs=1e-12)
    # Unequal: 9/10 and 1/2, mean 0.7; Var = (0.9 0.1 / 10 + 0.5 0.5 / 2) / 4 = 0.0335 above
    # 0.7 0.3 / 12, so n_eff = 0.21 / 0.0335 (< 12): wider than the pooled counts' interval.
    p, low, high = metrics.mean_rate_interval([9, 1], [10, 2])
    n_eff = 0.21 / 0.0335
    assert p == pytest.approx(0.7)
    assert (low, high) == pytest.approx(metrics.wilson_interval(0.7 * n_eff, n_eff), abs=1e-12)
    pooled = metrics.wilson_interval(10, 12)
    assert high - low > pooled[1] - pooled[0]
    assert metrics.mean_rate_interval([3], [4])[1:] == pytest.approx(
        metrics.wilson_interval(3, 4), abs=1e-12)
    # Unpaired differences: Newcombe's hybrid of the two; one stratum each is difference_interval.
    assert metrics.mean_rate_difference_interval([6], [10], [3], [10]) == pytest.approx(
        metrics.difference_interval(6, 10, 3, 10), abs=1e-12)
    with pytest.raises(ValueError, match="positive trials"):
        metrics.mean_rate_interval([1, 0], [2, 0])


def test_suite_mean_comparison_pairs_each_suite():
    a, b = evaluation(FREQFM)["episodes"], evaluation(TEMPORAL)["episodes"]
    suites = ["spatial", "object", "goal", "long"]
    d = paired.compare_mean([a], [b], suites)
    parts = [paired.compare([a], [b], g) for g in suites]
    assert d["delta"] == pytest.approx(np.mean([p["delta"] for p in parts]))
    assert d["pairs"] == 10 and d["groups"] == 4 and d["tasks"] == 5 and d["seeds"] == 1
    # One suite: compare's own bootstrap (same stream), so the same interval.
    one = paired.compare_mean([a], [b], ["spatial"])
    assert one["ci95"] == paired.compare([a], [b], "spatial")["ci95"]
    assert paired.compare_mean([a], [b], ["spatial", "long", "goal", "object"])["delta"] \
        == pytest.approx(d["delta"])
    # Unpaired records (no per-episode outcomes): the seeds' Avg difference, Newcombe's hybrid.
    sa, sb = evaluation(FREQFM)["summary"], evaluation(TEMPORAL)["summary"]
    u = tables.delta([{"summary": sa}], [{"summary": sb}], report.AVG)
    assert u["delta"] == pytest.approx(0.4375) and u["interval"] == "newcombe"
    assert u["ci95"] == pytest.approx(metrics.mean_rate_difference_interval(
        [4, 1, 2, 1], [4, 2, 2, 2], [3, 0, 1, 0], [4, 2, 2, 2]))
    assert math.isclose(report.group_row(sa, report.AVG)["success_rate"], 0.75)


def test_the_runner_defaults_to_liberos_four_suites(tmp_path):
    runs, p = plan.make_plan(cli.parse_args(["--config", "configs/libero.py", "--variants",
                                             "temporal", "--backbones", "pi0", "--out",
                                             str(tmp_path / "out")]))
    assert sorted(p["selection"]["task_ids"]) == list(range(40))
    assert tables.table_groups({plan.suite_of(t) for t in p["selection"]["task_ids"]}) == [
        "spatial", "object", "goal", "long", "avg", "overall"]
    assert not os.path.exists(tmp_path / "out")
