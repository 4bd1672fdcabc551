"""Batched MJX env on the built-in "empty" scene: reset, LIBERO action semantics, gripper,
divergence isolation. One jitted (vmapped) reset and step shared by every test (4 envs)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from freqfm_jax import embodiment
from freqfm_jax.sim import batching, controller, env as env_lib, physics, robot

pytestmark = pytest.mark.slow  # one ~60-90 s MJX compile on a 2-core CPU, shared below

B = 4
NUM_STEPS = 4


def _actions(t):
    """[B, 7] action of step t: env0 +x, env1 +yaw, env2 gripper close then open, env3 -z."""
    a = np.zeros((B, 7), np.float32)
    a[:, 6] = -1.0
    a[0, 0] = 0.5
    a[1, 5] = 0.5
    a[2, 6] = 1.0 if t < 2 else -1.0
    a[3, 2] = -0.4
    return jnp.asarray(a)


@pytest.fixture(scope="session")
def rollout():
    env = env_lib.Env("empty")
    reset = jax.jit(batching.map_envs(env.reset))
    step = jax.jit(batching.map_envs(env.step))
    states = [reset(jax.random.split(jax.random.PRNGKey(0), B), jnp.zeros(B, jnp.int32))]
    for t in range(NUM_STEPS):
        states.append(step(states[-1], _actions(t)))
    return env, step, states


def _rot(q):
    return np.asarray(controller.forward_kinematics(jnp.asarray(q))[1], np.float64)


def test_reset_is_home_pose(rollout):
    _, _, states = rollout
    s0 = states[0]
    np.testing.assert_allclose(np.asarray(s0.obs["joint_state"]),
                               np.tile(robot.HOME_QPOS, (B, 1)), atol=1e-6)
    state = np.asarray(s0.obs["state"])
    assert state.shape == (B, embodiment.STATE_DIM)
    np.testing.assert_allclose(state[:, 6:8], np.tile(robot.GRIPPER_OPEN, (B, 1)), atol=1e-6)
    pos, _ = robot.dh_forward_numpy(robot.HOME_QPOS)
    np.testing.assert_allclose(state[:, :3], np.tile(pos, (B, 1)), atol=1e-4)
    assert s0.obs["object_state"].shape == (B, embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES)
    assert not np.any(np.asarray(s0.obs["object_state"]))
    assert not np.any(np.asarray(s0.done)) and not np.any(np.asarray(s0.success))
    assert np.all(np.asarray(s0.info["step"]) == 0)


def test_reset_kinematics_equal_a_full_forward_and_so_does_the_next_step(rollout):
    """reset runs mjx.kinematics only: its poses are those of mjx.forward (to float rounding:
    two programs), and the first step from it is bitwise the step from the forwarded data."""
    from mujoco import mjx

    env, step, states = rollout
    s0 = states[0]
    forwarded = jax.jit(batching.map_envs(lambda d: mjx.forward(env.mjx_model, d)))(s0.data)
    for field in ("xpos", "xquat", "geom_xpos", "site_xpos"):
        np.testing.assert_allclose(getattr(s0.data, field), getattr(forwarded, field),
                                   atol=1e-6, err_msg=field)
    a, b = step(s0, _actions(0)), step(s0.replace(data=forwarded), _actions(0))
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(a.data.qvel, b.data.qvel)
    np.testing.assert_array_equal(a.data.qpos, states[1].data.qpos)


def test_position_delta_moves_eef_by_5cm_per_unit(rollout):
    _, _, states = rollout
    d1 = np.asarray(states[1].obs["state"][0, :3] - states[0].obs["state"][0, :3])
    np.testing.assert_allclose(d1, [0.025, 0.0, 0.0], atol=4e-3)
    # Each step's target is the current pose + delta, so the ~10% per-step lag of the torque-
    # limited arm (robot.ARM_FORCE_LIMIT) adds up over two steps instead of being caught up.
    d2 = np.asarray(states[2].obs["state"][0, :3] - states[0].obs["state"][0, :3])
    np.testing.assert_allclose(d2, [0.05, 0.0, 0.0], atol=7.5e-3)
    dz = np.asarray(states[1].obs["state"][3, :3] - states[0].obs["state"][3, :3])
    np.testing.assert_allclose(dz, [0.0, 0.0, -0.02], atol=4e-3)


def test_rotation_delta_rotates_eef_about_world_axis(rollout):
    _, _, states = rollout
    r0 = _rot(states[0].obs["joint_state"][1])
    for t, angle in ((1, 0.25), (2, 0.5)):
        rel = _rot(states[t].obs["joint_state"][1]) @ r0.T  # world-frame rotation
        aa = np.asarray(controller.mat_to_axis_angle(jnp.asarray(rel, jnp.float32)))
        np.testing.assert_allclose(aa, [0.0, 0.0, angle], atol=0.03)
    # position held while rotating
    dp = np.asarray(states[2].obs["state"][1, :3] - states[0].obs["state"][1, :3])
    assert np.abs(dp).max() < 4e-3


def test_gripper_closes_and_opens(rollout):
    _, _, states = rollout
    fingers = lambda t: np.asarray(states[t].obs["state"][2, 6:8])  # noqa: E731
    np.testing.assert_allclose(fingers(2), robot.GRIPPER_CLOSED, atol=3e-3)
    np.testing.assert_allclose(fingers(4), robot.GRIPPER_OPEN, atol=3e-3)
    np.testing.assert_allclose(np.asarray(states[4].obs["state"][0, 6:8]), robot.GRIPPER_OPEN,
                               atol=1e-3)


def test_joint_targets_are_tracked_and_within_limits(rollout):
    _, _, states = rollout
    for s in states[1:]:
        target = np.asarray(s.info["joint_target"])
        assert np.all(target >= robot.JOINT_LIMITS[:, 0]) and np.all(target <= robot.JOINT_LIMITS[:, 1])
    # the arm settles on the commanded targets within a control step or two
    err = np.abs(np.asarray(states[2].obs["joint_state"] - states[2].info["joint_target"]))
    assert err.max() < 0.02
    assert np.all(np.asarray(states[-1].info["step"]) == NUM_STEPS)
    assert not np.any(np.asarray(states[-1].done))
    assert not np.any(np.asarray(states[-1].info["diverged"]))


def test_diverging_env_is_frozen_and_isolated(rollout):
    _, step, states = rollout
    s0 = states[0]
    poisoned_qpos = s0.data.qpos.at[3, :].set(jnp.nan)
    p0 = s0.replace(data=s0.data.replace(qpos=poisoned_qpos))
    p1 = step(p0, _actions(0))
    clean = states[1]
    for key in ("state", "joint_state"):
        np.testing.assert_allclose(np.asarray(p1.obs[key][:3]), np.asarray(clean.obs[key][:3]),
                                   atol=1e-6)
    np.testing.assert_allclose(np.asarray(p1.data.qpos[:3]), np.asarray(clean.data.qpos[:3]),
                               atol=1e-6)
    assert np.asarray(p1.info["diverged"]).tolist() == [False, False, False, True]
    assert bool(p1.done[3]) and not bool(p1.success[3])
    for leaf in (p1.data.qpos, p1.data.qvel, p1.data.qacc, p1.obs["state"], p1.info["joint_target"]):
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_allclose(np.asarray(p1.data.qpos[3]), np.asarray(s0.data.qpos[3]))
    p2 = step(p1, _actions(1))
    np.testing.assert_array_equal(np.asarray(p2.data.qpos[3]), np.asarray(p1.data.qpos[3]))
    assert bool(p2.info["diverged"][3]) and bool(p2.done[3])
    assert not np.any(np.asarray(p2.info["diverged"][:3]))


def test_physics_options_replace_the_solver_settings_of_one_env_only():
    default = env_lib.Env("empty")
    ls = physics.LS_ITERATIONS + 1
    other = env_lib.Env("empty", physics_options={"ls_iterations": ls, "iterations": 3})
    assert (other.mjx_model.opt.ls_iterations, other.mjx_model.opt.iterations) == (ls, 3)
    assert (default.mjx_model.opt.ls_iterations, default.mjx_model.opt.iterations) == (
        physics.LS_ITERATIONS, physics.SOLVER_ITERATIONS)
    assert env_lib.Env("empty").model.opt.ls_iterations == physics.LS_ITERATIONS
    for options, message in (({"timestep": 0.0125}, "'timestep' cannot be overridden"),
                             ({"ls_iteration": 2}, "unknown physics option 'ls_iteration'"),
                             ({"ls_iterations": "two"}, "'ls_iterations': 'two' is not a int")):
        with pytest.raises(ValueError, match=message):
            env_lib.Env("empty", physics_options=options)
