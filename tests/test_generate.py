"""The generator: no-op filter, trimming, success filter and a dataset round trip."""
import json
import os

import numpy as np
import pytest

from freqfm_jax import embodiment, provenance
from freqfm_jax.data import generate, load_episodes
from freqfm_jax.sim import experts, tasks


def test_noop_mask():
    a = np.zeros((5, 7), np.float32)
    a[:, 6] = [-1, -1, 1, 1, 1]
    a[3, 0] = 0.5
    assert generate.noop_mask(a).tolist() == [False, False, True, True, False]


def _fake_rollout(runner, task_ids, seeds, max_steps, expert=None):
    """Demos where even seeds succeed at step 6 and odd seeds never do; steps 0-1 are no-ops."""
    b, t = len(task_ids), 10
    action = np.full((b, t, 7), 0.3, np.float32)
    action[:, :2, :6] = 0.0
    action[:, :, 6] = -1.0
    success = np.zeros((b, t), bool)
    ok = np.asarray(seeds) % 2 == 0
    success[ok, 5:] = True
    obs = {"state": np.zeros((b, t, embodiment.STATE_DIM), np.float32),
           "joint_state": np.zeros((b, t, embodiment.JOINT_DIM), np.float32),
           "object_state": np.zeros((b, t, embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES),
                                    np.float32)}
    length = np.where(ok, 6, t)
    return experts.Demos(obs, action, success, success, length, np.zeros((b, t), np.int32),
                         np.zeros((b, t, 1), np.float32), np.zeros((b, t, 7), np.float32))


def test_filtering_with_fake_rollouts(tmp_path, monkeypatch):
    monkeypatch.setattr(experts, "rollout_demos", _fake_rollout)
    generate.generate_dataset(str(tmp_path), "demo_test", suites=("spatial", "goal"),
                              demos_per_task=2, task_ids=[0, 12], progress=False)
    eps = load_episodes(str(tmp_path), "demo_test")
    assert len(eps) == 4
    for e in eps:
        assert e.length == 4  # trimmed at the first success (6 steps) minus 2 no-op steps
        assert e.seed % 2 == 0
    table = json.load(open(tmp_path / "demo_test" / "expert_success.json"))
    assert all(0.0 < row["success_rate"] < 1.0 for row in table.values())
    saved = json.load(open(tmp_path / "demo_test" / "provenance.json"))
    assert saved["versions"] == provenance.versions()  # the simulator the table was made on


@pytest.mark.slow
def test_round_trip_with_real_expert_rollouts(tmp_path):
    """Real scripted experts (one compiled rollout, 2 spatial tasks) -> RLDS -> episodes."""
    path = generate.generate_dataset(str(tmp_path), "demo_test", suites=("spatial",),
                                     demos_per_task=1, task_ids=[0, 2], batch_size=6,
                                     progress=False)
    eps = load_episodes(str(tmp_path), "demo_test")
    assert len(eps) == 2 and os.path.isdir(path)
    assert sorted(e.task_id for e in eps) == [0, 2]
    for e in eps:
        assert e.instruction == tasks.instruction(e.task_id)
        assert e.seed in tasks.seeds(e.task_id, "demo", tasks.SEEDS_PER_TASK)
        assert 10 < e.length < tasks.get(e.task_id).max_steps
        assert np.all(np.abs(e.actions) <= 1.0)
    table = json.load(open(tmp_path / "demo_test" / "expert_success.json"))
    assert set(table) == {"0", "2"}
    assert all(row["successes"] >= 1 for row in table.values())


def test_fails_naming_the_task(tmp_path, monkeypatch):
    def never(runner, task_ids, seeds, max_steps, expert=None):
        d = _fake_rollout(runner, task_ids, seeds, max_steps)
        return d._replace(success=np.zeros_like(d.success))
    monkeypatch.setattr(experts, "rollout_demos", never)
    with pytest.raises(RuntimeError, match="put_the_wine_bottle_on_the_rack"):
        generate.generate_dataset(str(tmp_path), "x", suites=("goal",), demos_per_task=1,
                                  task_ids=[19], max_attempts=3, progress=False)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="suite"):
        generate.generate_dataset(str(tmp_path), "x", suites=("libero_10",))  # ours: "long"
    with pytest.raises(ValueError, match="task_ids"):
        generate.generate_dataset(str(tmp_path), "x", suites=("spatial",), task_ids=[15])
    with pytest.raises(ValueError, match="scene_workers must be a positive int, got 0"):
        generate.generate_dataset(str(tmp_path), "x", suites=("spatial",), task_ids=[0],
                                  scene_workers=0)
    assert not os.listdir(tmp_path)


def test_scenes_in_threads_give_the_same_dataset(tmp_path, monkeypatch):
    """Two scenes (kitchen_table, kitchen_goal) generated at once: the episodes, their order and
    the success table equal the one-scene-at-a-time dataset's."""
    monkeypatch.setattr(experts, "rollout_demos", _fake_rollout)
    out = {}
    for workers in (1, 2):
        generate.generate_dataset(str(tmp_path / str(workers)), "demo_test", demos_per_task=2,
                                  suites=("spatial", "goal"), task_ids=[0, 3, 12],
                                  progress=False, scene_workers=workers)
        eps = load_episodes(str(tmp_path / str(workers)), "demo_test")
        table = json.load(open(tmp_path / str(workers) / "demo_test" / "expert_success.json"))
        out[workers] = ([(e.task_id, e.seed) for e in eps], [e.actions for e in eps], table)
    assert [t for t, _ in out[2][0]] == [0, 0, 3, 3, 12, 12]
    assert out[2][0] == out[1][0] and out[2][2] == out[1][2]
    for a, b in zip(out[1][1], out[2][1]):
        np.testing.assert_array_equal(a, b)


def test_a_failing_scene_in_a_thread_fails_the_dataset_naming_its_task(tmp_path, monkeypatch):
    def goal_never(runner, task_ids, seeds, max_steps, expert=None):
        d = _fake_rollout(runner, task_ids, seeds, max_steps)
        if runner.env.scene == "kitchen_goal":
            d = d._replace(success=np.zeros_like(d.success))
        return d
    monkeypatch.setattr(experts, "rollout_demos", goal_never)
    with pytest.raises(RuntimeError, match="task 19 'put_the_wine_bottle_on_the_rack'"):
        generate.generate_dataset(str(tmp_path), "x", suites=("spatial", "goal"),
                                  demos_per_task=1, task_ids=[0, 19], max_attempts=3,
                                  progress=False, scene_workers=2)
    assert not os.path.exists(tmp_path / "x")  # nothing written


def test_accelerator_batches_fit_the_first_round():
    # 50 demos a task: 77 jobs each in the first round
    assert generate.scene_batch(1, 77, True) == 128  # a one-task LIBERO-10 scene
    assert generate.scene_batch(10, 77, True) == 832
    assert generate.scene_batch(13, 77, True) == generate.ACCELERATOR_BATCH  # capped
    assert generate.scene_batch(2, 4, True) == generate.BATCH_STEP
    assert generate.scene_batch(3, 77, False) == 30
