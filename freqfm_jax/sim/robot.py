"""A Panda-like 7-DoF arm and parallel gripper, authored from primitive geoms (docs/design.md §5).

Kinematics are the Franka Panda's published modified (Craig) DH parameters: for joint i the link
frame is  T_{i-1,i} = RotX(alpha_i) TransX(a_i) RotZ(q_i) TransZ(d_i); the flange is d = 0.107
beyond frame 7 and the hand is turned -pi/4 about the flange z axis; the TCP ("eef" site) is
HAND_TCP_OFFSET along the hand z axis, between the finger pads.

MJCF naming (all prefixed "robot/"): bodies  robot/link0..link7, robot/hand, robot/finger_left,
robot/finger_right; joints  robot/joint1..7, robot/finger_left, robot/finger_right (slides along the
hand's y axis, LIBERO's sign convention: left in [0, 0.04], right in [-0.04, 0]); position
actuators of the same names; site  robot/eef; camera  robot/eye_in_hand (LIBERO's wrist camera,
on the hand); colliding geoms  robot/hand_palm, robot/pad_left, robot/pad_right (boxes,
contype = conaffinity = 1); every other robot geom has contype = conaffinity = 0 (arm links never
collide, as in MuJoCo Playground's Panda scenes).

The arm bodies use gravity compensation (gravcomp = 1) so the position actuators track targets
without a steady-state sag; the fingers do not (they carry objects).
"""
import numpy as np

from freqfm_jax.sim import physics

PREFIX = "robot/"

# --- Published kinematics (Franka Emika, modified DH) -----------------------------------------
DH_A = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088])
DH_D = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0])
DH_ALPHA = np.array([0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2])
FLANGE_D = 0.107  # m, flange along frame-7 z
HAND_YAW = -np.pi / 4  # rad, hand rotation about the flange z axis
HAND_TCP_OFFSET = 0.1034  # m, TCP along the hand z axis
FINGER_BASE_Z = 0.0584  # m, finger joint origins along the hand z axis

JOINT_LIMITS = np.array([
    [-2.8973, 2.8973],
    [-1.7628, 1.7628],
    [-2.8973, 2.8973],
    [-3.0718, -0.0698],
    [-2.8973, 2.8973],
    [-0.0175, 3.7525],
    [-2.8973, 2.8973],
])  # rad, [7, 2]
HOME_QPOS = np.array([0.0, -0.161, 0.0, -2.4446, 0.0, 2.2268, np.pi / 4])  # LIBERO's home pose

# Finger joint positions [left, right] (LIBERO / robosuite sign convention).
FINGER_RANGE = 0.04  # m, travel of each finger
GRIPPER_OPEN = np.array([0.04, -0.04])
GRIPPER_CLOSED = np.array([0.0, 0.0])

ARM_JOINTS = tuple(f"{PREFIX}joint{i}" for i in range(1, 8))
FINGER_JOINTS = (f"{PREFIX}finger_left", f"{PREFIX}finger_right")
ROBOT_JOINTS = ARM_JOINTS + FINGER_JOINTS
ARM_ACTUATORS = ARM_JOINTS  # position actuators share their joint's name
FINGER_ACTUATORS = FINGER_JOINTS
ROBOT_ACTUATORS = ARM_ACTUATORS + FINGER_ACTUATORS
EEF_SITE = f"{PREFIX}eef"
BASE_BODY = f"{PREFIX}link0"
HAND_BODY = f"{PREFIX}hand"
COLLISION_GEOMS = (f"{PREFIX}hand_palm", f"{PREFIX}pad_left", f"{PREFIX}pad_right")
# LIBERO's wrist camera (robosuite's Panda "eye_in_hand", robot0_eye_in_hand in LIBERO): on
# robosuite's right_hand body (0.1065 m beyond link 7, turned -pi/4 like our hand) at pos 0.05 0 0,
# quat 0 0.707108 0.707108 0 (looking along the hand's z axis, image up = hand +x), fovy 75. Our
# hand sits 0.107 m beyond link 7, hence the -0.5 mm in z. A camera has no mass and no contacts.
WRIST_CAMERA = f"{PREFIX}eye_in_hand"
WRIST_CAMERA_POS = (0.05, 0.0, 0.1065 - FLANGE_D)
WRIST_CAMERA_QUAT = (0.0, 0.707108, 0.707108, 0.0)
WRIST_CAMERA_FOVY = 75.0  # degrees

# --- Actuation (why these values, with the figures: docs/decisions.md, Robot) ----------------
# Stiff, near-critically damped position servos: with the armature below and gravity compensation
# the arm settles on a joint target within about one 50 ms control step (tests/test_robot.py).
ARM_KP = np.array([15000.0, 15000.0, 12000.0, 12000.0, 2000.0, 2000.0, 1500.0])  # N m / rad
ARM_KV = np.array([390.0, 400.0, 355.0, 295.0, 42.0, 44.0, 35.0])  # N m s / rad, ~critical
# kg m^2, reflected rotor inertia per joint (~robosuite's Panda): a light arm rings at the 10 ms
# step and shakes the grasps loose.
ARM_ARMATURE = np.array([1.5, 1.0, 1.5, 0.6, 0.2, 0.2, 0.2])
ARM_DAMPING = 1.0
# N m, above the Panda's rated 87 / 12. MJX's implicitfast keeps the kv term even while an
# actuator sits at its force limit, so the limit, not kp, sets how far the heavy arm gets in one
# control step; but a hand that presses an object into the table squeezes it with the whole limit
# (tests/test_stability.py: no object is flung).
ARM_FORCE_LIMIT = np.array([300.0, 300.0, 300.0, 300.0, 150.0, 150.0, 150.0])
# Finger servos: stiff enough that a pinched bowl wall does not turn in the pads, with the damping
# in the joint (heavy, damped slides, no kv): the contact solver predicts an actuator's damping
# explicitly while implicitfast integrates it implicitly, and light fingers with kv were pressed
# through the objects they closed on.
FINGER_KP = 3000.0  # N / m
FINGER_KV = 0.0  # damping comes from FINGER_DAMPING
FINGER_FORCE_LIMIT = 80.0  # N per finger
FINGER_ARMATURE = 1.0  # kg, reflected inertia of each finger slide
FINGER_DAMPING = 90.0  # N s / m

# Approximate link masses (kg) from the Panda's published dynamics identification.
LINK_MASS = np.array([2.9, 2.7, 2.7, 2.4, 2.4, 2.7, 1.5, 0.55])  # link0..link7
HAND_MASS = 0.73
FINGER_MASS = 0.05

# m, finger pad box half extents (x, y-thickness, z); 26 mm wide, so that the 24 mm wine bottle
# neck cannot creep off a pad's edge during the carry.
PAD_HALF = (0.013, 0.004, 0.016)
PAD_CENTER_Z = HAND_TCP_OFFSET - 0.005  # pads span the TCP height
PALM_HALF = (0.03, 0.1, 0.022)  # m, the hand body box
PAD_FRICTION = "1.5 0.01 0.0001"

ROBOT_BASE_POS = np.array(physics.ROBOT_BASE_POS)


def _rot_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def dh_link_offsets():
    """Fixed part of each joint frame in its parent: (pos [7, 3], rot [7, 3, 3]).

    RotX(alpha) TransX(a) TransZ(d), with the joint's RotZ(q) commuting with TransZ(d).
    """
    pos = np.stack([_rot_x(al) @ np.array([a, 0.0, d]) for a, d, al in zip(DH_A, DH_D, DH_ALPHA)])
    rot = np.stack([_rot_x(al) for al in DH_ALPHA])
    return pos, rot


def _quat_str(rot):
    q = np.zeros(4)
    import mujoco  # local: keeps this module's import light

    mujoco.mju_mat2Quat(q, np.asarray(rot, dtype=np.float64).reshape(-1))
    return " ".join(f"{v:.12g}" for v in q)


def _vec(v):
    return " ".join(f"{float(x):.12g}" for x in v)


def _capsule(name, p0, p1, radius, mass, rgba="0.92 0.92 0.95 1"):
    """A visual capsule (no collision) from p0 to p1 in the body frame, carrying mass."""
    return (f'<geom name="{PREFIX}{name}" type="capsule" fromto="{_vec(p0)} {_vec(p1)}" '
            f'size="{radius:g}" mass="{mass:g}" class="robot_visual" rgba="{rgba}"/>')


def _finger_xml(index: int) -> str:
    """One finger of the parallel gripper: index 0 left (+y, range [0, FINGER_RANGE]), 1 right."""
    sign, side = (1, "left") if index == 0 else (-1, "right")
    joint_range = f"0 {FINGER_RANGE:g}" if index == 0 else f"{-FINGER_RANGE:g} 0"
    return f"""  <body name="{FINGER_JOINTS[index]}" pos="0 0 {FINGER_BASE_Z:g}">
    <joint name="{FINGER_JOINTS[index]}" class="robot_finger" range="{joint_range}"/>
    <geom name="{PREFIX}finger_{side}_shaft" type="box" pos="0 {sign * (0.008 + 0.003):g} 0.025"
          size="0.009 0.008 0.022" class="robot_visual" mass="{FINGER_MASS:g}" material="robot/dark"/>
    <geom name="{PREFIX}pad_{side}" type="box"
          pos="0 {sign * PAD_HALF[1]:g} {PAD_CENTER_Z - FINGER_BASE_Z:g}" size="{_vec(PAD_HALF)}"
          class="robot_collision" friction="{PAD_FRICTION}" mass="0.01" rgba="0.3 0.3 0.3 1"/>
  </body>"""


def robot_mjcf_parts() -> dict:
    """XML fragments that embed the robot in a scene: dict(default, asset, worldbody, actuator,
    contact, tendon, equality). `worldbody` holds the pedestal and the whole arm at ROBOT_BASE_POS.
    """
    default = f"""
<default class="robot">
  <joint damping="{ARM_DAMPING:g}"/>
  <default class="robot_visual">
    <geom contype="0" conaffinity="0" group="1" density="0"/>
  </default>
  <default class="robot_collision">
    <geom contype="1" conaffinity="1" condim="3" group="3" friction="1 0.005 0.0001"
          solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </default>
  <default class="robot_finger">
    <joint type="slide" axis="0 1 0" armature="{FINGER_ARMATURE:g}" damping="{FINGER_DAMPING:g}"/>
  </default>
</default>"""
    asset = """
<material name="robot/white" rgba="0.92 0.92 0.95 1"/>
<material name="robot/dark" rgba="0.2 0.2 0.22 1"/>"""

    pos, rot = dh_link_offsets()
    # Visual capsules: one along each link from its joint origin to the next joint origin, plus a
    # short housing along the joint axis. Masses go on these geoms (arm links never collide).
    next_pos = list(pos[1:]) + [np.array([0.0, 0.0, FLANGE_D])]
    body_xml_open = []
    for i in range(7):
        link = i + 1
        lo, hi = JOINT_LIMITS[i]
        seg = next_pos[i]
        geoms = [_capsule(f"link{link}_housing", (0, 0, -0.06), (0, 0, 0.06), 0.06,
                          0.3 * LINK_MASS[link])]
        if np.linalg.norm(seg) > 1e-6:
            geoms.append(_capsule(f"link{link}_segment", (0, 0, 0), seg, 0.05,
                                  0.7 * LINK_MASS[link]))
        else:
            geoms[0] = _capsule(f"link{link}_housing", (0, 0, -0.08), (0, 0, 0.08), 0.06,
                                LINK_MASS[link])
        body_xml_open.append(
            f'<body name="{PREFIX}link{link}" pos="{_vec(pos[i])}" quat="{_quat_str(rot[i])}" '
            f'gravcomp="1">\n'
            f'  <joint name="{ARM_JOINTS[i]}" type="hinge" axis="0 0 1" '
            f'range="{lo:g} {hi:g}" limited="true" armature="{ARM_ARMATURE[i]:g}"/>\n  '
            + "\n  ".join(geoms))

    hand = f"""
<body name="{HAND_BODY}" pos="0 0 {FLANGE_D:g}" quat="{_quat_str(_rot_z(HAND_YAW))}" gravcomp="1">
  <geom name="{PREFIX}flange" type="capsule" fromto="0 0 -0.01 0 0 0.005" size="0.04"
        class="robot_visual" mass="0.05" material="robot/dark"/>
  <geom name="{PREFIX}hand_palm" type="box" pos="0 0 {PALM_HALF[2] + 0.008:g}"
        size="{_vec(PALM_HALF)}" class="robot_collision" mass="{HAND_MASS:g}" rgba="0.92 0.92 0.95 1"/>
  <site name="{EEF_SITE}" pos="0 0 {HAND_TCP_OFFSET:g}" size="0.005" rgba="1 0 0 1" group="2"/>
  <camera name="{WRIST_CAMERA}" mode="fixed" pos="{_vec(WRIST_CAMERA_POS)}"
          quat="{_vec(WRIST_CAMERA_QUAT)}" fovy="{WRIST_CAMERA_FOVY:g}"/>
{_finger_xml(0)}
{_finger_xml(1)}
</body>"""

    base = physics.ROBOT_BASE_POS
    pedestal_half_h = base[2] / 2.0
    chain = hand
    for opening in reversed(body_xml_open):
        chain = opening + "\n" + chain + "\n</body>"
    worldbody = f"""
<body name="{PREFIX}pedestal" pos="{base[0]:g} {base[1]:g} {pedestal_half_h:g}">
  <geom name="{PREFIX}pedestal" type="box" size="0.12 0.12 {pedestal_half_h - 0.001:g}"
        class="robot_visual" material="robot/dark"/>
</body>
<body name="{BASE_BODY}" pos="{_vec(base)}" childclass="robot">
  <geom name="{PREFIX}link0_geom" type="capsule" fromto="-0.04 0 0.05 0 0 0.2" size="0.07"
        class="robot_visual" mass="{LINK_MASS[0]:g}" material="robot/white"/>
{chain}
</body>"""

    act = []
    for i, name in enumerate(ARM_ACTUATORS):
        lo, hi = JOINT_LIMITS[i]
        act.append(f'<position name="{name}" joint="{name}" kp="{ARM_KP[i]:g}" kv="{ARM_KV[i]:g}" '
                   f'ctrlrange="{lo:g} {hi:g}" forcerange="{-ARM_FORCE_LIMIT[i]:g} '
                   f'{ARM_FORCE_LIMIT[i]:g}"/>')
    for name, (lo, hi) in zip(FINGER_ACTUATORS, ((0.0, FINGER_RANGE), (-FINGER_RANGE, 0.0))):
        act.append(f'<position name="{name}" joint="{name}" kp="{FINGER_KP:g}" kv="{FINGER_KV:g}" '
                   f'ctrlrange="{lo:g} {hi:g}" forcerange="{-FINGER_FORCE_LIMIT:g} '
                   f'{FINGER_FORCE_LIMIT:g}"/>')
    # The two fingers are siblings, so MuJoCo would collide their pads with each other.
    contact = f'<exclude body1="{FINGER_JOINTS[0]}" body2="{FINGER_JOINTS[1]}"/>'
    return {"default": default, "asset": asset, "worldbody": worldbody,
            "actuator": "\n".join(act), "contact": contact, "tendon": "", "equality": ""}


def gripper_targets(command):
    """Gripper action in [-1, 1] (-1 open, +1 close) -> finger targets [..., 2], linearly."""
    import jax.numpy as jnp

    closing = (jnp.clip(command, -1.0, 1.0)[..., None] + 1.0) / 2.0  # 0 open .. 1 closed
    return jnp.asarray(GRIPPER_OPEN) * (1.0 - closing) + jnp.asarray(GRIPPER_CLOSED) * closing


def dh_forward_numpy(q):
    """Reference FK in numpy from the DH table: q [7] -> (tcp position [3], rotation [3, 3]) in
    the world frame (robot base at ROBOT_BASE_POS, axes aligned with the world)."""
    t = np.eye(4)
    t[:3, 3] = ROBOT_BASE_POS
    for a, d, al, qi in zip(DH_A, DH_D, DH_ALPHA, q):
        step = np.eye(4)
        step[:3, :3] = _rot_x(al) @ _rot_z(qi)
        step[:3, 3] = _rot_x(al) @ np.array([a, 0.0, 0.0]) + _rot_x(al) @ _rot_z(qi) @ np.array(
            [0.0, 0.0, d])
        t = t @ step
    flange = np.eye(4)
    flange[:3, :3] = _rot_z(HAND_YAW)
    flange[:3, 3] = [0.0, 0.0, FLANGE_D]
    tcp = np.eye(4)
    tcp[:3, 3] = [0.0, 0.0, HAND_TCP_OFFSET]
    t = t @ flange @ tcp
    return t[:3, 3], t[:3, :3]
