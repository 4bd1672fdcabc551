"""Random-action rollouts never diverge: plain MuJoCo on the scenes' MjModels, driven through the
controller's semantics (LIBERO delta-pose action -> the JAX IK's joint targets -> SUBSTEPS physics
steps), with the env's divergence test (freqfm_jax.sim.env: non-finite or |qpos|, |qvel| > 1e3).

The policy is bench/env.py's stand-in (a fixed random linear map of the proprio state plus noise,
through tanh): it saturates, slams the hand into the table and the objects and squeezes them,
which diverges MJX envs unless the table is a deep collision box and the objects have floor
catches and rotational armature (objects.py). Beyond "finite", the rollouts must stay physical:
no object is pushed through the table top, and no free body spins or flies off at the speeds
that precede a blow-up (in MJX a free box spun past ~300 rad/s blows up with no contact at all:
objects.py's free-joint armature).
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from freqfm_jax import embodiment
from freqfm_jax.sim import controller, env as env_lib, layouts, physics, robot, scenes, tasks, world

ENVS_PER_TASK = 2
NUM_STEPS = 60
FREE_SPEED_LIMIT = 300.0  # rad/s or m/s: far above any contact-driven motion, far below 1e3
THROUGH_TABLE = 0.03  # m: an object's origin this far below the table top, over the table


@jax.jit
def _policy(arm_q, finger_q, key):
    """bench/env.py's stand-in policy -> (arm joint targets [B, 7], finger targets [B, 2])."""
    weights = 0.3 * jax.random.normal(jax.random.key(7), (embodiment.STATE_DIM,
                                                           embodiment.ACTION_DIM))
    pos, aa = jax.vmap(controller.eef_pose)(arm_q)
    state = jnp.concatenate([pos, aa, finger_q], axis=-1)
    noise = 0.3 * jax.random.normal(key, (arm_q.shape[0], embodiment.ACTION_DIM))
    action = jnp.clip(jnp.tanh(state @ weights + noise), -1.0, 1.0)

    def arm_target(q, a):
        tcp, rot, _, _ = controller.forward_kinematics(q)
        return controller.solve_ik(q, tcp + controller.POS_SCALE * a[:3],
                                   controller.axis_angle_to_mat(controller.ROT_SCALE * a[3:6])
                                   @ rot)

    return jax.vmap(arm_target)(arm_q, action), robot.gripper_targets(action[:, 6])


def random_rollout(scene, envs_per_task=ENVS_PER_TASK, num_steps=NUM_STEPS, seed=0):
    """Roll out every task of `scene` `envs_per_task` times. Returns dict of [N] arrays:
    diverged (bool), max_free_speed (max |qvel| over free-joint dofs), max_sink (m, how far the
    lowest free-object origin over the table got below the table top), task_ids."""
    m = world.build_model(scene)
    idx = world.robot_indices(scene)
    ids = np.repeat([t.id for t in tasks.tasks_of_scene(scene)], envs_per_task)
    key_reset, key_run = jax.random.split(jax.random.key(seed))
    qpos0 = np.asarray(jax.vmap(lambda k, t: layouts.initial_qpos(m, t, k, scene))(
        jax.random.split(key_reset, len(ids)), jnp.asarray(ids)), np.float64)
    free_dof = np.concatenate([np.arange(m.jnt_dofadr[j], m.jnt_dofadr[j] + 6)
                               for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE])
    free_qpos = np.array([m.jnt_qposadr[j] for j in range(m.njnt)
                          if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE])
    hx, hy, _ = physics.TABLE_HALF_SIZE
    datas = []
    for q in qpos0:
        d = mujoco.MjData(m)
        d.qpos[:] = q
        d.ctrl[:] = world.home_ctrl(m)
        d.ctrl[idx.arm_actuators] = q[idx.arm_qpos]
        d.ctrl[idx.finger_actuators] = q[idx.finger_qpos]
        mujoco.mj_forward(m, d)
        datas.append(d)
    n = len(datas)
    diverged = np.zeros(n, bool)
    speed = np.zeros(n)
    sink = np.zeros(n)
    for key in jax.random.split(key_run, num_steps):
        qpos = np.stack([d.qpos for d in datas]).astype(np.float32)
        arm_t, finger_t = map(np.asarray, _policy(qpos[:, idx.arm_qpos], qpos[:, idx.finger_qpos],
                                                  key))
        for i, d in enumerate(datas):
            if diverged[i]:
                continue
            d.ctrl[idx.arm_actuators] = arm_t[i]
            d.ctrl[idx.finger_actuators] = finger_t[i]
            for _ in range(physics.SUBSTEPS):
                mujoco.mj_step(m, d)
            ok = np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
            ok = ok and np.abs(d.qpos).max() <= env_lib.DIVERGENCE_LIMIT
            ok = ok and np.abs(d.qvel).max() <= env_lib.DIVERGENCE_LIMIT
            diverged[i] = not ok
            speed[i] = max(speed[i], np.abs(np.nan_to_num(d.qvel[free_dof])).max())
            xyz = d.qpos[free_qpos[:, None] + np.arange(3)]
            # inside the table's footprint and above the floor (an object pushed off the edge
            # lies on the floor, maybe with its origin just inside the footprint)
            over = ((np.abs(xyz[:, 0] - physics.TABLE_CENTER[0]) < hx)
                    & (np.abs(xyz[:, 1] - physics.TABLE_CENTER[1]) < hy)
                    & (xyz[:, 2] > physics.TABLE_HEIGHT / 2))
            if over.any():
                sink[i] = max(sink[i], physics.TABLE_HEIGHT - xyz[over, 2].min())
    return dict(diverged=diverged, max_free_speed=speed, max_sink=sink, task_ids=ids)


@pytest.mark.parametrize("scene", scenes.SCENES)
def test_random_actions_never_diverge(scene):
    out = random_rollout(scene)
    assert not out["diverged"].any(), out["task_ids"][out["diverged"]]
    assert out["max_free_speed"].max() < FREE_SPEED_LIMIT, out["max_free_speed"].max()
    assert out["max_sink"].max() < THROUGH_TABLE, out["max_sink"].max()
