"""scripts/paper_tables.py end to end on configs/debug.py (2 variants x 1 backbone, 30 train steps,
2 episodes of task 0 of at most 10 agent steps): the tables exist and start with the command,
every delta is recomputed from results.json (paired on the stored per-episode outcomes), a rerun
skips finished runs, the jerk study evaluates its grid, and bad names or changed settings fail
before any training; the jerk table from a fake results set and from committed old results."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from freqfm_jax import paper
from freqfm_jax.evaluation import metrics, paired, pipeline, report
from freqfm_jax.evaluation import rollout as rollout_lib
from freqfm_jax.paper import cli, plan, render, runner
from freqfm_jax.sim import tasks
from freqfm_jax.train import loop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "paper_tables.py")

STEPS = 30  # the train step of tests/test_evaluation.py (same config): a persistent-cache hit
RUNS = ("temporal_pi0_s0", "freqfm_pi0_s0")


def argv(out, data, steps=STEPS, variants="temporal,freqfm", extra=()):
    return ["--config", "configs/debug.py", "--variants", variants, "--backbones", "pi0",
            "--seeds", "0", "--steps", str(steps), "--episodes", "2", "--tasks", "0",
            "--out", out, "--set", f"data.dir={data}", "--set", "eval.max_steps=10",
            "--set", "train.log_every=10", "--set", "train.ckpt_every=30",
            "--eval_workers", "0", *extra]  # XLA:CPU aborted compiling in a worker thread (CI)


def copy_results(out, tmp_path):
    """A copy of the fixture's results dir that a test may change."""
    copy = str(tmp_path / "results")
    shutil.copytree(out, copy)
    return copy


def refuse_work(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("trained or evaluated although nothing was to do")
    monkeypatch.setattr(loop, "train", boom)
    monkeypatch.setattr(pipeline, "run", boom)


@pytest.fixture(scope="module")
def produced(tmp_path_factory):
    """The command's outputs, and the EnvCache each of its evaluations ran in."""
    tmp = tmp_path_factory.mktemp("paper_tables")
    out, data = str(tmp / "results"), str(tmp / "data")
    caches, evaluate = [], pipeline.run

    def recorded(*args, **kwargs):
        caches.append(kwargs["envs"])
        return evaluate(*args, **kwargs)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "run", recorded)
        record = paper.main(argv(out, data))
    with open(os.path.join(out, "results.json")) as f:
        saved = json.load(f)
    return out, data, record, saved, caches


def _md(out, name):
    with open(os.path.join(out, name)) as f:
        return f.read()


def _row(text, first_cell):
    """The cells of the first markdown table row whose first cell starts with first_cell."""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0].startswith(first_cell):
            return cells
    raise AssertionError(f"no row {first_cell!r} in\n{text}")


@pytest.mark.slow
def test_tables_exist_and_record_the_run(produced):
    out, _, record, saved, _ = produced
    for name in ("main.md", "ablations.md", "jerk.md"):
        assert _md(out, name).splitlines()[0] == f"`{saved['command']}`"
    assert saved["command"].startswith("python scripts/paper_tables.py --config configs/debug.py")
    assert saved["argv"] == record["argv"]
    assert len(saved["git"]["commit"]) == 40 and saved["date"]
    assert saved["plan"]["seeds"] == [0] and saved["plan"]["steps"] == STEPS
    assert saved["plan"]["selection"]["task_ids"] == [0]
    assert sorted(saved["runs"]) == sorted(RUNS) and saved["skipped"] == []
    for name in RUNS:
        run = saved["runs"][name]
        assert run["train"]["step"] == STEPS
        assert run["dir"] == os.path.join(out, "runs", name)
        assert os.path.exists(os.path.join(run["dir"], "result.json"))
        for guidance, ev in run["evals"].items():
            overall = ev["summary"]["overall"]
            assert overall["episodes"] == 2 and 0 <= overall["successes"] <= 2
            assert overall["mean_jerk_joint"] > 0 and overall["mean_jerk_action"] > 0
            sampler = ev.get("sampler")  # guided evaluations only: per frequency, 2 episodes
            assert (sampler is None) == (guidance == "none")  # of 10 agent steps, 5 a chunk
            if sampler:
                assert sampler["chunks"] == 4 and len(sampler["clip_rate"]) == 10
                assert all(0 <= c <= 1 for c in sampler["clip_rate"])
                assert all(b > 0 for b in sampler["w0_norm_minv"])
                if guidance == "cfg":
                    assert sampler["clip_rate"] == [0.0] * 10
    # Each variant with its own guidance; the freqfm policy also under standard CFG.
    temporal, freqfm = (saved["runs"][n] for n in RUNS)
    assert temporal["main_guidance"] == "none" and sorted(temporal["evals"]) == ["none"]
    assert freqfm["main_guidance"] == "stb" and sorted(freqfm["evals"]) == ["cfg", "stb"]
    cfg_s, stb_s = freqfm["evals"]["cfg"]["settings"], freqfm["evals"]["stb"]["settings"]
    assert cfg_s["lambda0"] == stb_s["lambda0"]
    # Every evaluation ran in one EnvCache: runs of one architecture share compiled programs.
    caches = produced[4]
    assert len(caches) == 3 and all(c is caches[0] for c in caches)
    assert isinstance(caches[0], rollout_lib.EnvCache)


@pytest.mark.slow
def test_deltas_are_recomputed_from_results_json(produced):
    out, _, _, saved, _ = produced
    temporal_eval = saved["runs"]["temporal_pi0_s0"]["evals"]["none"]
    freqfm_eval = saved["runs"]["freqfm_pi0_s0"]["evals"]["stb"]
    temporal, freqfm = temporal_eval["summary"], freqfm_eval["summary"]
    for ev in (temporal_eval, freqfm_eval):  # per-episode outcomes, as results.json stored them
        assert ev["episodes"]["task_id"] == [0, 0] and len(ev["episodes"]["seed"]) == 2
        with open(os.path.join(ev["dir"], "results.json")) as f:
            assert json.load(f)["episodes"] == ev["episodes"]
    main = saved["tables"]["main"]["pi0"]
    groups = saved["tables"]["groups"]
    assert groups == ["spatial", "overall"]
    text = _md(out, "main.md")
    delta_row, f_row = _row(text, "**Δ**"), _row(text, "FreqFM (π0")
    for i, group in enumerate(groups):
        f, t = report.group_row(freqfm, group), report.group_row(temporal, group)
        delta = f["success_rate"] - t["success_rate"]
        d = main["delta"][group]
        assert d["delta"] == pytest.approx(delta, abs=1e-12)
        assert d == paired.compare([freqfm_eval["episodes"]], [temporal_eval["episodes"]], group)
        assert d["interval"] == "paired bootstrap" and d["pairs"] == 2
        assert d["p_mcnemar"] == paired.mcnemar_exact(*d["discordant"])
        assert delta_row[1 + i].startswith(f"{100 * delta:+.1f} [")
        assert _row(text, "McNemar p")[1 + i] == render.p_cell(d)
        assert _row(text, "MDE")[1 + i] == render.mde_cell(d)
        assert f_row[1 + i].startswith(f"{100 * f['success_rate']:.1f} [")
        assert main["rows"]["freqfm"][group]["ci95"] == list(
            metrics.wilson_interval(f["successes"], f["episodes"]))
    assert "MDE (overall, FreqFM vs temporal; α = 0.05 two-sided, power 0.8)" in text
    assert "paired bootstrap interval" in text and "Newcombe" not in text
    overall = freqfm["overall"]["success_rate"] - temporal["overall"]["success_rate"]
    abl = saved["tables"]["ablations"]["pi0"]
    assert abl["freqfm"]["delta_vs_temporal"]["delta"] == pytest.approx(overall, abs=1e-12)
    assert abl["temporal"]["delta_vs_freqfm"]["delta"] == pytest.approx(-overall, abs=1e-12)
    assert abl["freqfm"]["delta_vs_freqfm"] is None
    atext = _md(out, "ablations.md")
    header = _row(atext, "Variant")
    assert header[-3:] == ["McNemar p vs FreqFM", "McNemar p vs temporal",
                           "MDE vs FreqFM (points)"]
    f_abl = _row(atext, "FreqFM")
    assert f_abl[header.index("Δ vs temporal (overall)")].startswith(f"{100 * overall:+.1f} [")
    assert f_abl[-2] == render.p_cell(abl["freqfm"]["delta_vs_temporal"])
    assert f_abl[-1] == render.mde_cell(abl["freqfm"]["delta_vs_temporal"])
    # jerk.md: the same freqfm policy under CFG and STB-CFG, both jerk measures.
    cfg = saved["runs"]["freqfm_pi0_s0"]["evals"]["cfg"]["summary"]["overall"]
    jerk = saved["tables"]["jerk"]["pi0"]
    jtext = _md(out, "jerk.md")
    header, stb_row = _row(jtext, "Guidance"), _row(jtext, "STB-CFG")
    for m, column in (("action", "Action jerk"), ("joint", "Joint jerk (rad/s³)")):
        key = f"mean_jerk_{m}"
        assert jerk["cfg"]["overall"][key] == cfg[key]
        assert jerk["stb"]["overall"][key] == freqfm["overall"][key]
        assert jerk["stb_vs_cfg_jerk"][m] == pytest.approx(
            freqfm["overall"][key] / cfg[key] - 1, rel=1e-12)
        assert _row(jtext, "Standard CFG")[header.index(column)] == report.jerk_cell(
            jerk["cfg"]["overall"], m)
        assert (stb_row[header.index(f"{column.split(' (')[0]} vs CFG")]
                == f"{100 * jerk['stb_vs_cfg_jerk'][m]:+.1f}%")
    clip = freqfm_eval["sampler"]["clip_rate"]
    assert stb_row[header.index("Clip rate %")] == f"{100 * sum(clip) / len(clip):.1f}"
    d = jerk["stb_minus_cfg_success"]
    assert d == paired.compare([freqfm_eval["episodes"]],
                               [saved["runs"]["freqfm_pi0_s0"]["evals"]["cfg"]["episodes"]])
    assert stb_row[-2:] == [render.delta_cell(d), render.p_cell(d)]
    assert "MDE (overall success, STB-CFG vs CFG" in jtext


@pytest.mark.slow
def test_rerun_skips_finished_runs(produced, monkeypatch):
    out, data, _, saved, _ = produced
    stamps = {n: os.path.getmtime(os.path.join(out, "runs", n, "result.json")) for n in RUNS}
    refuse_work(monkeypatch)
    again = paper.main(argv(out, data))
    assert sorted(again["skipped"]) == sorted(RUNS)
    with open(os.path.join(out, "results.json")) as f:
        assert json.load(f)["runs"] == saved["runs"]
    assert stamps == {n: os.path.getmtime(os.path.join(out, "runs", n, "result.json"))
                      for n in RUNS}


@pytest.mark.slow
def test_no_budget_reuses_the_freqfm_policy_and_its_cfg_evaluation(produced, monkeypatch):
    out, data, _, saved, _ = produced
    refuse_work(monkeypatch)  # no_budget trains as freqfm; freqfm's CFG run is already on disk
    again = paper.main(argv(out, data, variants="temporal,freqfm,no_budget"))
    run = again["runs"]["no_budget_pi0_s0"]
    assert run["evals"]["cfg"]["summary"] == saved["runs"]["freqfm_pi0_s0"]["evals"]["cfg"][
        "summary"]
    assert run["train"] == saved["runs"]["freqfm_pi0_s0"]["train"]


@pytest.mark.slow
def test_a_plan_without_freqfm_still_reuses_its_policy_for_no_budget(produced, tmp_path,
                                                                     monkeypatch):
    out, data, _, saved, _ = produced
    copy = copy_results(out, tmp_path)
    shutil.rmtree(os.path.join(copy, "runs", "no_budget_pi0_s0"), ignore_errors=True)
    refuse_work(monkeypatch)  # freqfm's policy and its CFG evaluation are on disk under its name
    again = paper.main(argv(copy, data, variants="temporal,no_budget"))
    assert sorted(again["runs"]) == ["no_budget_pi0_s0", "temporal_pi0_s0"]
    run, source = again["runs"]["no_budget_pi0_s0"], saved["runs"]["freqfm_pi0_s0"]
    assert run["train"] == source["train"]
    assert run["evals"]["cfg"]["summary"] == source["evals"]["cfg"]["summary"]
    assert not os.path.exists(os.path.join(copy, "runs", "no_budget_pi0_s0", "export"))


@pytest.mark.slow
def test_tables_only_writes_the_finished_runs_and_trains_nothing(produced, tmp_path,
                                                                 monkeypatch):
    out, data, _, saved, _ = produced
    copy = copy_results(out, tmp_path)
    refuse_work(monkeypatch)  # no_source is planned but not finished: left out, not trained
    again = paper.main(argv(copy, data, variants="temporal,freqfm,no_source",
                            extra=("--tables_only",)))
    assert sorted(again["runs"]) == sorted(RUNS)
    assert again["runs"]["freqfm_pi0_s0"]["made_by"]["command"] == saved["command"]
    text = _md(copy, "ablations.md")
    assert "· 2/3 runs finished" in text
    assert f"- runs made by `{saved['command']}` (commit {saved['git']['commit'][:12]}" in text
    assert _row(text, "&emsp;w/o Matched Source")[2:] == ["-"] * 7
    assert _row(text, "FreqFM")[2] == _row(_md(out, "ablations.md"), "FreqFM")[2]
    assert not os.path.exists(os.path.join(copy, "runs", "no_source_pi0_s0"))


@pytest.mark.slow
def test_sweep_selects_lambda0_then_beta_on_validation_and_cfg_reuses_lambda0(
        produced, tmp_path, monkeypatch):
    out, data, _, saved, _ = produced
    copy = copy_results(out, tmp_path)
    monkeypatch.setattr(loop, "train", lambda *a, **k: pytest.fail("trained a finished run"))
    sweep_argv = argv(copy, data, extra=("--sweep", "--lambda0s", "1,0", "--betas", "0.5,inf"))
    record = paper.main(sweep_argv)
    evals = record["runs"]["freqfm_pi0_s0"]["evals"]
    sw = evals["stb"]["sweep"]
    # Stage 1: each lambda0 at beta = inf (standard CFG); the best, ties to the smaller one.
    assert [(r["lambda0"], r["beta"]) for r in sw["lambda0"]] == [(1.0, "inf"), (0.0, "inf")]
    rates = {r["lambda0"]: r["success_rate"] for r in sw["lambda0"]}
    best = min(rates, key=lambda lam: (-rates[lam], lam))
    assert sw["selected"]["lambda0"] == best
    # Stage 2: each beta at the frozen lambda0; the test run and standard CFG at the choice.
    assert [(r["lambda0"], r["beta"]) for r in sw["beta"]] == [(best, 0.5), (best, "inf")]
    assert all(r["summary"]["overall"]["episodes"] == 2 for r in sw["lambda0"] + sw["beta"])
    assert evals["stb"]["scales"] == sw["selected"]
    assert evals["cfg"]["scales"]["lambda0"] == best
    assert evals["stb"]["settings"]["sweep"] == {"lambda0s": [1.0, 0.0], "betas": [0.5, "inf"]}
    # The unguided temporal policy is not swept and keeps its evaluation.
    assert (record["runs"]["temporal_pi0_s0"]["evals"]["none"]["summary"]
            == saved["runs"]["temporal_pi0_s0"]["evals"]["none"]["summary"])
    cells = _row(_md(copy, "sweep.md"), "FreqFM")
    assert cells[:2] == ["FreqFM", "0"] and len(cells) == 6
    assert [c.endswith("*") for c in cells[2:4]] == [best == 1.0, best == 0.0]
    assert sum(c.endswith("*") for c in cells[4:]) == 1
    # Stage 2's clip rate per point, the mean over k of what each point's sampler measured:
    # at beta = inf nothing is ever clipped.
    clip_table = _md(copy, "sweep.md").split("Stage 2's clip rate")[1]
    clip_cells = _row(clip_table, "FreqFM")
    assert clip_cells[2:] == [f"{100 * np.mean(r['sampler']['clip_rate']):.2f}"
                              for r in sw["beta"]]
    assert clip_cells[-1] == "0.00"
    assert f"λ0 = {best:g} (selected on the validation split)" in _md(copy, "jerk.md")
    # sweep.png draws the same numbers: stage 1 by lambda0, stage 2 by beta with inf last.
    with open(os.path.join(copy, "sweep.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    lam_ax, beta_ax = render.sweep_figure(record, tmp_path / "sweep.png").axes

    def points(ax):  # the drawn points (the error bars' caps are lines of their own)
        return [(list(ln.get_xdata()), list(ln.get_ydata())) for ln in ax.lines
                if ln.get_marker() == "o"]
    (lam_x, lam_y), (ring_x, ring_y) = points(lam_ax)
    assert lam_x == [0.0, 1.0] and lam_y == [100 * rates[0.0], 100 * rates[1.0]]
    assert ring_x == [best] and ring_y == [100 * rates[best]]
    # each point's 95% Wilson interval as its error bar
    (bars,) = [c for c in lam_ax.collections if len(c.get_segments()) == 2]
    for (lam, seg) in zip((0.0, 1.0), bars.get_segments()):
        row = next(r for r in sw["lambda0"] if r["lambda0"] == lam)
        np.testing.assert_allclose([seg[0][1], seg[1][1]],
                                   [100 * x for x in row["summary"]["overall"]["ci95"]])
    beta_rates = [100 * r["success_rate"] for r in sw["beta"]]  # grid 0.5, inf
    assert points(beta_ax)[0][1] == beta_rates
    assert [t.get_text() for t in beta_ax.get_xticklabels()] == ["0.5", "∞ (CFG)"]
    assert "selected on the validation split (sweep.md)" in _md(copy, "main.md")
    # A rerun does nothing; without --sweep the swept evaluations do not stand in.
    refuse_work(monkeypatch)
    assert sorted(paper.main(sweep_argv)["skipped"]) == sorted(RUNS)
    runs, _ = plan.make_plan(cli.parse_args(argv(copy, data)))
    freqfm = next(r for r in runs if r.name == "freqfm_pi0_s0")
    assert runner.finished_result(freqfm) is None
    # nor at other validation episodes: --sweep_episodes is recorded with the grids
    runs, _ = plan.make_plan(cli.parse_args([*sweep_argv, "--sweep_episodes", "1"]))
    freqfm = next(r for r in runs if r.name == "freqfm_pi0_s0")
    assert freqfm.sweep["episodes_per_task"] == 1 and runner.finished_result(freqfm) is None
    # Tables of such a plan have no swept run: sweep.png of the earlier command goes with it.
    paper.main([*sweep_argv, "--sweep_episodes", "1", "--tables_only"])
    assert "no swept run finished yet" in _md(copy, "sweep.md")
    assert not os.path.exists(os.path.join(copy, "sweep.png"))
    with pytest.raises(paper.UsageError, match="grids of --sweep and --jerk_study"):
        paper.main(argv(copy, data, extra=("--lambda0s", "1")))
    with pytest.raises(paper.UsageError, match="lambda0 must be a finite number"):
        paper.main(argv(copy, data, extra=("--sweep", "--lambda0s", "inf")))


@pytest.mark.slow
def test_jerk_study_evaluates_the_grid_and_the_expert_floor(produced, tmp_path, monkeypatch):
    out, data, _, saved, _ = produced
    copy = copy_results(out, tmp_path)
    monkeypatch.setattr(loop, "train", lambda *a, **k: pytest.fail("trained a finished run"))
    # The experts' evaluation itself is tests/test_evaluation.py's (an MJX program of its own
    # to compile): here one with known jerks, written where and as run_expert writes it.
    calls = []

    def fake_expert(task_ids, episodes, split, max_steps, out, log, deterministic, init_states):
        calls.append((task_ids, episodes, split, max_steps, deterministic, init_states))
        wait, steps = rollout_lib.NUM_WAIT_STEPS, max_steps
        t = np.arange(wait + steps, dtype=np.float64)[None, :, None]
        action = np.repeat(0.001 * t ** 3 * np.ones(7), 2, axis=0)  # action jerk 6e-3 sqrt(6)
        r = rollout_lib.Rollouts(
            np.zeros(2, np.int32), tasks.seeds(0, split, episodes), np.ones(2, bool),
            np.zeros(2, bool), np.full(2, wait + steps), np.zeros_like(action),
            np.ones((2, wait + steps), bool), wait, action=action)
        return report.write(out, {"summary": metrics.summarize(r), "episodes":
                                  metrics.episode_outcomes(r), "settings": {
                                      "agent": "expert", "split": split,
                                      "episodes_per_task": episodes, "task_ids": task_ids,
                                      "max_steps": max_steps,
                                      "deterministic": deterministic}})
    monkeypatch.setattr(pipeline, "run_expert", fake_expert)
    study_argv = argv(copy, data, extra=("--jerk_study", "--lambda0s", "0,1",
                                         "--betas", "0.5,inf"))
    record = paper.main(study_argv)
    assert calls == [([0], 2, "test", 10, True, "registry")]
    run = record["runs"]["freqfm_pi0_s0"]
    # lambda0 = 0 once, then CFG and STB-CFG at the finite beta (beta = inf is the CFG row).
    assert [(p["guidance"], p["lambda0"], p["beta"]) for p in run["study"]] == [
        ("cfg", 0.0, "inf"), ("cfg", 1.0, "inf"), ("stb", 1.0, 0.5)]
    for p in run["study"]:
        name = plan.point_name((p["guidance"], p["lambda0"], float(p["beta"])))
        assert p["dir"] == os.path.join(copy, "runs", "freqfm_pi0_s0", plan.STUDY_DIR, name)
        with open(os.path.join(p["dir"], "results.json")) as f:
            written = json.load(f)
        assert written["episodes"] == p["episodes"]
        # the points ran side by side in one rollout (CFG's as STB-CFG's at beta = inf)
        assert written["settings"]["side_by_side"] == 3
        assert p["summary"]["overall"]["episodes"] == 2 and p["sampler"]["chunks"] == 4
    unguided, cfg, stb = run["study"]
    assert unguided["sampler"]["w0_norm_minv"] == [0.0] * 10  # w0 = 0 at lambda0 = 0
    # CFG ignores beta: the study's CFG at lambda0 = 1 is the eval_cfg run of the same policy.
    assert cfg["episodes"] == saved["runs"]["freqfm_pi0_s0"]["evals"]["cfg"]["episodes"]
    assert stb["scales"] == {"lambda0": 1.0, "beta": 0.5}
    # The experts on the same initial states: the floor.
    expert = record["expert"]
    assert expert["dir"] == os.path.join(copy, plan.EXPERT_DIR)
    assert expert["episodes"]["seed"] == cfg["episodes"]["seed"]
    grid = _md(copy, "jerk.md")
    head, row = _row(grid, "Sampling"), _row(grid, "Scripted expert (floor)")
    assert row[head.index("Action jerk")] == f"{6e-3 * np.sqrt(6):.4g}"
    assert row[head.index("Joint jerk (rad/s³)")] == "0"
    table = record["tables"]["jerk"]["pi0"]["study"]
    assert [m["lambda0"] for m in table["matched"]] == [1.0]
    # A rerun evaluates nothing.
    refuse_work(monkeypatch)
    monkeypatch.setattr(pipeline, "run_grid", lambda *a, **k: pytest.fail("re-evaluated"))
    monkeypatch.setattr(pipeline, "run_expert", lambda *a, **k: pytest.fail("re-evaluated"))
    assert sorted(paper.main(study_argv)["skipped"]) == sorted(RUNS)
    # At episodes of its own (--study_episodes) the study is another: this one is not it.
    runs, _ = plan.make_plan(cli.parse_args([*study_argv, "--study_episodes", "1"]))
    freqfm = next(r for r in runs if r.name == "freqfm_pi0_s0")
    assert runner.finished_result(freqfm) is None


def test_study_episodes_are_the_jerk_studys_own(tmp_path):
    """--study_episodes: the jerk study's evaluations and its expert floor at their own
    episodes per task (the first of the test's states), the main evaluations at --episodes."""
    out, data = str(tmp_path / "out"), str(tmp_path / "data")
    study = ("--jerk_study", "--lambda0s", "0,1", "--betas", "0.5,inf")
    runs, made = plan.make_plan(cli.parse_args(argv(out, data,
                                                    extra=(*study, "--study_episodes", "1"))))
    freqfm = next(r for r in runs if r.variant == "freqfm")
    assert made["jerk_study"]["episodes_per_task"] == 1
    assert [freqfm.study_settings(p)["episodes_per_task"]
            for p in plan.study_points(freqfm.study)] == [1, 1, 1]
    assert freqfm.eval_settings("stb")["episodes_per_task"] == 2
    assert plan.study_selection(made["selection"], made["jerk_study"]) == {
        **made["selection"], "episodes_per_task": 1}
    _, default = plan.make_plan(cli.parse_args(argv(out, data, extra=study)))
    assert plan.study_selection(default["selection"], default["jerk_study"]) == \
        default["selection"]
    assert list(tasks.seeds(0, "test", 1)) == list(tasks.seeds(0, "test", 2)[:1])  # the first
    with pytest.raises(paper.UsageError, match="--study_episodes sets the jerk study's"):
        paper.main(argv(out, data, extra=("--study_episodes", "1")))
    # --study_seeds: the study of those seeds' policies only, recorded with its grids
    runs, made = plan.make_plan(cli.parse_args(argv(out, data, extra=(
        *study, "--seeds", "0,1", "--study_seeds", "1"))))
    assert {r.name: r.study is not None for r in runs if r.variant == "freqfm"} == {
        "freqfm_pi0_s0": False, "freqfm_pi0_s1": True}
    assert made["jerk_study"]["seeds"] == [1]
    with pytest.raises(paper.UsageError, match="--study_seeds 2: not all of them are in"):
        paper.main(argv(out, data, extra=(*study, "--study_seeds", "2")))
    with pytest.raises(paper.UsageError, match="--study_seeds names the jerk study's seeds"):
        paper.main(argv(out, data, extra=("--study_seeds", "0")))


@pytest.mark.slow
def test_changed_training_settings_fail_before_training(produced, monkeypatch):
    out, data, _, _, _ = produced
    refuse_work(monkeypatch)
    with pytest.raises(paper.UsageError, match=r"train\.steps: on disk 30, now 31"):
        paper.main(argv(out, data, steps=STEPS + 1))


def test_bad_names_fail_before_training(tmp_path, monkeypatch):
    refuse_work(monkeypatch)
    out, data = str(tmp_path / "out"), str(tmp_path / "data")
    cases = [
        ({"variants": "freqfm,nope"},
         "--variants: unknown name 'nope'; choose from freqfm, temporal"),
        ({"variants": "freqfm,freqfm"}, "repeat"),
        ({"extra": ("--backbones", "pi1")}, "unknown name 'pi1'"),
        ({"extra": ("--set", "model.nope=1")}, "--set model.nope: unknown config field"),
        ({"extra": ("--set", "train.steps=5")}, "set by --steps"),
        ({"extra": ("--set", "flow.rho=2")}, "flow.rho"),
        ({"extra": ("--tasks", "99")}, "99"),
        ({"extra": ("--seeds", "0,x")}, "--seeds"),
        ({"extra": ("--sweep_episodes", "5")}, "add --sweep"),
        ({"extra": ("--sweep", "--sweep_episodes", "0")}, "episodes per task must be an integer"),
    ]
    for kwargs, message in cases:
        with pytest.raises(paper.UsageError, match=message):
            paper.main(argv(out, data, **kwargs))
    assert not os.path.exists(out) and not os.path.exists(data)


def test_command_line_error_exits_with_the_message(tmp_path):
    proc = subprocess.run([sys.executable, SCRIPT, "--variants", "freqfm,nope", "--out",
                           str(tmp_path / "out")], cwd=str(tmp_path), capture_output=True,
                          text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"), check=False)
    assert proc.returncode != 0
    assert "unknown name 'nope'" in proc.stderr
    assert not os.path.exists(tmp_path / "out")


def test_delta_statistics():
    # Newcombe (1998), Table II, example (a): 56/70 vs 48/80 -> 0.0524 to 0.3339 (method 10).
    low, high = metrics.difference_interval(56, 70, 48, 80)
    assert (low, high) == pytest.approx((0.0524, 0.3339), abs=1e-4)
    assert metrics.difference_interval(0, 5, 0, 5)[0] < 0 < metrics.difference_interval(0, 5,
                                                                                        0, 5)[1]

    def summary(k, n):
        row = {"successes": k, "episodes": n, "success_rate": k / n, "mean_jerk": float(k + 1)}
        return {"overall": row, "suites": {"spatial": row}}
    a, b = [summary(6, 10), summary(8, 10)], [summary(5, 10), summary(5, 10)]
    d = report.paired_delta(a, b, "overall")
    assert d["per_seed"] == pytest.approx([0.1, 0.3]) and d["delta"] == pytest.approx(0.2)
    assert d["sd"] == pytest.approx(0.1 * 2 ** 0.5)
    assert d["ci95"] == list(metrics.difference_interval(14, 20, 10, 20))
    s = report.seed_stats(a, "spatial")
    assert s["success_rate"] == pytest.approx(0.7) and s["successes"] == 14
    assert s["ci95"] == list(metrics.wilson_interval(14, 20))
    # Rows written before the action jerk: "mean_jerk" is the joints'; no action jerk.
    assert s["mean_jerk_joint"] == 8.0 and s["mean_jerk_action"] is None
    assert report.rate_cell(s).startswith("70.0 ± 14.1 [")
    assert report.delta_cell(d).startswith("+20.0 ± 14.1 [")
    assert report.seed_stats(a, "goal") is None and report.delta_cell(None) == "-"


# --- the jerk table from a small fake results set (no training) -------------------------------
def fake_eval(outcomes, jerk_action, jerk_joint, sampler=None, scales=(1.0, "inf")):
    """An evaluation record of task 0 with these per-episode outcomes and mean jerks."""
    n, k = len(outcomes), sum(outcomes)
    row = {"episodes": n, "successes": k, "success_rate": k / n,
           "ci95": list(metrics.wilson_interval(k, n)), "mean_jerk_joint": jerk_joint,
           "mean_jerk_action": jerk_action, "mean_length": 20.0}
    rec = {"summary": {"tasks": [], "suites": {"spatial": row}, "overall": row},
           "episodes": {"task_id": [0] * n, "seed": list(range(n)), "success": list(outcomes),
                        "length": [20] * n, "jerk_joint": [jerk_joint] * n,
                        "jerk_action": [jerk_action] * n},
           "scales": {"lambda0": scales[0], "beta": scales[1]}}
    if sampler:
        rec["sampler"] = sampler
    return rec


def fake_record(study):
    """freqfm on pi0, seed 0: CFG and STB-CFG at lambda0 = 1, and the jerk study's grid."""
    points = dict(zip(plan.study_points({"lambda0s": [0.0, 1.0], "betas": [0.5, 2.0, "inf"]}),
                      study))
    runs = {"freqfm_pi0_s0": {
        "name": "freqfm_pi0_s0", "variant": "freqfm", "backbone": "pi0", "seed": 0,
        "main_guidance": "stb",
        "evals": {"cfg": points[("cfg", 1.0, float("inf"))],
                  "stb": points[("stb", 1.0, 0.5)]},
        "study": [{"guidance": g, "lambda0": lam, "beta": plan.round_trip(beta), **e}
                  for (g, lam, beta), e in points.items()]}}
    return {"command": "python scripts/paper_tables.py --jerk_study", "date": "2026-01-01",
            "git": {"commit": "0" * 40, "dirty": False},
            "plan": {"variants": ["freqfm"], "backbones": ["pi0"], "seeds": [0], "steps": 30,
                     "selection": {"task_ids": [0], "episodes_per_task": 8, "split": "test",
                                   "max_steps": None},
                     "suites": ["spatial"], "num_runs": 1, "sweep": None,
                     "jerk_study": {"lambda0s": [0.0, 1.0], "betas": [0.5, 2.0, "inf"]}},
            "guidance_of": {"freqfm": "stb"},
            "sampling_of": {"freqfm": {"lambda0": 1.0, "beta": 0.5, "num_steps": 10}},
            "runs": runs, "expert": fake_eval([1] * 8, 0.05, 100.0)}


def _section(text, title):
    """The markdown of `text` from the heading `title` to the next heading."""
    start = text.index(title)
    end = text.find("\n#", start + len(title))
    return text[start:end if end > 0 else None]


def test_jerk_table_renders_both_measures_the_floors_and_the_comparable_rows(tmp_path):
    radius = [4.0, 4.0, 4.0]
    clipped = {"chunks": 40, "clip_rate": [1.0, 0.5, 0.25], "w0_norm_minv": [2.0, 4.0, 6.0],
               "w0_norm_l2": [1.0, 1.0, 1.0], "reference_radius": radius}
    unclipped = {**clipped, "clip_rate": [0.0, 0.0, 0.0]}
    study = [fake_eval([1, 1, 1, 1, 1, 0, 0, 0], 0.10, 500.0, unclipped, (0.0, "inf")),  # λ0 0
             fake_eval([1] * 8, 0.442, 1000.0, unclipped),  # CFG at λ0 = 1
             fake_eval([0] * 8, 0.19, 400.0, clipped, (1.0, 0.5)),  # smooth, but fails
             fake_eval([1] * 7 + [0], 0.30, 700.0, clipped, (1.0, 2.0))]  # comparable
    record = fake_record(study)
    render.write_outputs(str(tmp_path), record)
    text = _md(str(tmp_path), "jerk.md")
    # The selected-scales section: both jerks, their change, STB-CFG's clip rate and b/R.
    header, stb = _row(text, "Guidance"), _row(text, "STB-CFG (β = 0.5)")
    assert stb[header.index("Action jerk")] == "0.19"
    assert stb[header.index("Joint jerk (rad/s³)")] == "400"
    assert stb[header.index("Action jerk vs CFG")] == f"{100 * (0.19 / 0.442 - 1):+.1f}%"
    assert stb[header.index("Joint jerk vs CFG")] == "-60.0%"
    assert stb[header.index("Clip rate %")] == "58.3"  # mean over k of 1, 0.5, 0.25
    assert stb[header.index("b/R")] == "1"  # mean over k of 2/4, 4/4, 6/4
    assert _row(text, "Standard CFG (β → ∞)")[header.index("Clip rate %")] == "0 (no budget)"
    # The grid with its floors: the experts and lambda0 = 0.
    grid = _section(text, "### Jerk study, FreqFM (π0)")
    head = _row(grid, "Sampling")
    expert, floor = _row(grid, "Scripted expert (floor)"), _row(grid, "Conditional, λ0 = 0")
    assert [expert[head.index(c)] for c in ("Action jerk", "Joint jerk (rad/s³)")] == [
        "0.05", "100"]
    assert expert[head.index("Overall success %")].startswith("100.0 [")
    assert [floor[head.index(c)] for c in ("Action jerk", "Joint jerk (rad/s³)")] == ["0.1",
                                                                                      "500"]
    assert "β = inf" not in grid and len([ln for ln in grid.splitlines()
                                         if ln.startswith("| STB-CFG")]) == 2
    chosen = _row(grid, "STB-CFG ◆")  # beta = 0.5 is significantly worse: beta = 2 is matched
    assert chosen[1:3] == ["1", "2"]
    assert chosen[head.index("Action jerk vs CFG")] == f"{100 * (0.30 / 0.442 - 1):+.1f}%"
    assert chosen[head.index("Clip rate %")] == "58.3"
    # The rows of comparable success.
    matched = _section(text, "#### CFG against STB-CFG at comparable success")
    mh, m = _row(matched, "λ0"), _row(matched, "1")
    assert m[mh.index("STB-CFG β")] == "2" and m[mh.index("STB-CFG action jerk")] == "0.3"
    assert m[mh.index("CFG action jerk")] == "0.442"
    assert m[mh.index("Joint jerk change")] == "-30.0%"
    table = record["tables"]["jerk"]["pi0"]["study"]
    d = table["points"][3]["success_vs_cfg"]
    assert d == paired.compare([study[3]["episodes"]], [study[1]["episodes"]])
    assert d["ci95"][1] >= 0 > table["points"][2]["success_vs_cfg"]["ci95"][1]
    assert m[mh.index("Δ success")] == render.delta_cell(d)
    # Per frequency: STB-CFG's clip rate, CFG's b_k / R_k.
    per_k = _section(text, "#### Per frequency k")
    rows = [ln for ln in per_k.splitlines() if ln.startswith("| 1 |")]
    assert rows[0].split("|")[2:-1] == [" ∞ ", " b_k / R_k ", " 0.5 ", " 1 ", " 1.5 "]
    assert rows[1].split("|")[2:-1] == [" 0.5 ", " clip rate % ", " 100.0 ", " 50.0 ",
                                         " 25.0 "]


def test_committed_results_from_before_the_action_jerk_still_render(tmp_path):
    # results.json of an earlier commit: summaries with one "mean_jerk" (the joints'), no
    # per-episode outcomes, no sampler diagnostics, no jerk study.
    with open(os.path.join(ROOT, "results", "paper_sweep_h100", "results.json")) as f:
        record = json.load(f)
    record.pop("tables")
    render.write_outputs(str(tmp_path), record)
    text = _md(str(tmp_path), "jerk.md")
    old = record["runs"]["freqfm_pi0_s0"]["evals"]["cfg"]["summary"]["overall"]["mean_jerk"]
    header, cfg = _row(text, "Guidance"), _row(text, "Standard CFG (β → ∞)")
    assert cfg[header.index("Joint jerk (rad/s³)")] == f"{old:.4g}"
    assert cfg[header.index("Action jerk")] == "-" and "Jerk study" not in text
    assert _row(text, "STB-CFG")[header.index("Clip rate %")] == "-"


# --- the LIBERO-Plus table through the real robustness evaluation ------------------------------
@pytest.mark.slow
def test_perturb_evaluates_the_policy_and_reuses_it(produced, tmp_path, monkeypatch):
    # The runner's call of the real evaluation and the settings it is matched on again, for the
    # FreqFM policy (STB-CFG at its scales; the temporal one takes the same path, unguided). The
    # table's numbers and pairing: tests/test_paper_robustness.py, on synthetic records.
    out, data, _, saved, _ = produced
    copy = copy_results(out, tmp_path)
    monkeypatch.setattr(loop, "train", lambda *a, **k: pytest.fail("trained a finished run"))
    perturb_argv = argv(copy, data, variants="freqfm", extra=("--perturb", "robot_init:1"))
    record = paper.main(perturb_argv)
    rob = record["runs"]["freqfm_pi0_s0"]["robustness"]
    assert rob["dir"] == os.path.join(copy, "runs", "freqfm_pi0_s0", plan.ROBUSTNESS_DIR)
    stb = saved["runs"]["freqfm_pi0_s0"]["evals"]["stb"]
    assert rob["settings"]["guidance"] == "stb" and rob["families_left_out"] == []
    assert {k: rob["settings"][k] for k in ("lambda0", "beta")} == stb["scales"]
    levels = rob["robustness"]["robot_init"]["levels"]
    assert sorted(levels) == ["0", "1"] and levels["1"]["episodes"]["task_id"] == [0, 0]
    assert levels["1"]["magnitude"] == {"joint_l2_rad": 0.1}
    # Level 0 is the plain evaluation: the main evaluation's episodes.
    assert rob["episodes"]["success"] == stb["episodes"]["success"]
    row = record["tables"]["robustness"]["backbones"]["pi0"]["rows"]["robot_init"]
    assert row["freqfm"]["episodes"] == 2 and row["temporal"] is None and row["delta"] is None
    assert os.path.exists(os.path.join(copy, "robustness.png"))
    refuse_work(monkeypatch)
    assert paper.main(perturb_argv)["skipped"] == ["freqfm_pi0_s0"]


@pytest.mark.parametrize("workers, order", [
    (1, ["train r0", "evaluated r0", "train r1", "evaluated r1", "train r2", "evaluated r2"]),
    (2, ["train r0", "train r1", "evaluated r0", "train r2", "evaluated r1", "evaluated r2"]),
])
def test_training_runs_no_further_ahead_than_the_evaluation_workers(tmp_path, monkeypatch,
                                                                     workers, order):
    """A run trained but not evaluated is lost with its machine: the runner trains the next
    run only while an evaluation worker is free (training here is instant, an evaluation takes
    a moment, so without the bound every run would train first)."""
    import time
    from types import SimpleNamespace

    events = []

    def train_run(run, log):
        events.append(f"train {run.name}")
        return {}

    def submit_evaluations(pool, run, log, envs=None):
        def evaluate():
            time.sleep(0.3 + 0.1 * int(run.name[1:]))  # the earlier run finishes first
            events.append(f"evaluated {run.name}")
            return {"none": {}}
        return [pool.submit(evaluate)]

    monkeypatch.setattr(runner, "train_run", train_run)
    monkeypatch.setattr(runner, "submit_evaluations", submit_evaluations)
    monkeypatch.setattr(runner, "write_outputs", lambda out, record: None)
    runs = [SimpleNamespace(
        name=f"r{i}", variant="temporal", backbone="pi0", seed=i, main_guidance="none",
        guidances=["none"], trained_by=None, perturb=None, spec={}, dir=str(tmp_path / f"r{i}"),
        cfg=SimpleNamespace(train=SimpleNamespace(steps=1)),
        path=lambda *parts, i=i: os.path.join(str(tmp_path), f"r{i}", *parts))
        for i in range(3)]
    record = {"command": "c", "git": {"commit": "x"}, "date": "d", "runs": {}}
    runner.execute(runs, record, str(tmp_path), workers, lambda m: None, envs=object())
    assert events == order
    assert sorted(record["runs"]) == ["r0", "r1", "r2"]


def test_training_afresh_drops_the_evaluations_of_earlier_weights(tmp_path, monkeypatch):
    """A run restored without its weights (results committed, checkpoints not) trains again:
    its evaluations on disk are of other weights and must not be reused for the new ones; a
    finished training (train.json and export/ there) keeps them."""
    out, data = str(tmp_path / "out"), str(tmp_path / "data")
    runs, _ = plan.make_plan(cli.parse_args(argv(out, data, extra=("--jerk_study", "--lambda0s",
                                                                   "0,1", "--betas", "0.5"))))
    run = next(r for r in runs if r.variant == "freqfm")
    for name in ("eval_stb", "eval_cfg", plan.STUDY_DIR):
        os.makedirs(run.path(name))
        with open(run.path(name, "results.json"), "w") as f:
            f.write("{}")
    for name in ("result.json", "metrics.jsonl"):
        with open(run.path(name), "w") as f:
            f.write("{}")
    trained = []
    from freqfm_jax import experiment

    monkeypatch.setattr(experiment, "run", lambda cfg: trained.append(cfg) or {
        "step": 30, "metrics": {}, "export": run.path("export")})
    log = []
    runner.train_run(run, log.append)
    assert len(trained) == 1 and not trained[0].resume
    assert sorted(os.listdir(run.dir)) == ["metrics.jsonl", "spec.json", "train.json"]
    assert "removed the evaluations of earlier weights (eval_cfg, eval_stb, jerk_study, " \
        "result.json)" in log[0]
    # Trained already: read back, nothing removed.
    os.makedirs(run.path("export"))
    os.makedirs(run.path("eval_stb"))
    runner.train_run(run, log.append)
    assert len(trained) == 1 and os.path.isdir(run.path("eval_stb"))
