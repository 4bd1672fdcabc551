"""Scripted experts: phase tables as data, pure jittable actions, and (slow) real rollouts."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from freqfm_jax.sim import env as env_lib
from freqfm_jax.sim import experts, tasks


@pytest.fixture(scope="session")
def spatial_env():
    return env_lib.Env("kitchen_table")


def test_every_task_has_a_phase_list_ending_in_done():
    for t in tasks.TASKS:
        phases = experts.task_phases(t.id)
        assert phases[-1].kind == experts.DONE
        assert 2 < len(phases) <= experts.MAX_PHASES


def test_tables_index_by_task_id(spatial_env):
    ex = experts.Expert(spatial_env)
    assert ex.table.kind.shape == (len(tasks.TASKS), experts.MAX_PHASES)
    for t in tasks.TASKS:
        n = len(experts.task_phases(t.id)) if t.scene == "kitchen_table" else 0
        assert int(jnp.sum(ex.table.kind[t.id] != experts.DONE)) == max(n - 1, 0)


def test_action_is_clipped_and_first_phase_reaches_above_the_bowl(spatial_env):
    ex = experts.Expert(spatial_env)
    key = jax.random.key(int(tasks.seeds(0, "demo", 1)[0]))
    state = spatial_env.reset(key, 0)
    es = ex.init(0, key, state.data)
    action, es2 = jax.jit(ex.action)(state, es, 0, jax.random.key(1))
    assert action.shape == (7,)
    assert np.all(np.abs(np.asarray(action)) <= 1.0)
    assert float(action[6]) == -1.0  # open while reaching
    bowl = np.asarray(state.data.xpos[ex.body_ids[0]])  # sorted refs: bowl_1 first
    tcp = np.asarray(state.obs["state"][:3])
    # the commanded motion points toward the grasp waypoint above the bowl
    goal = bowl + np.array(experts.BOWL_GRASP) + [0, 0, 0.08]
    assert np.dot(np.asarray(action[:3]), goal - tcp) > 0
    assert int(es2.t) == 1 and int(es2.phase) == 0


@pytest.mark.slow
def test_spatial_experts_succeed(spatial_env):
    # CPU MJX here runs ~2.5 s per control step for 2 envs: one seed of two tasks only.
    d = experts.rollout_demos(spatial_env, [0, 4], tasks.seeds(0, "demo", 1).tolist()
                              + tasks.seeds(4, "demo", 1).tolist(), 100)
    assert np.asarray(d.success).any(axis=1).all()
    assert np.all(np.abs(np.asarray(d.action)) <= 1.0)
