"""Compose a full MuJoCo world: robot + floor + cameras + a scene's fixtures and objects.

`build_model(scene)` returns a cached `mujoco.MjModel`. Scene "empty" (a bare table) is defined
here; any other name is taken from `freqfm_jax.sim.scenes.world_parts(scene)`, which returns XML
fragments dict(asset, worldbody, contact, default, custom): `default` is inserted inside the root
<default> (so it holds <default class="..."> elements), the others inside their sections.

Collision convention: the robot's hand_palm / pad_left / pad_right have contype = conaffinity = 1
(bit 1, "ordinary contact"); the built-in "empty" scene's table carries bit 1 too; the floor has
contype 2 and conaffinity 0, so nothing meets it through bits. Registry scenes (scenes.py) give all
their geoms contype = conaffinity = 0 and list every contact as an explicit <pair>: robot x touch
geoms, object supports, floor x catch spheres (objects.py), plus MJX's `max_geom_pairs` /
`max_contact_points` numerics in `custom` (each enabled pair costs every substep, docs/design.md
§9). Every enabled pair must be implemented by MJX; `build_model` checks it with
`mjx.put_model` and raises ValueError naming the pair otherwise.
"""
import dataclasses
import functools

import mujoco
import numpy as np

from freqfm_jax.sim import physics, robot

BUILTIN_SCENES = ("empty",)
AGENTVIEW_CAMERA = "agentview"
FRONTVIEW_CAMERA = "frontview"
WRIST_CAMERA = robot.WRIST_CAMERA  # on the hand: LIBERO's "eye in hand" view


def _table_parts() -> dict:
    """The default table: a box top whose surface is at TABLE_HEIGHT, centred at TABLE_CENTER."""
    hx, hy, hz = physics.TABLE_HALF_SIZE
    cx, cy = physics.TABLE_CENTER
    top_z = physics.TABLE_HEIGHT - hz
    legs = []
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        legs.append(f'<geom name="table/leg{i}" type="box" pos="{sx * (hx - 0.05):g} '
                    f'{sy * (hy - 0.05):g} {-(top_z) / 2 - hz:g}" size="0.025 0.025 '
                    f'{top_z / 2:g}" contype="0" conaffinity="0" material="table/wood"/>')
    worldbody = (f'<body name="table" pos="{cx:g} {cy:g} {top_z:g}">\n'
                 f'  <geom name="table/top" type="box" size="{hx:g} {hy:g} {hz:g}" '
                 f'contype="1" conaffinity="1" friction="1 0.005 0.0001" material="table/wood"/>\n'
                 + "\n".join("  " + g for g in legs) + "\n</body>")
    asset = '<material name="table/wood" rgba="0.62 0.5 0.38 1"/>'
    return dict(asset=asset, worldbody=worldbody, contact="", default="", custom="")


def scene_parts(scene: str) -> dict:
    """XML fragments of a scene (built-in or from the scenes registry)."""
    if scene == "empty":
        return _table_parts()
    try:
        from freqfm_jax.sim import scenes
    except ImportError as e:  # the scenes module is optional for the built-in scene
        raise ValueError(f"unknown scene {scene!r}: built-ins are {BUILTIN_SCENES} and "
                         f"freqfm_jax.sim.scenes is not importable ({e})") from e
    parts = scenes.world_parts(scene)
    return {k: parts.get(k, "") for k in ("asset", "worldbody", "contact", "default", "custom")}


def _cameras() -> str:
    cx, cy = physics.TABLE_CENTER
    z = physics.TABLE_HEIGHT
    # agentview: in front of the table, looking back at the robot and down at the table (LIBERO's
    # agentview sits at about (0.66, 0, 1.61) in its table frame).
    return (f'<camera name="{AGENTVIEW_CAMERA}" mode="fixed" pos="{cx + 0.9:g} {cy:g} {z + 0.85:g}" '
            f'xyaxes="0 1 0 -0.539 0 0.842" fovy="50"/>\n'
            f'<camera name="{FRONTVIEW_CAMERA}" mode="fixed" pos="{cx + 1.5:g} {cy:g} {z + 0.35:g}" '
            f'xyaxes="0 1 0 -0.2 0 0.98" fovy="45"/>')


def model_xml(scene: str) -> str:
    """The full MJCF text of a scene's world."""
    r = robot.robot_mjcf_parts()
    s = scene_parts(scene)
    return f"""<mujoco model="freqfm_{scene}">
<compiler angle="radian" autolimits="true"/>
{physics.option_xml()}
<visual>
  <global offwidth="1280" offheight="960"/>
  <quality shadowsize="2048"/>
</visual>
<default>
{r["default"]}
{s["default"]}
</default>
<asset>
  <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.3 0.3 0.32" rgb2="0.22 0.22 0.24"
           width="256" height="256"/>
  <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
{r["asset"]}
{s["asset"]}
</asset>
<worldbody>
  <light name="top" pos="0 0 3.0" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7"/>
  <light name="front" pos="1.5 0 2.5" dir="-0.5 0 -1" diffuse="0.3 0.3 0.3"/>
  <geom name="floor" type="plane" size="0 0 0.05" material="floor_mat" contype="2" conaffinity="0"/>
{_cameras()}
{r["worldbody"]}
{s["worldbody"]}
</worldbody>
<contact>
{r["contact"]}
{s["contact"]}
</contact>
<tendon>{r["tendon"]}</tendon>
<equality>{r["equality"]}</equality>
<actuator>
{r["actuator"]}
</actuator>
<custom>{s["custom"]}</custom>
</mujoco>"""


def collision_pairs(model: mujoco.MjModel) -> list:
    """Names of every geom pair the collision filter enables: [(geom1, geom2), ...]."""
    from mujoco.mjx._src import collision_driver

    out = []
    for g1, g2, _ in collision_driver.geom_pairs(model):
        out.append((mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g1) or f"geom{g1}",
                    mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g2) or f"geom{g2}"))
    return out


def check_mjx(model: mujoco.MjModel) -> None:
    """Raise ValueError naming the first geom pair (or feature) MJX does not implement."""
    from mujoco.mjx._src import collision_driver

    for g1, g2, _ in collision_driver.geom_pairs(model):
        t1, t2 = model.geom_type[[g1, g2]]
        if not collision_driver.has_collision_fn(t1, t2):
            n1 = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g1)
            n2 = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g2)
            raise ValueError(f"MJX does not implement collisions between {n1!r} "
                             f"({mujoco.mjtGeom(t1).name}) and {n2!r} ({mujoco.mjtGeom(t2).name}); "
                             "disable the pair (contype/conaffinity) or use boxes/capsules/spheres")
    from mujoco import mjx

    try:
        mjx.put_model(model)
    except NotImplementedError as e:
        raise ValueError(f"MJX cannot take this model: {e}") from e


@functools.lru_cache(maxsize=None)
def build_model(scene: str) -> mujoco.MjModel:
    """The compiled MjModel of `scene` (cached per name; treat it as read-only)."""
    if not isinstance(scene, str):
        raise ValueError(f"scene must be a str, got {type(scene).__name__}")
    model = mujoco.MjModel.from_xml_string(model_xml(scene))
    check_mjx(model)
    return model


@dataclasses.dataclass(frozen=True)
class RobotIndices:
    """Static addresses of the robot inside a composed model (numpy int arrays)."""
    arm_qpos: np.ndarray  # [7] qpos addresses of the arm joints
    arm_dof: np.ndarray  # [7] dof (qvel) addresses of the arm joints
    finger_qpos: np.ndarray  # [2]
    finger_dof: np.ndarray  # [2]
    arm_actuators: np.ndarray  # [7] actuator ids
    finger_actuators: np.ndarray  # [2]
    eef_site: int
    hand_body: int


@functools.lru_cache(maxsize=None)
def robot_indices(scene: str) -> RobotIndices:
    model = build_model(scene)

    def jid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def aid(name):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)

    arm = [jid(n) for n in robot.ARM_JOINTS]
    fing = [jid(n) for n in robot.FINGER_JOINTS]
    return RobotIndices(
        arm_qpos=np.array([model.jnt_qposadr[j] for j in arm]),
        arm_dof=np.array([model.jnt_dofadr[j] for j in arm]),
        finger_qpos=np.array([model.jnt_qposadr[j] for j in fing]),
        finger_dof=np.array([model.jnt_dofadr[j] for j in fing]),
        arm_actuators=np.array([aid(n) for n in robot.ARM_ACTUATORS]),
        finger_actuators=np.array([aid(n) for n in robot.FINGER_ACTUATORS]),
        eef_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, robot.EEF_SITE),
        hand_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot.HAND_BODY),
    )


def home_qpos(model: mujoco.MjModel) -> np.ndarray:
    """[nq] the model's qpos0 with the arm at HOME_QPOS and the gripper open (objects stay where
    the MJCF puts them). Tasks build their initial states on top of this."""
    qpos = np.array(model.qpos0, dtype=np.float64)
    for name, value in zip(robot.ROBOT_JOINTS, list(robot.HOME_QPOS) + list(robot.GRIPPER_OPEN)):
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            raise ValueError(f"model has no joint {name!r}; was it built by world.build_model?")
        qpos[model.jnt_qposadr[j]] = value
    return qpos


def home_ctrl(model: mujoco.MjModel) -> np.ndarray:
    """[nu] actuator targets that hold the home pose with the gripper open."""
    ctrl = np.zeros(model.nu)
    for name, value in zip(robot.ROBOT_ACTUATORS, list(robot.HOME_QPOS) + list(robot.GRIPPER_OPEN)):
        ctrl[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)] = value
    return ctrl
