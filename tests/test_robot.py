"""Robot MJCF kinematics vs the Panda's DH chain, the JAX FK / IK, and the world composition."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from freqfm_jax.sim import controller, physics, robot, world


@pytest.fixture(scope="module")
def empty_model():
    return world.build_model("empty")


def _random_configs(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1], size=(n, 7))


def _rot_angle(r):
    return float(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))


def test_mjcf_forward_kinematics_matches_dh_chain(empty_model):
    m = empty_model
    d = mujoco.MjData(m)
    idx = world.robot_indices("empty")
    for q in np.concatenate([robot.HOME_QPOS[None], _random_configs(8)]):
        d.qpos[:] = world.home_qpos(m)
        d.qpos[idx.arm_qpos] = q
        mujoco.mj_forward(m, d)
        pos, rot = robot.dh_forward_numpy(q)
        assert np.abs(d.site_xpos[idx.eef_site] - pos).max() < 1e-3
        assert _rot_angle(d.site_xmat[idx.eef_site].reshape(3, 3) @ rot.T) < 1e-3


def test_jax_forward_kinematics_matches_mjcf(empty_model):
    m = empty_model
    d = mujoco.MjData(m)
    idx = world.robot_indices("empty")
    fk = jax.jit(controller.forward_kinematics)
    for q in _random_configs(5, seed=1):
        d.qpos[idx.arm_qpos] = q
        mujoco.mj_forward(m, d)
        pos, rot, _, _ = fk(jnp.asarray(q, jnp.float32))
        assert np.abs(np.asarray(pos) - d.site_xpos[idx.eef_site]).max() < 1e-4
        assert _rot_angle(np.asarray(rot, np.float64) @ d.site_xmat[idx.eef_site].reshape(3, 3).T) < 1e-3


def test_home_pose_reaches_over_the_table():
    pos, rot = robot.dh_forward_numpy(robot.HOME_QPOS)
    assert physics.TABLE_HEIGHT + 0.1 < pos[2] < physics.TABLE_HEIGHT + 0.4
    assert abs(pos[0] - physics.TABLE_CENTER[0]) < physics.TABLE_HALF_SIZE[0]
    assert rot[2, 2] < -0.99  # gripper points down


def test_only_hand_and_pads_collide(empty_model):
    m = empty_model
    pairs = world.collision_pairs(m)
    robot_geoms = {g for pair in pairs for g in pair if g.startswith(robot.PREFIX)}
    assert robot_geoms == set(robot.COLLISION_GEOMS)
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith(robot.PREFIX) and name not in robot.COLLISION_GEOMS:
            assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0, name
    for name in robot.COLLISION_GEOMS:
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    assert ("robot/pad_left", "robot/pad_right") not in pairs


def test_physics_options(empty_model):
    assert physics.SUBSTEPS * physics.TIMESTEP == pytest.approx(1.0 / physics.CONTROL_HZ)
    assert empty_model.opt.timestep == pytest.approx(physics.TIMESTEP)
    assert empty_model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert world.build_model("empty") is empty_model  # cached


def test_unknown_scene_raises():
    with pytest.raises(ValueError):
        world.build_model(3)


def test_ik_reaches_target_and_respects_limits():
    q0 = jnp.asarray(robot.HOME_QPOS, jnp.float32)
    pos, rot, _, _ = controller.forward_kinematics(q0)
    ik = jax.jit(controller.solve_ik)
    # A reachable 4 cm step converges within the iterations.
    target = pos + jnp.array([0.0, 0.04, -0.02])
    q = ik(q0, target, rot)
    reached, _, _, _ = controller.forward_kinematics(q)
    assert np.abs(np.asarray(reached - target)).max() < 2e-3
    # Unreachable targets (2 m away) still give joint targets inside the limits.
    lo, hi = robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1]
    for far in ([2.0, 0.0, 0.0], [0.0, -2.0, 1.0], [-1.5, 0.0, -1.0]):
        q = np.asarray(ik(q0, pos + jnp.asarray(far), rot))
        assert np.all(np.isfinite(q))
        assert np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(5):
        v = rng.normal(size=3)
        v = v / np.linalg.norm(v) * rng.uniform(0.05, 3.0)
        r = controller.axis_angle_to_mat(jnp.asarray(v, jnp.float32))
        back = np.asarray(controller.mat_to_axis_angle(r))
        assert np.abs(back - v).max() < 1e-4


def test_gripper_targets_map_action_linearly():
    t = np.asarray(robot.gripper_targets(jnp.array([-1.0, 0.0, 1.0, 5.0])))
    np.testing.assert_allclose(t[0], robot.GRIPPER_OPEN, atol=1e-7)
    np.testing.assert_allclose(t[1], (robot.GRIPPER_OPEN + robot.GRIPPER_CLOSED) / 2, atol=1e-7)
    np.testing.assert_allclose(t[2], robot.GRIPPER_CLOSED, atol=1e-7)
    np.testing.assert_allclose(t[3], robot.GRIPPER_CLOSED, atol=1e-7)


def test_closed_gripper_holds_a_bowl_by_its_wall_without_turning_it():
    """The expert's bowl grasp (experts.BOWL_GRASP: pads on the 8 mm +y wall, the centre of mass
    4 cm away) held in the air for 2 s. With a soft finger servo (800 N / m: ~3 N of squeeze) the
    wall pushes the pads apart and the bowl turns steadily (17 deg after 2 s), then falls out of
    the pads during the expert's carries; the pads must also stay on their own sides of the wall
    (a fast close drives them through it)."""
    from freqfm_jax.sim import objects, scenes

    m = world.build_model("kitchen_table")
    d = mujoco.MjData(m)
    idx = world.robot_indices("kitchen_table")
    d.qpos[:] = world.home_qpos(m)
    d.ctrl[:] = world.home_ctrl(m)
    mujoco.mj_forward(m, d)
    pads = [d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g)] for g in scenes.PAD_GEOMS]
    joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "akita_black_bowl_1_free")
    bowl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "akita_black_bowl_1")
    a = m.jnt_qposadr[joint]
    d.qpos[a:a + 3] = (pads[0] + pads[1]) / 2 - [0.0, objects.BOWL_HALF - objects.BOWL_WALL, 0.025]
    mujoco.mj_forward(m, d)
    d.ctrl[idx.finger_actuators] = robot.gripper_targets(np.float32(1.0))
    tilts = []
    for _ in range(2):
        for _ in range(round(1.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
        tilts.append(np.degrees(np.arccos(np.clip(d.xmat[bowl, 8], -1.0, 1.0))))
    left, right = d.qpos[idx.finger_qpos]
    assert left > 0.001 and right < -0.001, (left, right)  # each pad on its side of the wall
    assert tilts[-1] < 5.0 and tilts[1] - tilts[0] < 1.0, tilts
    assert d.xpos[bowl, 2] > physics.TABLE_HEIGHT + 0.1  # still in the hand
