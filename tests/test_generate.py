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
