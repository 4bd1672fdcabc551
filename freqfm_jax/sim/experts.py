"""Scripted experts for the LIBERO-Spatial and LIBERO-Goal tasks, as a phase machine in JAX.

A task's expert is DATA: a row of at most MAX_PHASES phases, each a reusable skill

  REACH    move the TCP to a point (free motion or a precise approach)
  GRASP    hold the point and close the gripper; records the grasp offset (TCP - object)
  CARRY    move the HELD object (its body origin) to a point: the TCP target is the point plus
           the live grasp offset (clipped to +-CARRY_SLIP of the recorded one); lift, carry, lower
  RELEASE  hold the previous phase's target and open the gripper
  PUSH     slow straight motion at a held height with a fixed gripper command: pull a drawer
           handle, push a plate, push the stove knob's fin
  DONE     hold still

and a point is  where(mask_b, P[b], P[a]) + offset  over the scene's reference points P (live
body / site / geom positions from mjx.Data, plus WORLD = 0 and ENTRY = the TCP when the phase
began), so layout noise is handled. Each phase also holds a gripper command, a hand orientation
(pitch about world y, then yaw about world z, applied to the home orientation), a speed limit, a
tolerance, a minimum and a maximum duration and a noise group. Per episode: random offsets per
noise group (a few mm), a speed scale, and per-step Gaussian action noise.

    expert = Expert(env)                                   # tables for env.scene's tasks
    es = expert.init(task_id, rng)                         # ExpertState
    action, es = expert.action(env_state, es, task_id, rng)   # LIBERO action [7], in [-1, 1]

`rollout_demos(env, task_ids, seeds, max_steps)` runs reset + lax.scan(expert, env.step) for a
batch of episodes in one jitted program (vmapped; lax.map on CPU, see batching.py), recording observations, actions and success.
"""
import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from freqfm_jax.sim import batching, objects, robot, scenes, tasks
from freqfm_jax.sim import controller as controller_lib

REACH, GRASP, CARRY, RELEASE, PUSH, DONE = range(6)
KINDS = ("reach", "grasp", "carry", "release", "push", "done")
MAX_PHASES = 20
NOISE_GROUPS = 4  # group 0 never moves (zero offset)
WORLD, ENTRY = 0, 1  # special reference points
POS_GAIN = 0.8  # fraction of the position error asked for in one control step
ROT_GAIN = 0.8
ROT_TOL = 0.12  # rad, orientation error under which a phase may end
CARRY_SLIP = 0.02  # m, how far the live grasp offset may drift from the recorded one
ACTION_NOISE = 0.03  # std of the per-step Gaussian action noise (action units)
WAYPOINT_NOISE = 0.003  # m, default +- uniform xy offset of a noise group
SPEED_RANGE = (0.85, 1.15)  # per-episode speed scale


@dataclasses.dataclass(frozen=True)
class Phase:
    kind: int
    a: str = "world"  # reference names: "world", "entry", "body:NAME", "site:NAME", "geom:NAME"
    b: str = "world"
    mask_b: tuple = (False, False, False)  # per axis: take the point from b instead of a
    offset: tuple = (0.0, 0.0, 0.0)
    grip: float = -1.0
    pitch: float = 0.0  # rad about world y (negative: fingertips toward +x)
    yaw: float = 0.0  # rad about world z
    speed: float = 0.7  # max |position action| (action units; 1 = 5 cm per step)
    tol: float = 0.01  # m
    hold: int = 1  # min steps in the phase
    timeout: int = 60  # max steps in the phase
    group: int = 0  # noise group
    held: str = "world"  # the held object (GRASP records, CARRY uses)


# --- skills (phase lists) ---------------------------------------------------------------------
def pick(obj, grasp_offset, group=1, approach=0.08, lift_z=None, lift_speed=0.5, held=None,
         pitch=0.0):
    """Reach above `obj` + grasp_offset, descend, close; optional lift (object origin to lift_z).

    `held`: the body that is carried (default `obj`); `obj` may then be a part of it (a geom) that
    the approach and the grasp aim at. `pitch`: the hand's pitch in every phase (Phase.pitch)."""
    held = held or obj
    gx, gy, gz = grasp_offset
    out = [Phase(REACH, obj, offset=(gx, gy, gz + approach), pitch=pitch, speed=0.8, tol=0.015,
                 group=group),
           Phase(REACH, obj, offset=(gx, gy, gz), pitch=pitch, speed=0.35, tol=0.005,
                 timeout=40, group=group),
           Phase(GRASP, obj, offset=(gx, gy, gz), grip=1.0, pitch=pitch, speed=0.2, tol=1.0,
                 hold=7, group=group, held=held)]
    if lift_z is not None:
        out.append(Phase(CARRY, held, "world", (False, False, True), (0.0, 0.0, lift_z), grip=1.0,
                         pitch=pitch, speed=lift_speed, tol=0.015, held=held))
    return out


def place(obj, dest, offset, carry_z, group=2, release_hold=5, carry_speed=0.6, pitch=0.0):
    """Carry the held `obj` above dest + offset (origin at carry_z), lower it there, release."""
    dx, dy, dz = offset
    return [Phase(CARRY, dest, "world", (False, False, True), (dx, dy, carry_z), grip=1.0,
                  pitch=pitch, speed=carry_speed, tol=0.012, group=group, held=obj),
            Phase(CARRY, dest, offset=(dx, dy, dz), grip=1.0, pitch=pitch, speed=0.3, tol=0.006,
                  timeout=40, group=group, held=obj),
            Phase(RELEASE, grip=-1.0, pitch=pitch, tol=1.0, hold=release_hold),
            Phase(REACH, "entry", offset=(0.0, 0.0, 0.08), pitch=pitch, speed=0.5, tol=0.02)]


def pick_place(obj, grasp_offset, dest, offset, carry_z, carry_speed=0.6, lift_speed=0.5,
               grasp_at=None, pitch=0.0):
    """pick + place; `grasp_at`: a part of `obj` (a geom reference) the grasp aims at, with
    grasp_offset relative to it; `pitch`: the hand's pitch throughout."""
    return (pick(grasp_at or obj, grasp_offset, lift_z=carry_z, lift_speed=lift_speed,
                 held=obj, pitch=pitch)
            + place(obj, dest, offset, carry_z, carry_speed=carry_speed, pitch=pitch))


def hook_pull(handle, cabinet, pull_x, hook_dx, pitch=0.0, dz=0.0):
    """Closed gripper behind a drawer handle (on its +x side), pull toward -x to cabinet + pull_x."""
    return [Phase(REACH, handle, offset=(hook_dx, 0.0, dz + 0.09), grip=1.0, pitch=pitch,
                  speed=0.7, tol=0.012, timeout=70, group=1),
            Phase(REACH, handle, offset=(hook_dx, 0.0, dz), grip=1.0, pitch=pitch, speed=0.3,
                  tol=0.005, timeout=40, group=1),
            Phase(PUSH, handle, cabinet, (True, False, False), (pull_x, 0.0, dz), grip=1.0,
                  pitch=pitch, speed=0.35, tol=0.01, timeout=60),
            Phase(REACH, "entry", offset=(-0.03, 0.0, 0.08), grip=-1.0, speed=0.5, tol=0.02,
                  timeout=30)]


def push(obj, contact, direction, dest, dest_offset=(0.0, 0.0), height=0.013, pitch=0.0,
         yaw=0.0, grip=-1.0, approach=0.03, speed=0.2, group=1):
    """Push `obj` along the unit (x, y) `direction` until its origin is at dest + dest_offset.

    `contact`: the TCP's (x, y) offset from the object's origin when the pads touch it. Lower
    the hand `approach` m behind that point, then move the TCP straight to where it is when the
    object is at the destination, at a fixed height. Why the destination and not the object's
    own position: the previous expert followed the plate's x, and the plate drifted away with
    it; why not CARRY: its live-offset correction let the pads climb onto the plate."""
    d = np.asarray(direction, np.float64)
    start, end = np.asarray(contact) - approach * d, np.add(contact, dest_offset)
    hand = {"grip": grip, "pitch": pitch, "yaw": yaw}
    # Transit with closed fingers and no yaw, opening and turning only above the object (open
    # fingers turning near the wine bottle's neck dragged it over).
    return [Phase(REACH, obj, offset=(*start, height + 0.09), grip=1.0, pitch=pitch, speed=0.7,
                  tol=0.015, group=group),
            Phase(REACH, obj, offset=(*start, height), speed=0.3, tol=0.006, timeout=40,
                  group=group, **hand),
            Phase(PUSH, dest, offset=(*end, height), speed=speed, tol=0.01, timeout=60, **hand),
            Phase(REACH, "entry", offset=(*(-approach * d), 0.08), speed=0.5, tol=0.02,
                  timeout=30, **hand)]


def pad_tip(pitch):
    """(dx, dz) from the TCP to the finger pads' lowest point, the hand pitched by `pitch` (about
    world y from the home orientation): the edge a pitched hand pushes with."""
    rot = _rot_y(pitch) @ _home_rotation()
    z0 = robot.PAD_CENTER_Z - robot.HAND_TCP_OFFSET
    corners = np.array([[sx * robot.PAD_HALF[0], 0.0, z0 + sz * robot.PAD_HALF[2]]
                        for sx in (-1, 1) for sz in (-1, 1)]) @ rot.T
    low = corners[np.argmin(corners[:, 2])]
    return low[0], low[2]


# --- the 20 tasks ----------------------------------------------------------------------------
_CAB = scenes.CABINET
BOWL_GRASP = (0.0, objects.BOWL_HALF - objects.BOWL_WALL, 0.03)  # pinch the +y wall
# The Spatial experts pinch it 9 mm lower, the TCP 21 mm above the bowl's origin (its bottom face):
# the pads' lower edge is then at the bowl's floor (10 mm) and they hold the wall along 36 of its
# 45 mm, nearer the bowl's centre of mass. At 30 mm (the pads over its top 26 mm) the bowl slipped
# and turned in the pinch while carried and lowered at the 10 ms step, and landed > 3 cm off the
# plate or fell: Spatial 142 / 160 CPU demo seeds at 30 mm, 154 / 160 at 21 mm (147 at 23 mm, 151
# at 25 mm; tasks 4 and 7 12 -> 13 and 14 -> 16 / 16). The Goal bowl tasks (11, 13, 14, 18) were
# 63 / 64 at 30 mm and 61 / 64 at 21 mm, so they keep BOWL_GRASP (2026-12-13).
SPATIAL_BOWL_GRASP = BOWL_GRASP[:2] + (0.021,)
CHEESE_GRASP = (0.0, 0.0, objects.CREAM_CHEESE_HALF[2])
BOTTLE_GRASP = (0.0, 0.0, 0.195)  # the neck: the palm must clear the bottle's top
# The same point relative to the neck capsule's centre, which the bottle tasks' approach and grasp
# aim at: aimed at the body origin (its base), the GRASP phase chased the base when the freshly
# pinched bottle swung about the pads (10 ms step, task 19: the base swung 14 mm in one control
# step, the hand followed it and slid the neck out over the pads' edge) (2026-12-13).
BOTTLE_NECK_REF = "geom:wine_bottle_1_neck"
BOTTLE_NECK_GRASP = (0.0, 0.0,
                     BOTTLE_GRASP[2] - (objects.BOTTLE_NECK[0] + objects.BOTTLE_NECK[1]) / 2)
# Carry speed of the bottle to the cabinet top (action units; place's default 0.6 = 3 cm per
# step). Pinched by the neck, the bottle swung about the pads during the fast carry (10-20 deg
# near its end) and turned out of them, falling on the cabinet top or the table: with the stiff
# finger servo 9 / 16 demo seeds failed so at 0.6, 3 / 16 at 0.3 (the bench's "final phase 8"
# failures). A looser pinch (grip 0.7) or a 6 cm higher carry did not help (9 / 16 and 11 / 16
# failed) (2026-12-13). At the 10 ms physics step 0.3 still lost it in 2 / 4 seeds (the neck crept
# to the pads' edge); 0.15 with a 0.2 lift (BOTTLE_LIFT_SPEED): 4 / 4 (2026-12-13).
BOTTLE_CARRY_SPEED = 0.15
BOTTLE_LIFT_SPEED = 0.2
PLATE_TOP = 2 * objects.PLATE_HALF_Z
PULL_PITCH = -0.5  # rad: fingertips toward +x, the wrist stays within reach behind them
# Table bowls beyond this x (m, the table centre at 0) are grasped with the hand pitched by
# FAR_BOWL_PITCH (rad): the vertical hand is at its reach limit there (_spatial_phases).
FAR_BOWL_X = 0.10
FAR_BOWL_PITCH = -0.3
PLATE_PUSH_Z = objects.PLATE_HALF_Z * 0.75  # pad tip height above the table when pushing the plate
# The left push's TCP sits this far +x of the plate's centre: its -x pad then clears the cream
# cheese by ~2.5 cm, and both pads (8.8 cm apart) still touch the plate's edge, so the push
# stays inside them and does not turn it.
PLATE_PUSH_DX = 0.015
# Plate push speed (action units: 0.12 = 6 mm per step). At 0.2 the pads met the plate's rim in
# jolts that sent it sliding several cm past the TCP and turning it (10-15 deg), so it ended 2-6
# cm off the region, more often with the stiffer finger servo (13 / 16 demo seeds, 16 / 16 with
# the earlier soft one); at 0.12: 16 / 16 (0.1: 15 / 16) (2026-12-13).
PLATE_PUSH_SPEED = 0.12
# Handle bar centre relative to the cabinet origin in x (drawer closed).
HANDLE_X = -objects.CABINET_HALF[0] - objects.HANDLE_OFFSET - objects.HANDLE_HALF[0]
PULL = 0.155  # m of drawer travel asked for (Open: q > 0.14; the slide ends at 0.16)
TOP_HOOK_DX = objects.HANDLE_HALF[0] + robot.PAD_HALF[0] + 0.003
# The middle handle is hooked like the top one, hand vertical: only the pads meet the handles (the
# palm passes through fixtures), and the closed pads descend through the top handle's 3 cm gap.
# (A -72 deg pitched hand, the earlier approach, sent the IK through wild arm configurations.)
MID_HOOK_DX = objects.HANDLE_HALF[0] + robot.PAD_HALF[0] + 0.005


# First straight up (Goal scene): at home the open fingertips rest on the wine bottle's neck in
# about half the initial states (a pad ~1 mm into its top), and a sideways first move tipped the
# bottle over. Task 19 at the 10 ms step: its first reach (5 cm sideways to above the bottle)
# knocked the bottle over in 2 / 4 seeds before the grasp (every phase then ran to DONE); with
# this lift and the neck-aimed grasp (BOTTLE_NECK_REF): 8 / 8 (2026-12-13).
LIFT_OFF_NECK = Phase(REACH, "entry", offset=(0.0, 0.0, 0.03), speed=0.5, tol=0.01, timeout=10)


def _spatial_phases(task):
    start = dict(task.layout)["akita_black_bowl_1"]
    carry = {"fixture": 1.17, "on": 1.03}.get(start[0], 1.0)
    if start[0] == "fixture" and "top_region" in start[1]:
        carry = 1.14
    if start[0] == "fixture" and "cook_region" in start[1]:
        # The burner is low (4 cm): the cabinet's 1.17 m was a 23 cm lift before a 45 cm carry,
        # over which the pinched bowl turned out of the pads (1 of 8 seeds; 8 of 8 at 1.03).
        carry = 1.03
    # Next to the cookie box (task 6) the bowl sits 0.81 m from the robot base, at the edge of the
    # vertical hand's workspace: the elbow (joint 4) is almost straight there (the IK, converged,
    # ends at q4 -0.40 of its -0.07 limit and still 1.5 cm short of the bowl's x). At the 10 ms
    # step the fast reach overshot joint 4 toward the stop (to -0.15), the wrist rang (joint 6
    # +-0.15 rad a step) and the descent stayed 2-5 cm short in x, so the inner pad landed on the
    # bowl's -x wall and tipped it (9 / 16 CPU demo seeds, with a 0.15 descent that did not fix
    # it). Pitching the hand (fingertips toward +x) moves the wrist back toward the base: at
    # -0.3 rad the IK is exact there with q4 -1.14, the descent stays within 4 mm in x and the
    # joints do not ring: 31 / 32 seeds (descent 0.35; 30 / 32 at 0.15, 31 / 32 at pitch -0.2). The
    # pitch is kept to the release: the pads pinch along y, so it leaves the wall grip alike. (A
    # slower reach, 0.6 for every Spatial task, had been worse: 67 / 80 vs 71 / 80, 8 seeds.)
    # (2026-12-13)
    pitch = FAR_BOWL_PITCH if start[0] == "table" and start[1] > FAR_BOWL_X else 0.0
    return pick_place("body:akita_black_bowl_1", SPATIAL_BOWL_GRASP, "body:plate_1",
                      (0.0, 0.0, PLATE_TOP + 0.008), carry, pitch=pitch)


def _goal_phases(task):
    bowl, cab = "body:akita_black_bowl_1", f"body:{_CAB}"
    name = task.name
    if name == "open_the_middle_drawer_of_the_cabinet":
        return hook_pull(f"geom:{_CAB}_middle_handle", cab, HANDLE_X + MID_HOOK_DX - PULL,
                         MID_HOOK_DX)
    if name == "put_the_bowl_on_the_stove":
        return pick_place(bowl, BOWL_GRASP, f"site:{scenes.STOVE}_cook_region",
                          (0.0, 0.0, objects.BURNER_HALF[2] + 0.008),
                          1.0)
    if name == "put_the_wine_bottle_on_top_of_the_cabinet":
        return [LIFT_OFF_NECK] + pick_place("body:wine_bottle_1", BOTTLE_NECK_GRASP,
                                            f"site:{_CAB}_top_side", (-0.05, 0.07, 0.01), 1.14,
                                            BOTTLE_CARRY_SPEED, BOTTLE_LIFT_SPEED,
                                            grasp_at=BOTTLE_NECK_REF)
    if name == "open_the_top_drawer_and_put_the_bowl_inside":
        return (hook_pull(f"geom:{_CAB}_top_handle", cab, HANDLE_X + TOP_HOOK_DX - PULL,
                          TOP_HOOK_DX)
                + pick_place(bowl, BOWL_GRASP, f"site:{_CAB}_top_region", (-0.01, 0.0, -0.022),
                             1.14))
    if name == "put_the_bowl_on_top_of_the_cabinet":
        return pick_place(bowl, BOWL_GRASP, f"site:{_CAB}_top_side", (-0.03, 0.05, 0.008), 1.17)
    if name == "push_the_plate_to_the_front_of_the_stove":
        # The plate goes toward the robot (-x) and left (+y). A push from its far (+x) side
        # needs the TCP at x ~0.12-0.15 m, beyond the vertical hand's reach at the table (0.10
        # m at y = 0.21, 0.12 m at y = 0); a diagonal push from its -y side ends inside the
        # cream cheese. So: push it left first (open fingers spread along x, a stable two-point
        # push, passing the cheese on its +x side), then toward the robot with the hand pitched
        # so that the fingertips reach the plate's far edge (reach 0.18 m at this pitch).
        plate, region = "body:plate_1", "site:main_table_stove_front_region"
        start_x = dict(task.layout)["plate_1"][1]
        region_x = scenes.TABLE_REGIONS[task.scene]["stove_front_region"][0]
        tip_dx, tip_dz = pad_tip(PULL_PITCH)
        return ([LIFT_OFF_NECK]
                + push(plate, (PLATE_PUSH_DX, -objects.PLATE_HALF - robot.PAD_HALF[0]), (0.0, 1.0),
                     region, (start_x - region_x, 0.0), yaw=np.pi / 2, speed=PLATE_PUSH_SPEED)
                + push(plate, (objects.PLATE_HALF - tip_dx, 0.0), (-1.0, 0.0), region,
                       height=PLATE_PUSH_Z - tip_dz, pitch=PULL_PITCH, speed=PLATE_PUSH_SPEED))
    if name == "put_the_cream_cheese_in_the_bowl":
        return pick_place("body:cream_cheese_1", CHEESE_GRASP, bowl, (0.0, 0.0, 0.022), 0.975)
    if name == "turn_on_the_stove":
        knob = f"body:{scenes.STOVE}_knob"
        # Pads 2 mm behind the fin and 8 mm above the knob's origin (6 mm / 15 mm with the 18 mm
        # pads): at the 10 ms step the higher push turned the knob too little in 2 / 4 seeds.
        fin_dx = objects.KNOB_FIN_HALF[0] + robot.PAD_HALF[0] + 0.002
        return [Phase(REACH, knob, offset=(fin_dx, 0.017, 0.1), grip=1.0, speed=0.7, tol=0.012,
                      group=1),
                Phase(REACH, knob, offset=(fin_dx, 0.017, 0.008), grip=1.0, speed=0.3,
                      tol=0.005, timeout=40, group=1),
                Phase(PUSH, knob, offset=(-0.025, 0.017, 0.008), grip=1.0, speed=0.2, tol=0.006,
                      timeout=50),
                Phase(REACH, "entry", offset=(0.0, 0.0, 0.08), grip=1.0, speed=0.5, tol=0.02)]
    if name == "put_the_bowl_on_the_plate":
        return pick_place(bowl, BOWL_GRASP, "body:plate_1", (0.0, 0.0, PLATE_TOP + 0.008), 1.0)
    if name == "put_the_wine_bottle_on_the_rack":
        return [LIFT_OFF_NECK] + pick_place("body:wine_bottle_1", BOTTLE_NECK_GRASP,
                                            f"site:{scenes.RACK}_top_region", (0.0, 0.0, 0.008),
                                            1.0, lift_speed=BOTTLE_LIFT_SPEED,
                                            grasp_at=BOTTLE_NECK_REF)
    raise ValueError(f"no scripted expert for task {name!r}")


def task_phases(task_id: int) -> list:
    """The phase list of registry task `task_id`."""
    task = tasks.get(task_id)
    phases = _spatial_phases(task) if task.suite == "spatial" else _goal_phases(task)
    if len(phases) >= MAX_PHASES:
        raise ValueError(f"task {task.name!r}: {len(phases)} phases > {MAX_PHASES - 1}")
    return phases + [Phase(DONE, "entry", grip=phases[-1].grip, tol=1.0, timeout=10**6)]


# --- compiled tables --------------------------------------------------------------------------
class Table(NamedTuple):
    """Phase tables over registry task ids: [len(TASKS), MAX_PHASES(, 3)]."""
    kind: jnp.ndarray
    a: jnp.ndarray
    b: jnp.ndarray
    mask_b: jnp.ndarray
    offset: jnp.ndarray
    grip: jnp.ndarray
    rot: jnp.ndarray  # [T, P, 3, 3] target hand orientation
    speed: jnp.ndarray
    tol: jnp.ndarray
    hold: jnp.ndarray
    timeout: jnp.ndarray
    group: jnp.ndarray
    held: jnp.ndarray


class ExpertState(NamedTuple):
    phase: jnp.ndarray  # [] int32
    t: jnp.ndarray  # [] int32, steps spent in the phase
    entry_tcp: jnp.ndarray  # [3] TCP when the phase began
    last_target: jnp.ndarray  # [3]
    grasp_offset: jnp.ndarray  # [3] TCP - held object at the last GRASP step
    noise: jnp.ndarray  # [NOISE_GROUPS, 3] per-episode waypoint offsets
    speed_scale: jnp.ndarray  # []


def _rot_y(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _home_rotation():
    _, rot, _, _ = controller_lib.forward_kinematics(jnp.asarray(robot.HOME_QPOS, jnp.float32))
    return np.asarray(rot, np.float64)


class Expert:
    """The scripted experts of one scene's tasks (tables built host-side from env.model)."""

    def __init__(self, env):
        if env.registry is None:
            raise ValueError("Expert needs a registry scene (kitchen_table / kitchen_goal)")
        self.env = env
        model = env.model
        self.scene = env.scene
        refs = {"world": WORLD, "entry": ENTRY}
        bodies, sites, geoms = [], [], []
        kinds = {"body": (mujoco.mjtObj.mjOBJ_BODY, bodies),
                 "site": (mujoco.mjtObj.mjOBJ_SITE, sites),
                 "geom": (mujoco.mjtObj.mjOBJ_GEOM, geoms)}
        phase_lists = {t.id: task_phases(t.id) for t in tasks.TASKS if t.scene == self.scene}
        names = sorted({n for ps in phase_lists.values() for p in ps for n in (p.a, p.b, p.held)}
                       - set(refs))
        for order in ("body", "site", "geom"):
            for n in names:
                kind, name = n.split(":", 1)
                if kind not in kinds:
                    raise ValueError(f"reference {n!r}: kind must be body, site or geom")
                if kind != order:
                    continue
                obj, lst = kinds[kind]
                i = mujoco.mj_name2id(model, obj, name)
                if i < 0:
                    raise ValueError(f"reference {n!r} not in scene {self.scene!r}")
                lst.append(i)
        for order, lst in (("body", bodies), ("site", sites), ("geom", geoms)):
            kind_names = [n for n in names if n.startswith(order + ":")]
            for n in kind_names:
                refs[n] = len(refs)
        self.body_ids = np.array(bodies, np.int32)
        self.site_ids = np.array(sites, np.int32)
        self.geom_ids = np.array(geoms, np.int32)
        self.refs = refs
        home = _home_rotation()
        nt, npn = len(tasks.TASKS), MAX_PHASES
        cols = {"kind": np.full((nt, npn), DONE, np.int32),
                "a": np.full((nt, npn), ENTRY, np.int32),
                "b": np.zeros((nt, npn), np.int32), "mask_b": np.zeros((nt, npn, 3), bool),
                "offset": np.zeros((nt, npn, 3), np.float32),
                "grip": -np.ones((nt, npn), np.float32),
                "rot": np.broadcast_to(home, (nt, npn, 3, 3)).astype(np.float32).copy(),
                "speed": np.full((nt, npn), 0.5, np.float32),
                "tol": np.ones((nt, npn), np.float32), "hold": np.ones((nt, npn), np.int32),
                "timeout": np.full((nt, npn), 10**6, np.int32),
                "group": np.zeros((nt, npn), np.int32), "held": np.zeros((nt, npn), np.int32)}
        for tid, ps in phase_lists.items():
            for j, p in enumerate(ps):
                cols["kind"][tid, j] = p.kind
                cols["a"][tid, j] = refs[p.a]
                cols["b"][tid, j] = refs[p.b]
                cols["mask_b"][tid, j] = p.mask_b
                cols["offset"][tid, j] = p.offset
                cols["grip"][tid, j] = p.grip
                cols["rot"][tid, j] = _rot_z(p.yaw) @ _rot_y(p.pitch) @ home
                cols["speed"][tid, j] = p.speed
                cols["tol"][tid, j] = p.tol
                cols["hold"][tid, j] = p.hold
                cols["timeout"][tid, j] = p.timeout
                cols["group"][tid, j] = p.group
                cols["held"][tid, j] = refs[p.held]
        self.phase_lists = phase_lists
        self.table = Table(**{k: jnp.asarray(v) for k, v in cols.items()})

    # --- per-step ------------------------------------------------------------------------------
    def points(self, data, entry_tcp):
        """[R, 3] reference points: WORLD, ENTRY, bodies, sites, geoms (live)."""
        return jnp.concatenate([jnp.zeros((1, 3)), entry_tcp[None],
                                data.xpos[self.body_ids], data.site_xpos[self.site_ids],
                                data.geom_xpos[self.geom_ids]], axis=0)

    def init(self, task_id, rng, data=None) -> ExpertState:
        """ExpertState at an episode's start (rng [2] key). `data`: the reset mjx.Data."""
        k_noise, k_speed = jax.random.split(rng)
        noise = jax.random.uniform(k_noise, (NOISE_GROUPS, 3), minval=-1.0, maxval=1.0)
        noise = noise * jnp.array([WAYPOINT_NOISE, WAYPOINT_NOISE, 0.3 * WAYPOINT_NOISE])
        noise = noise.at[0].set(0.0)
        speed = jax.random.uniform(k_speed, (), minval=SPEED_RANGE[0], maxval=SPEED_RANGE[1])
        tcp = jnp.zeros(3) if data is None else self._tcp(data)[0]
        zero = jnp.zeros((), jnp.int32)
        return ExpertState(zero, zero, tcp, tcp, jnp.zeros(3), noise, speed)

    def _tcp(self, data):
        q = data.qpos[np.array(self.env.controller.arm_qpos)]
        tcp, rot, _, _ = controller_lib.forward_kinematics(q)
        return tcp, rot

    def action(self, env_state, es: ExpertState, task_id, rng):
        """(env State, ExpertState, task_id [], rng key) -> (action [7] in [-1, 1], ExpertState)."""
        tb = self.table
        tid = jnp.clip(jnp.asarray(task_id, jnp.int32), 0, tb.kind.shape[0] - 1)
        ph = es.phase
        row = jax.tree_util.tree_map(lambda x: x[tid, ph], tb)
        data = env_state.data
        tcp, rot = self._tcp(data)
        pts = self.points(data, es.entry_tcp)
        point = jnp.where(row.mask_b, pts[row.b], pts[row.a]) + row.offset + es.noise[row.group]
        live = tcp - pts[row.held]
        carry_offset = es.grasp_offset + jnp.clip(live - es.grasp_offset, -CARRY_SLIP, CARRY_SLIP)
        target = jnp.where(row.kind == CARRY, point + carry_offset, point)
        target = jnp.where((row.kind == RELEASE) | (row.kind == DONE), es.last_target, target)
        err = target - tcp
        a_pos = POS_GAIN * err / controller_lib.POS_SCALE
        limit = row.speed * es.speed_scale
        # A PUSH limits only its travel (x, y) and holds its height at full gain: a pad a few mm
        # below a 16 mm plate's top otherwise rose over it (the pitched arm's self-motion lifts
        # the TCP by ~1 cm, and a speed-limited step left ~1 mm per step to correct it).
        push = row.kind == PUSH
        travel = jnp.linalg.norm(jnp.where(push, a_pos.at[2].set(0.0), a_pos))
        scale = jnp.minimum(1.0, limit / (travel + 1e-9))
        a_pos = a_pos * jnp.where(push, jnp.array([scale, scale, 1.0]), scale)
        rot_err = controller_lib.mat_to_axis_angle(row.rot @ rot.T)
        a_rot = jnp.clip(ROT_GAIN * rot_err / controller_lib.ROT_SCALE, -1.0, 1.0)
        noise = ACTION_NOISE * jax.random.normal(rng, (6,))
        action = jnp.concatenate([a_pos, a_rot]) + noise
        action = jnp.clip(jnp.concatenate([action, row.grip[None]]), -1.0, 1.0)
        t = es.t + 1
        reached = (jnp.linalg.norm(err) < row.tol) & (jnp.linalg.norm(rot_err) < ROT_TOL)
        advance = ((reached & (t >= row.hold)) | (t >= row.timeout)) & (row.kind != DONE)
        grasp_offset = jnp.where(row.kind == GRASP, live, es.grasp_offset)
        keep_target = (row.kind == RELEASE) | (row.kind == DONE)
        last_target = jnp.where(keep_target, es.last_target, target)
        new = ExpertState(
            phase=jnp.where(advance, jnp.minimum(ph + 1, MAX_PHASES - 1), ph),
            t=jnp.where(advance, 0, t),
            entry_tcp=jnp.where(advance, tcp, es.entry_tcp),
            last_target=last_target, grasp_offset=grasp_offset, noise=es.noise,
            speed_scale=es.speed_scale)
        return action, new


# --- batched demonstration rollout ---------------------------------------------------------
class Demos(NamedTuple):
    """Batched rollout record. obs leaves [B, T, ...], action [B, T, 7] (the action taken at
    step t from observation t), success/done [B, T] (after the step), length [B] = number of
    steps up to and including the first success (max_steps when never successful)."""
    obs: dict
    action: jnp.ndarray
    success: jnp.ndarray
    done: jnp.ndarray
    length: jnp.ndarray
    phase: jnp.ndarray  # [B, T] expert phase at each step (diagnostics)
    qpos: jnp.ndarray  # [B, T, nq] qpos after each step (diagnostics, rendering)


@functools.cache
def _expert_for(env):
    return Expert(env)


def make_rollout(env, max_steps: int):
    """A jitted fn(task_ids [B] int32, keys [B] key data) -> Demos for `env` (cached per env)."""
    expert = _expert_for(env)
    max_steps = int(max_steps)

    def one(task_id, key):
        # The reset key is the seed's key itself: the same initial state as an evaluation with it.
        state = env.reset(key, task_id)
        k_expert, k_steps = jax.random.split(jax.random.fold_in(key, 1))
        es = expert.init(task_id, k_expert, state.data)

        def body(carry, k):
            state, es = carry
            action, es2 = expert.action(state, es, task_id, k)
            obs = state.obs
            nxt = env.step(state, action)
            return (nxt, es2), (obs, action, nxt.success, nxt.done, es.phase, nxt.data.qpos)

        keys = jax.random.split(k_steps, max_steps)
        _, (obs, action, success, done, phase, qpos) = jax.lax.scan(body, (state, es), keys)
        first = jnp.argmax(success)
        length = jnp.where(jnp.any(success), first + 1, max_steps).astype(jnp.int32)
        return Demos(obs, action, success, done, length, phase, qpos)

    def batch(task_ids, keys):
        return batching.map_envs(one)(task_ids, jax.random.wrap_key_data(keys))

    return jax.jit(batch)


_ROLLOUTS = {}


def rollout_demos(env, task_ids, seeds, max_steps: int) -> Demos:
    """Run the scripted experts: task_ids [B], seeds [B] (from tasks.seeds(..., "demo", ...));
    episode b starts at tasks.initial_qpos(model, task_ids[b], key(seeds[b])) - the same initial
    state an evaluation with that seed sees - and the expert's noise comes from that key too."""
    task_ids = np.asarray(task_ids, np.int32)
    seeds = np.asarray(seeds)
    if task_ids.shape != seeds.shape or task_ids.ndim != 1:
        raise ValueError(f"task_ids {task_ids.shape} and seeds {seeds.shape} must be equal [B]")
    wrong = sorted(set(task_ids.tolist()) - set(env.task_ids))
    if wrong:
        raise ValueError(f"tasks {wrong} are not tasks of env scene {env.scene!r}")
    key = (id(env), int(max_steps))
    if key not in _ROLLOUTS:
        _ROLLOUTS[key] = (env, make_rollout(env, max_steps))
    fn = _ROLLOUTS[key][1]
    keys = jax.vmap(lambda s: jax.random.key_data(jax.random.key(s)))(jnp.asarray(seeds))
    return fn(jnp.asarray(task_ids), keys)
