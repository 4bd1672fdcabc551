"""LIBERO action semantics on the MJX robot: delta-pose actions -> joint targets -> physics.

An action a in [-1, 1]^7 (clipped) asks for  p* = p + 0.05 a[:3]  (m, world frame) and
R* = Exp(0.5 a[3:6]) R  (axis-angle in the world frame, applied to the current eef orientation),
measured at the current joint positions, and a gripper command a[6] (-1 open, +1 close, linear in
between). Damped least-squares IK (a few Gauss-Newton iterations on the analytic Panda chain,
which equals the MJCF's kinematics, tests/test_robot.py) turns (p*, R*) into arm joint targets
inside the joint limits; the position actuators then hold those targets for SUBSTEPS physics steps
in a `lax.fori_loop` (docs/design.md §9: a Python loop there multiplies the compile time).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from freqfm_jax import embodiment
from freqfm_jax.sim import physics, robot

POS_SCALE = 0.05  # m per unit action (LIBERO OSC_POSE output_max)
ROT_SCALE = 0.5  # rad per unit action
IK_ITERATIONS = 4  # Gauss-Newton iterations per control step
IK_DAMPING = 0.02  # lambda of (J J^T + lambda^2 I); m / rad units
IK_NULLSPACE_GAIN = 0.05  # pull of the redundant DoF toward HOME_QPOS per iteration
IK_LIMIT_MARGIN = 0.01  # rad kept inside each joint limit (actuators never push into the stop)


# --- small rotation helpers (jax) --------------------------------------------------------------
def _rot_x(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, z = jnp.ones_like(angle), jnp.zeros_like(angle)
    return jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, c, -s]), jnp.stack([z, s, c])])


def rot_z(angle):
    """[3, 3] rotation by `angle` about z (jax; differentiable, batch-free)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, z = jnp.ones_like(angle), jnp.zeros_like(angle)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def _skew(v):
    x, y, z = v[0], v[1], v[2]
    zero = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]),
                      jnp.stack([-y, x, zero])])


def axis_angle_to_mat(rotvec):
    """[3] axis * angle -> [3, 3] (Rodrigues; smooth at 0)."""
    theta2 = jnp.sum(rotvec ** 2)
    theta = jnp.sqrt(theta2 + 1e-18)
    small = theta2 < 1e-10
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / (theta2 + 1e-18))
    k = _skew(rotvec)
    return jnp.eye(3) + a * k + b * (k @ k)


def mat_to_quat(mat):
    """[3, 3] -> [4] unit quaternion wxyz with w >= 0 (Shepperd's method, branch-free)."""
    m = mat
    t = jnp.trace(m)
    cands = jnp.stack([
        jnp.stack([1.0 + t, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
        jnp.stack([m[2, 1] - m[1, 2], 1.0 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0],
                   m[0, 2] + m[2, 0]]),
        jnp.stack([m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1.0 - m[0, 0] + m[1, 1] - m[2, 2],
                   m[1, 2] + m[2, 1]]),
        jnp.stack([m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1],
                   1.0 - m[0, 0] - m[1, 1] + m[2, 2]]),
    ])
    diag = jnp.stack([t, m[0, 0], m[1, 1], m[2, 2]])
    q = cands[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def quat_to_axis_angle(quat):
    """[4] wxyz -> [3] axis * angle, angle in [0, pi] (w canonicalised >= 0)."""
    quat = quat * jnp.where(quat[0] < 0, -1.0, 1.0)
    v = quat[1:]
    s = jnp.sqrt(jnp.sum(v ** 2) + 1e-24)
    angle = 2.0 * jnp.arctan2(s, quat[0])
    # near zero angle: axis*angle ~ 2 v / w
    scale = jnp.where(s < 1e-9, 2.0 / jnp.maximum(quat[0], 1e-9), angle / s)
    return v * scale


def mat_to_axis_angle(mat):
    return quat_to_axis_angle(mat_to_quat(mat))


def quat_mul(a, b, xp=jnp):
    """Hamilton product of wxyz quaternions [..., 4], broadcast over leading axes; xp=np keeps
    host float64 arrays in numpy (sim/libero_states.py)."""
    (aw, ax, ay, az), (bw, bx, by, bz) = (xp.moveaxis(a, -1, 0), xp.moveaxis(b, -1, 0))
    return xp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw],
                    axis=-1)


# --- kinematics ---------------------------------------------------------------------------------
_DH_POS, _DH_ROT = robot.dh_link_offsets()


def forward_kinematics(q):
    """Analytic Panda FK. q [7] -> (tcp position [3], tcp rotation [3, 3], joint origins [7, 3],
    joint axes [7, 3]), all in the world frame (equal to the MJCF's robot/eef site)."""
    pos = jnp.asarray(robot.ROBOT_BASE_POS, dtype=q.dtype)
    rot = jnp.eye(3, dtype=q.dtype)
    origins, axes = [], []
    for i in range(7):  # static chain structure, not a time loop
        pos = pos + rot @ jnp.asarray(_DH_POS[i], dtype=q.dtype)
        rot = rot @ jnp.asarray(_DH_ROT[i], dtype=q.dtype) @ rot_z(q[i])
        origins.append(pos)
        axes.append(rot[:, 2])
    rot = rot @ rot_z(jnp.asarray(robot.HAND_YAW, dtype=q.dtype))
    tcp = pos + rot @ jnp.array([0.0, 0.0, robot.FLANGE_D + robot.HAND_TCP_OFFSET], dtype=q.dtype)
    return tcp, rot, jnp.stack(origins), jnp.stack(axes)


def eef_jacobian(q):
    """q [7] -> (tcp position [3], rotation [3, 3], geometric Jacobian [6, 7] (linear; angular))."""
    tcp, rot, origins, axes = forward_kinematics(q)
    jac_lin = jnp.cross(axes, tcp[None, :] - origins)  # [7, 3]
    return tcp, rot, jnp.concatenate([jac_lin.T, axes.T], axis=0)


def eef_pose(q):
    """q [7] -> (position [3], axis-angle [3]) of the TCP in the world frame."""
    tcp, rot, _, _ = forward_kinematics(q)
    return tcp, mat_to_axis_angle(rot)


def solve_ik(q_init, target_pos, target_rot, iterations=IK_ITERATIONS, damping=IK_DAMPING,
             nullspace_gain=IK_NULLSPACE_GAIN):
    """Damped least squares: q_init [7], target pose ([3], [3, 3]) -> joint targets [7] within
    JOINT_LIMITS (shrunk by IK_LIMIT_MARGIN). Null space pulled gently toward HOME_QPOS."""
    lo = jnp.asarray(robot.JOINT_LIMITS[:, 0] + IK_LIMIT_MARGIN, dtype=q_init.dtype)
    hi = jnp.asarray(robot.JOINT_LIMITS[:, 1] - IK_LIMIT_MARGIN, dtype=q_init.dtype)
    home = jnp.asarray(robot.HOME_QPOS, dtype=q_init.dtype)

    def gauss_newton(_, q):
        tcp, rot, jac = eef_jacobian(q)
        err = jnp.concatenate([target_pos - tcp, mat_to_axis_angle(target_rot @ rot.T)])
        jjt = jac @ jac.T + (damping ** 2) * jnp.eye(6, dtype=q.dtype)
        pinv = jac.T @ jnp.linalg.inv(jjt)  # [7, 6]
        dq = pinv @ err
        null = jnp.eye(7, dtype=q.dtype) - pinv @ jac
        dq = dq + null @ (nullspace_gain * (home - q))
        return jnp.clip(q + dq, lo, hi)

    return jax.lax.fori_loop(0, iterations, gauss_newton, jnp.clip(q_init, lo, hi))


@dataclasses.dataclass(frozen=True)
class Controller:
    """Static robot addresses (from world.robot_indices) + the control law. Hashable, so it can be
    closed over by jitted functions."""
    arm_qpos: tuple
    finger_qpos: tuple
    arm_actuators: tuple
    finger_actuators: tuple
    substeps: int = physics.SUBSTEPS

    @classmethod
    def from_indices(cls, idx, substeps: int = physics.SUBSTEPS):
        return cls(tuple(int(i) for i in idx.arm_qpos), tuple(int(i) for i in idx.finger_qpos),
                   tuple(int(i) for i in idx.arm_actuators),
                   tuple(int(i) for i in idx.finger_actuators), substeps)

    def arm_q(self, data):
        return data.qpos[np.array(self.arm_qpos)]

    def finger_q(self, data):
        return data.qpos[np.array(self.finger_qpos)]

    def proprio(self, data):
        """LIBERO proprio state [STATE_DIM=8]: eef pos (3), eef axis-angle (3), fingers (2)."""
        pos, aa = eef_pose(self.arm_q(data))
        return jnp.concatenate([pos, aa, self.finger_q(data)])

    def targets(self, data, action):
        """action [7] -> (arm joint targets [7], finger targets [2])."""
        action = jnp.clip(action, -embodiment.ACTION_LIMIT, embodiment.ACTION_LIMIT)
        q = self.arm_q(data)
        tcp, rot, _, _ = forward_kinematics(q)
        target_pos = tcp + POS_SCALE * action[:3]
        target_rot = axis_angle_to_mat(ROT_SCALE * action[3:6]) @ rot
        return solve_ik(q, target_pos, target_rot), robot.gripper_targets(action[6])

    def apply(self, mjx_model, data, arm_target, finger_target):
        """Hold the targets for `substeps` physics steps -> new data."""
        ctrl = data.ctrl.at[np.array(self.arm_actuators)].set(arm_target)
        ctrl = ctrl.at[np.array(self.finger_actuators)].set(finger_target)
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(mjx_model, d), data)

    def step(self, mjx_model, data, action):
        """One 20 Hz control step: action [7] -> (new data, commanded arm joint targets [7])."""
        arm_target, finger_target = self.targets(data, action)
        return self.apply(mjx_model, data, arm_target, finger_target), arm_target
