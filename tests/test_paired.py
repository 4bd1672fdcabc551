"""Paired statistics (evaluation/paired.py) and the tables' use of them (paper/tables.py,
render.py): McNemar against the binomial by hand, the clustered bootstrap's coverage in
simulation, the minimum detectable effect against its closed form and a simulated power, and
pairing that refuses different initial states."""
import json
import math

import numpy as np
import pytest

from freqfm_jax.evaluation import metrics, paired, report
from freqfm_jax.paper import render, tables


def test_mcnemar_exact_is_the_binomial_tail_by_hand():
    # 2 vs 8 discordant pairs: 2 * P(X <= 2), X ~ Binomial(10, 1/2) = 2 (1 + 10 + 45) / 1024.
    assert paired.mcnemar_exact(2, 8) == pytest.approx(112 / 1024, rel=1e-15)
    assert paired.mcnemar_exact(8, 2) == paired.mcnemar_exact(2, 8)
    assert paired.mcnemar_exact(5, 5) == 1.0 and paired.mcnemar_exact(0, 0) == 1.0
    assert paired.mcnemar_exact(0, 6) == pytest.approx(2 / 64)  # 6:0 is the first below 0.05
    assert paired.mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert 0 < paired.mcnemar_exact(300, 900) < 1e-60  # exact integers: no overflow
    stats = pytest.importorskip("scipy.stats")
    for a, b in ((3, 14), (12, 20), (40, 41)):
        assert paired.mcnemar_exact(a, b) == pytest.approx(
            stats.binomtest(a, a + b, 0.5).pvalue, rel=1e-12)


def test_mde_is_connors_formula_solved_for_the_difference():
    za, zb = paired.Z95, paired.Z80
    d = paired.mde(100, 0.2)
    assert d == pytest.approx(0.123819, abs=1e-6)  # the closed form, by hand
    # Connor (1987): N = (z_a sqrt(psi) + z_b sqrt(psi - d^2))^2 / d^2 gives back N.
    assert (za * math.sqrt(0.2) + zb * math.sqrt(0.2 - d * d)) ** 2 / d ** 2 == pytest.approx(100)
    # Large N: the Wald limit (z_a + z_b) sqrt(psi / N).
    assert paired.mde(10 ** 8, 0.3) == pytest.approx((za + zb) * math.sqrt(0.3 / 1e8), rel=1e-3)
    # No discordance: the floor where every discordant pair favours one policy (psi = d).
    floor = paired.mde(400, 0.0)
    assert floor == pytest.approx(paired.mde(400, floor), rel=1e-9) and floor > 0
    assert paired.mde(0, 0.2) is None


def test_mde_has_power_080_in_simulation():
    rng = np.random.default_rng(0)
    for n, psi in ((400, 0.2), (1000, 0.1)):
        d = paired.mde(n, psi)
        counts = rng.multinomial(n, [(psi + d) / 2, (psi - d) / 2, 1 - psi], size=20000)
        plus, minus = counts[:, 0], counts[:, 1]
        z = (plus - minus) / np.sqrt(np.maximum(plus + minus, 1))  # McNemar's statistic
        assert np.mean(np.abs(z) > paired.Z95) == pytest.approx(0.8, abs=0.02)


def _simulate(rng, delta_range, tasks=20, episodes=20):
    """One paired evaluation: per task p_b ~ U(0.3, 0.6), p_a = p_b + U(delta_range); the two
    policies share the state's luck half the time. The true difference over tasks is the
    range's middle; on these tasks, the mean of p_a - p_b (returned last)."""
    p_b = rng.uniform(0.3, 0.6, tasks)
    p_a = p_b + rng.uniform(*delta_range, tasks)
    task = np.repeat(np.arange(tasks), episodes)
    u, v = rng.uniform(size=task.size), rng.uniform(size=task.size)
    a = u < p_a[task]
    b = np.where(rng.uniform(size=task.size) < 0.5, u, v) < p_b[task]
    return task, a, b, float(np.mean(p_a - p_b))


@pytest.mark.parametrize("delta_range,resample_tasks,low,high", [
    ((-0.25, 0.35), True, 0.91, 0.99),  # tasks differ: near nominal
    ((0.0, 0.1), True, 0.93, 1.0),  # episode noise dominates: conservative (counted twice)
    ((0.0, 0.1), False, 0.91, 0.98),  # tasks kept, the difference on these tasks: nominal
])
def test_clustered_bootstrap_covers_the_true_difference(delta_range, resample_tasks, low, high):
    rng = np.random.default_rng(1)
    hits = []
    for i in range(300):
        task, a, b, truth = _simulate(rng, delta_range)
        n, plus, minus = paired._cluster_counts([(task, a, b)], list(range(20)))
        reps = paired.bootstrap(n, plus, minus, 1000, i, resample_tasks)
        lo, hi = np.percentile(reps, [2.5, 97.5])
        hits.append(lo <= (sum(delta_range) / 2 if resample_tasks else truth) <= hi)
    assert low <= np.mean(hits) <= high


def episodes(task_id, seed, success):
    return {"task_id": list(task_id), "seed": list(seed), "success": list(success),
            "length": [10] * len(task_id), "jerk": [1.0] * len(task_id)}


def test_pairing_matches_states_and_refuses_different_ones():
    a = episodes([0, 0, 1, 1], [5, 6, 7, 8], [1, 0, 1, 1])
    b = episodes([1, 0, 1, 0], [8, 6, 7, 5], [0, 0, 1, 1])  # same states, other order
    task, sa, sb = paired.pair(a, b)
    assert task.tolist() == [0, 0, 1, 1]
    assert sa.tolist() == [True, False, True, True] and sb.tolist() == [True, False, True, False]
    with pytest.raises(paired.PairingError, match=r"episode 1 of a \(task 0, seed 6\) is not in b"):
        paired.pair(a, episodes([0, 0, 1, 1], [5, 9, 7, 8], [1] * 4))
    with pytest.raises(paired.PairingError, match=r"episode 4 of b \(task 2, seed 3\) is not in a"):
        paired.pair(a, episodes([0, 0, 1, 1, 2], [5, 6, 7, 8, 3], [1] * 5))
    with pytest.raises(paired.PairingError, match="repeats"):
        paired.pair(a, episodes([0, 0, 1, 1], [5, 5, 7, 8], [1] * 4))


def test_compare_pools_seeds_and_counts_the_discordant_pairs():
    # Two training seeds, tasks 0 (spatial) and 10 (goal), 4 states each.
    ids, seeds = [0] * 4 + [10] * 4, list(range(8))
    a1, b1 = episodes(ids, seeds, [1, 1, 1, 0, 1, 1, 0, 0]), episodes(ids, seeds, [1, 0, 0, 0] * 2)
    a2, b2 = episodes(ids, seeds, [1, 1, 0, 0] * 2), episodes(ids, seeds, [0, 1, 0, 1] * 2)
    d = paired.compare([a1, a2], [b1, b2])
    assert d["discordant"] == [3 + 2, 0 + 2]  # a-only, b-only, summed over the seeds
    assert d["delta"] == pytest.approx(3 / 16) and d["pairs"] == 16 and d["seeds"] == 2
    assert d["per_seed"] == pytest.approx([3 / 8, 0])
    assert d["sd"] == pytest.approx(np.std([3 / 8, 0], ddof=1))
    assert d["p_mcnemar"] == paired.mcnemar_exact(5, 2)
    assert d["discordant_rate"] == 7 / 16 and d["mde"] == paired.mde(16, 7 / 16)
    assert d["ci95"][0] <= d["delta"] <= d["ci95"][1] and d["interval"] == "paired bootstrap"
    assert d == paired.compare([a1, a2], [b1, b2])  # seeded: the tables are reproducible
    spatial = paired.compare([a1, a2], [b1, b2], "spatial")
    assert spatial["pairs"] == 8 and spatial["tasks"] == 1
    assert paired.compare([a1], [b1], "nope") is None


def _eval(k, n, eps=None):
    row = {"successes": k, "episodes": n, "success_rate": k / n, "mean_jerk": 1.0}
    return {"summary": {"overall": row, "suites": {"spatial": row}},
            **({"episodes": eps} if eps else {})}


def test_tables_pair_when_episodes_are_stored_else_fall_back_to_newcombe():
    ids, seeds = [0] * 6, list(range(6))
    a = _eval(5, 6, episodes(ids, seeds, [1, 1, 1, 1, 1, 0]))
    b = _eval(2, 6, episodes(ids, seeds, [1, 0, 0, 1, 0, 0]))
    d = tables.delta([a], [b], "overall")
    assert d["interval"] == "paired bootstrap" and d["discordant"] == [3, 0]
    assert render.p_cell(d) == f"{paired.mcnemar_exact(3, 0):.3f} (3/0)"
    assert not render.delta_cell(d).endswith("‡")
    old = tables.delta([_eval(5, 6)], [b], "overall")  # one side without episodes: unpaired
    assert old["interval"] == "newcombe" and old["p_mcnemar"] is None
    assert old["ci95"] == list(metrics.difference_interval(5, 6, 2, 6))
    assert old["mde"] == paired.mde(6, 2 * (2 / 6) * (4 / 6))
    assert render.delta_cell(old).endswith("‡") and render.p_cell(old) == "-"
    assert "Newcombe" in render._interval_text([old]) and "bootstrap" in render._interval_text([d])
    assert "independent outcomes" in render.mde_line(old, "overall")
    assert "6 pairs = 1 task(s) × 6 episodes × 1 seed(s)" in render.mde_line(d, "overall")
    with pytest.raises(paired.PairingError):
        tables.delta([a], [_eval(2, 6, episodes(ids, [9] + seeds[1:], [0] * 6))], "overall")


def test_compact_json_keeps_columns_on_one_line():
    x = {"summary": {"ci95": [0.1, 0.2]}, "episodes": {"success": [1, 0] * 500,
                                                       "jerk": [float("nan"), 2.5]}}
    text = report.dumps(x)
    assert len(text.splitlines()) == 9
    assert json.loads(text) == report.json_plain(x)
    assert json.loads(report.dumps({1: [], None: {}, "a": [[1], {"b": 2}]})) == json.loads(
        json.dumps({1: [], None: {}, "a": [[1], {"b": 2}]}))
