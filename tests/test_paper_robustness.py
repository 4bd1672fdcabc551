"""The paper tables' LIBERO-Plus table (scripts/paper_tables.py --perturb), without training or
MJX: synthetic per-episode robustness records with hand-computed success per family and in
total, paired deltas, McNemar p and the gain-vs-baseline correlation; the refusal to pair
records whose instances differ; the runner reusing robustness results already on disk; the
figure; bad options refused before anything is trained."""
import json
import os

import numpy as np
import pytest

from freqfm_jax import paper
from freqfm_jax.evaluation import paired, pipeline
from freqfm_jax.paper import cli, plan, render, runner, tables
from freqfm_jax.sim import perturb
from freqfm_jax.train import loop
from tests.test_paper_suites import evaluation, record_of, run_of
from tests.test_paper_tables import _row

TASKS = [0, 3]  # 2 episodes each; layout leaves task 3 out (its target starts on a fixture)
STATE = ["robot_init", "layout", "state_noise", "language"]
# Per family, level -> {task: outcomes}. Pooled over levels 1-2 (temporal / freqfm):
# robot_init 4/8 / 6/8 (freqfm-only 3, temporal-only 1), layout 1/4 / 4/4 (3 / 0),
# state_noise 6/8 / 6/8 (2 / 2), language 8/8 / 6/8 (0 / 2).
TEMPORAL = {
    0: {0: [1, 1], 3: [1, 0]},
    "robot_init": {1: {0: [1, 0], 3: [1, 0]}, 2: {0: [1, 0], 3: [0, 1]}},
    "layout": {1: {0: [1, 0]}, 2: {0: [0, 0]}},
    "state_noise": {1: {0: [1, 1], 3: [1, 0]}, 2: {0: [1, 1], 3: [0, 1]}},
    "language": {1: {0: [1, 1], 3: [1, 1]}, 2: {0: [1, 1], 3: [1, 1]}},
}
FREQFM = {
    0: {0: [1, 1], 3: [1, 1]},
    "robot_init": {1: {0: [1, 1], 3: [1, 0]}, 2: {0: [1, 1], 3: [1, 0]}},
    "layout": {1: {0: [1, 1]}, 2: {0: [1, 1]}},
    "state_noise": {1: {0: [1, 1], 3: [0, 1]}, 2: {0: [1, 1], 3: [1, 0]}},
    "language": {1: {0: [1, 1], 3: [1, 0]}, 2: {0: [1, 0], 3: [1, 1]}},
}


def robustness_result(outcomes, settings):
    """A robustness evaluation's results (robustness.evaluate's layout) from the outcomes."""
    out = {**evaluation(outcomes[0]), "settings": settings, "robustness": {},
           "families_left_out": list(perturb.IMAGE_FAMILIES)}
    for family in STATE:
        ids = [t for t in TASKS if perturb.applies(family, t)]
        levels = {"0": {"magnitude": perturb.magnitude(family, 0),
                        **evaluation({t: outcomes[0][t] for t in ids})}}
        for level, oc in outcomes[family].items():
            levels[str(level)] = {"magnitude": perturb.magnitude(family, level), **evaluation(oc)}
        out["robustness"][family] = {"task_ids": ids, "left_out": [t for t in TASKS
                                                                   if t not in ids],
                                     "levels": levels}
    return out


def fake_record():
    spec = {"spec": "all", "episodes_per_task": 2}
    runs = {}
    for variant, outcomes in (("temporal", TEMPORAL), ("freqfm", FREQFM)):
        level0 = evaluation(outcomes[0])
        evals = {"none": level0} if variant == "temporal" else {"stb": level0, "cfg": level0}
        runs[f"{variant}_pi0_s0"] = run_of(variant, evals, robustness=robustness_result(
            outcomes, {"perturb": "all"}))
    return record_of(runs, TASKS, 2, perturb=spec)


def test_libero_plus_table_numbers_and_figure(tmp_path):
    record = fake_record()
    render.write_outputs(str(tmp_path), record)
    rob = record["tables"]["robustness"]
    assert rob["families"] == STATE and rob["left_out"] == list(perturb.IMAGE_FAMILIES)
    assert rob["tasks_left_out"] == {"layout": [3]}
    rows = rob["backbones"]["pi0"]["rows"]
    assert list(rows) == ["unperturbed", *STATE, "total"]
    assert [rows[f]["temporal"]["success_rate"] for f in rows] == pytest.approx(
        [3 / 4, 0.5, 0.25, 0.75, 1.0, 19 / 28])
    assert [rows[f]["freqfm"]["success_rate"] for f in rows] == pytest.approx(
        [1.0, 0.75, 1.0, 0.75, 0.75, 22 / 28])
    assert rows["layout"]["freqfm"]["episodes"] == 4 and rows["total"]["temporal"]["episodes"] == 28
    # Δ paired on (task, seed, family:level): the discordant pairs counted by hand.
    delta = {f: rows[f]["delta"] for f in rows}
    assert {f: d["delta"] for f, d in delta.items()} == pytest.approx({
        "unperturbed": 0.25, "robot_init": 0.25, "layout": 0.75, "state_noise": 0.0,
        "language": -0.25, "total": 3 / 28})
    assert {f: d["discordant"] for f, d in delta.items()} == {
        "unperturbed": [1, 0], "robot_init": [3, 1], "layout": [3, 0], "state_noise": [2, 2],
        "language": [0, 2], "total": [8, 5]}
    assert delta["total"]["pairs"] == 28 and delta["layout"]["pairs"] == 4
    assert delta["layout"]["p_mcnemar"] == pytest.approx(0.25)  # 2 (1/2)^3
    assert delta["layout"]["ci95"][0] > 0 and delta["language"]["ci95"][1] <= 0
    assert delta["robot_init"]["ci95"][0] < 0.25 < delta["robot_init"]["ci95"][1]
    # r over the four families of Δ (0.25, 0.75, 0, -0.25) against temporal's success
    # (0.5, 0.25, 0.75, 1): sums of products of deviations -0.40625, squares 0.3125, 0.546875.
    corr = rob["backbones"]["pi0"]["correlation"]
    assert corr["n"] == 4
    assert corr["r"] == pytest.approx(-0.40625 / np.sqrt(0.3125 * 0.546875))
    # The markdown: the rows, the paired Δ, the correlation, the families left out.
    text = (tmp_path / "robustness.md").read_text()
    head = _row(text, "Family")
    assert head == ["Family", "π0† temporal (none)", "FreqFM (π0, stb)", "Δ (π0)",
                    "McNemar p (π0)"]
    layout = _row(text, "layout")
    assert layout[1].startswith("25.0 [") and layout[2].startswith("100.0 [")
    assert layout[3] == render.delta_cell(delta["layout"]) and layout[3].startswith("+75.0 [")
    assert layout[4] == "0.250 (3/0)"
    assert _row(text, "**Total** (perturbed)")[3].startswith("+10.7 [")
    assert _row(text, "r (Δ vs temporal success")[3] == f"{corr['r']:+.2f} (n = 4)"
    assert "Left out: camera, light, background, sensor_noise (image families" in text
    assert "layout leaves out tasks 3" in text
    # "all" on tasks that park nothing: distractors left out for that reason, not as an image one
    assert rob["inapplicable"] == ["distractors"]
    assert "Left out: distractors (perturbs none of these tasks" in text
    # The figure: a panel per family, success against level, a line per policy.
    with open(tmp_path / "robustness.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    fig = render.robustness_figure(record, tmp_path / "again.png")
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in axes] == STATE
    temporal_line, freqfm_line = (c.lines[0] for c in axes[1].containers)  # layout
    dodge = render.FIGURE_DODGE / 2  # two policies: either side of the level
    assert list(temporal_line.get_xdata()) == pytest.approx([-dodge, 1 - dodge, 2 - dodge])
    assert list(freqfm_line.get_xdata()) == pytest.approx([dodge, 1 + dodge, 2 + dodge])
    assert list(temporal_line.get_ydata()) == [100.0, 50.0, 0.0]
    assert list(freqfm_line.get_ydata()) == [100.0, 100.0, 100.0]
    assert temporal_line.get_linestyle() == "--" and freqfm_line.get_linestyle() == "-"


def test_pairing_refuses_other_instances():
    record = fake_record()
    rob = record["runs"]["freqfm_pi0_s0"]["robustness"]["robustness"]
    rob["robot_init"]["levels"]["2"]["episodes"]["seed"][1] += 1000  # another instance
    with pytest.raises(paired.PairingError, match=r"robustness, pi0, robot_init: initial "
                       r"states differ: episode 5 of a \(task 0, seed \d+, instance "
                       r"robot_init:2\) is not in b"):
        tables.compute_tables(record)
    record = fake_record()
    rob = record["runs"]["freqfm_pi0_s0"]["robustness"]["robustness"]
    rob["layout"]["levels"]["1"]["magnitude"] = {"shift_m": 0.03}
    with pytest.raises(paired.PairingError, match="layout level 1's magnitudes differ"):
        tables.compute_tables(record)
    record = fake_record()
    del record["runs"]["freqfm_pi0_s0"]["robustness"]["robustness"]["language"]
    with pytest.raises(paired.PairingError, match="pi0 seed 0, freqfm vs temporal: families "
                       "differ"):
        tables.compute_tables(record)


# --- the runner: results on disk are reused ---------------------------------------------------
def argv(out, perturb_spec="all"):
    return ["--config", "configs/debug.py", "--variants", "temporal,freqfm", "--backbones", "pi0",
            "--seeds", "0", "--steps", "30", "--episodes", "2", "--tasks", "0,3", "--out", out,
            "--set", f"data.dir={out}/data", "--set", "eval.max_steps=10",
            "--perturb", perturb_spec]


def _write(directory, result):
    os.makedirs(directory, exist_ok=True)
    with open(os.path.join(directory, "results.json"), "w") as f:
        json.dump(result, f)


def finished_on_disk(out):
    """The plan's runs as a killed command leaves them: trained, exported, evaluated, robustness
    evaluated (each results.json with the settings the plan wants), no result.json yet."""
    runs, _ = plan.make_plan(cli.parse_args(argv(out)))
    for run in runs:
        outcomes = TEMPORAL if run.variant == "temporal" else FREQFM
        os.makedirs(run.path("export"))
        with open(run.path("train.json"), "w") as f:
            json.dump({"step": 30, "metrics": {}, "export": run.path("export"), "wall_s": 1.0},
                      f)
        for g in run.guidances:
            _write(run.path(f"eval_{g}"), {**evaluation(outcomes[0]),
                                           "settings": run.eval_settings(g)})
        _write(run.path(plan.ROBUSTNESS_DIR),
               robustness_result(outcomes, run.robustness_settings()))
    return runs


def test_runner_reuses_robustness_results_on_disk(tmp_path, monkeypatch):
    out = str(tmp_path / "results")
    runs = finished_on_disk(out)
    assert [r.perturb for r in runs] == [{"spec": "all", "episodes_per_task": 2}] * 2

    def boom(*args, **kwargs):
        raise AssertionError("trained or evaluated although nothing was to do")
    monkeypatch.setattr(loop, "train", boom)
    monkeypatch.setattr(pipeline, "run", boom)
    # In the evaluation pool (nothing compiles here: every result is on disk).
    record = paper.main(argv(out) + ["--eval_workers", "2"])
    assert record["skipped"] == []  # no result.json yet: each run is finished from its files
    assert record["plan"]["perturb"] == {"spec": "all", "episodes_per_task": 2}
    saved = record["runs"]["freqfm_pi0_s0"]["robustness"]
    assert saved["dir"] == os.path.join(out, "runs", "freqfm_pi0_s0", "robustness")
    assert saved["settings"]["perturb"] == "all" and saved["settings"]["guidance"] == "stb"
    rows = record["tables"]["robustness"]["backbones"]["pi0"]["rows"]
    assert rows["total"]["delta"]["delta"] == pytest.approx(3 / 28)
    assert os.path.exists(os.path.join(out, "robustness.png"))
    assert _row(open(os.path.join(out, "robustness.md")).read(), "layout")[3].startswith("+75.0")
    # A rerun finds every run finished, robustness included.
    again = paper.main(argv(out))
    assert sorted(again["skipped"]) == ["freqfm_pi0_s0", "temporal_pi0_s0"]
    # Another spec is another evaluation: the finished runs are not finished for it.
    runs, _ = plan.make_plan(cli.parse_args(argv(out, "robot_init")))
    assert all(runner.finished_result(r) is None for r in runs)
    with pytest.raises(AssertionError, match="nothing was to do"):
        runner.evaluate_robustness(runs[0], lambda m: None)


def test_bad_perturb_options_fail_before_training(tmp_path):
    out = str(tmp_path / "out")
    cases = [(["--perturb", "camera"], "--perturb: the camera perturbation changes camera "
              "images"),
             (["--perturb", "light:9"], "--perturb: perturbation level must be an integer"),
             (["--perturb", "layout", "--tasks", "3"], "layout perturbation applies to none"),
             (["--perturb_episodes", "3"], "add --perturb"),
             (["--perturb", "all", "--perturb_episodes", "0"], "--perturb_episodes: episodes "
              "per task"),
             (["--perturb", "all", "--variants", "no_source"], "add one of them")]
    for extra, message in cases:
        base = ["--config", "configs/debug.py", "--backbones", "pi0", "--tasks", "0", "--out",
                out]
        with pytest.raises(paper.UsageError, match=message):
            paper.main(base + extra)
    assert not os.path.exists(out)


def test_robustness_runs_at_the_scales_the_sweep_selected(tmp_path):
    out = str(tmp_path / "results")
    runs, _ = plan.make_plan(cli.parse_args(argv(out) + ["--sweep", "--lambda0s", "1,2",
                                                         "--betas", "0.5,inf"]))
    freqfm, temporal = (next(r for r in runs if r.variant == v) for v in ("freqfm", "temporal"))
    assert freqfm.robustness_settings() is None  # before its sweep: not known yet
    _write(freqfm.path("eval_stb"), {"settings": freqfm.eval_settings("stb"),
                                     "sweep": {"selected": {"lambda0": 2.0, "beta": 0.5}}})
    wanted = freqfm.robustness_settings()
    assert (wanted["guidance"], wanted["lambda0"], wanted["beta"]) == ("stb", 2.0, 0.5)
    assert wanted["perturb"] == "all" and wanted["episodes_per_task"] == 2
    assert temporal.robustness_settings()["guidance"] == "none"  # unguided: nothing swept
