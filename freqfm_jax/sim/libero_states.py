"""LIBERO's own 50 fixed initial states of a registered task, mapped onto our model's qpos.

    table = libero_states.qpos_table(task_id)        # [50, nq] float64, validated, cached
    rows = libero_states.episode_qpos(task_ids, n)   # [B, nq]: the first n rows of each task

LIBERO's rows (sim/libero_source.py: robosuite's [time, qpos, qvel] of LIBERO's model) hold the
robot's joints, each BDDL object's free joint in the :objects order and the fixtures'
articulated joints in the :fixtures order; our model orders its objects otherwise
(scenes.FREE_OBJECTS), so everything is matched by NAME, never by position. An object the task
parks (LIBERO-Object: the scene holds the suite's eleven, LIBERO's file the task's seven) keeps
the registry's parked pose (layouts.LAYOUTS; layouts.presence zeroes its object-state rows).
Per row, for LIBERO's objects:

  robot      our home pose (world.home_qpos: HOME_QPOS, LIBERO's home, gripper open), as in the
             registry's states, not LIBERO's joints: those add LIBERO's initialisation noise to
             the same home pose, which in our Goal scene starts a finger pad inside the wine
             bottle's neck (the home pose's pads hover just above it; docs/decisions.md);
  xy         the object's offset from where LIBERO aims it, added to where ours aims it: a
             workspace region's centre (BDDL ranges; LIBERO-Object's floor is our table top,
             docs/decisions.md) -> our layout point of that object (six Spatial points are
             moved, tests/test_libero_source.py REGION_DEVIATIONS; at LIBERO's centres our
             square footprints would touch); a fixture's region (cabinet
             top, drawer, stove) -> our nominal point there, LIBERO's aim being the centre of
             its 50 draws (the region's site pose inside LIBERO's mesh is not in the files); a
             stacked object keeps its support's xy (LIBERO's are equal);
  z          never LIBERO's (its mesh origins are not our primitives' bottom faces): our rest
             height on the object's support (layouts.LAYOUTS: table, object, cabinet top,
             drawer floor, burner, + layouts.PLACE_CLEARANCE);
  yaw        the turn about z from its category's MESH_QUAT (LIBERO's orientation of the mesh
             standing as ours at yaw 0; the HOPE cans, bottles and cartons are y-up meshes
             stood up) to LIBERO's quaternion, which must be such a turn (mesh_yaw);
  fixtures   the drawers' slides negated (LIBERO's open negatively, WoodenCabinet
             default_open_ranges [-0.16, -0.14]; ours positively), the knob as it is (LIBERO's
             FlatStove turns on at q >= 0.5, as ours: predicates.KNOB_ON_Q), the microwave's
             door hinge negated (Microwave default_open_ranges [-2.094, -1.3]; ours opens
             positively, predicates.HINGE_OPEN_Q).

`qpos_table` validates every row on the host (mujoco, not MJX): no contact deeper than
PENETRATION_TOL, each free object moves less than SETTLE_TOL in SETTLE_STEPS physics steps with
the robot held (the zero action), and the task's goal is false before and after. A mapping that
cannot be made (an object one side lacks that the task does not park, a fixture or joint one
side lacks) is a ValueError naming the task and what is missing. docs/design.md §5; how
LIBERO's states differ from ours: docs/decisions.md.
"""
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from freqfm_jax.sim import (controller, goals, layouts, libero_source, objects, predicates, robot,
                            scenes, tasks, world)

SOURCES = ("registry", "libero")  # eval.init_states: the seeded layouts, or LIBERO's own
NUM_INIT_STATES = libero_source.NUM_INIT_STATES  # LIBERO's states per task
# LIBERO's object categories (mesh assets) -> our object kinds (scenes.FREE_OBJECTS); the basket
# and the groceries of LIBERO-Object carry LIBERO's names.
CATEGORY = {"akita_black_bowl": "bowl", "plate": "plate", "glazed_rim_porcelain_ramekin": "ramekin",
            "cookies": "cookie_box", "cream_cheese": "cream_cheese", "wine_bottle": "wine_bottle",
            "basket": "basket", **{k: k for k in objects.GROCERIES},
            "black_book": "black_book", **{k: k for k in objects.MUGS},
            "moka_pot": "moka_pot", "chefmate_8_frypan": "chefmate_8_frypan"}
# LIBERO's samplers build (x, y, z, w) quaternions that robosuite writes into MuJoCo's (w, x, y, z)
# qpos: a turn of pi/2 "about x" lands as a yaw of pi/2, one "about z" as a half turn about
# (0, 1, 1), and the groceries' x-then-z turn as a third of a turn about (1, 1, 1); the last two
# take a y-up HOPE mesh's y axis to world z (LIBERO's asset XMLs: docs/decisions.md).
_S = math.sqrt(0.5)
_CAN_UP, _Y_UP = (0.0, 0.0, _S, _S), (0.5, 0.5, 0.5, 0.5)
# (w, x, y, z), LIBERO's orientation of each category when it stands as our yaw 0 does: every one
# of the 50 states of every registered task holds exactly this (LIBERO's samplers' rotation
# ranges are single values: its objects never start turned); cans, bottles and cartons upright,
# boxes flat with their long side along x, as our primitives.
MESH_QUAT = {
    **{c: tuple(objects.yaw_quat(math.pi / 2)) for c in ("bowl", "plate", "ramekin", "cookie_box",
                                                         "basket", "bbq_sauce")},
    **{c: tuple(objects.yaw_quat(math.pi)) for c in ("cream_cheese", "wine_bottle", "butter",
                                                     "chocolate_pudding")},
    "alphabet_soup": _CAN_UP, "tomato_sauce": _CAN_UP,
    **{c: _Y_UP for c in ("salad_dressing", "ketchup", "milk", "orange_juice")},
    # LIBERO-10's study scene: the book's mesh is turned a quarter (objects.BOOK_HALF: its
    # thickness along our y)
    "black_book": tuple(objects.yaw_quat(math.pi / 2)),
    # LIBERO-10's mugs: z-up meshes turned by -pi/2, their handles then on our MUGS sides (every
    # state of the three mug scenes stands them so: tests/test_libero_states.py)
    **{c: tuple(objects.yaw_quat(-math.pi / 2)) for c in objects.MUGS},
    # LIBERO-10's moka pot (its handle toward -y, ours at yaw 0) and frying pan (handle toward +y)
    "moka_pot": tuple(objects.yaw_quat(math.pi)),
    "chefmate_8_frypan": tuple(objects.yaw_quat(math.pi / 2)),
}
# The articulated joints of LIBERO's fixtures, in its state's order, as ours: (joint name
# suffixes, sign from LIBERO's value to ours). The cabinet's are top, middle, bottom
# (tests/test_libero_source.py checks it on every file that opens one).
_DRAWERS = (tuple(f"_{lv}_level" for lv in scenes.DRAWERS), -1.0)
FIXTURE_JOINTS = {"wooden_cabinet": _DRAWERS, "white_cabinet": _DRAWERS,
                  "flat_stove": (("_knob",), 1.0), "wine_rack": ((), 1.0), "desk_caddy": ((), 1.0),
                  # LIBERO's Microwave door opens negatively over [-2.094, 0], ours positively
                  "microwave": (("_door",), -1.0)}
# m, the deepest contact a mapped row may start with: the home pose's open pad hovers just over
# the wine bottle's neck and a bottle off its centre starts a little into it, as in the
# registry's own states (docs/decisions.md); objects start clear of each other.
PENETRATION_TOL = 1.5e-3
SETTLE_STEPS = 50  # physics steps (0.5 s) of the settle check
# m, the most a free object may move in the settle check: the drop of PLACE_CLEARANCE and the
# contacts' give, nothing that tips or slides (docs/decisions.md gives the measured figures).
SETTLE_TOL = 5e-3
_TILT_TOL = 1e-6  # |x|, |y| of a pure yaw: LIBERO's quaternion over its MESH_QUAT


def check_source(init_states) -> str:
    """`init_states` if it is one of SOURCES; ValueError otherwise (before anything compiles)."""
    if init_states not in SOURCES:
        raise ValueError(f"init_states must be one of {SOURCES}, got {init_states!r}")
    return init_states


def check_episodes(init_states, episodes: int) -> None:
    """LIBERO ships NUM_INIT_STATES states per task: more episodes cannot start from them."""
    if check_source(init_states) == "libero" and not 1 <= int(episodes) <= NUM_INIT_STATES:
        raise ValueError(f"init_states 'libero' holds {NUM_INIT_STATES} initial states per task; "
                         f"episodes per task must be in [1, {NUM_INIT_STATES}], got {episodes}")


def mesh_yaw(quat, category):
    """[N] rad in [-pi, pi): the turns about world z that take `category`'s MESH_QUAT to LIBERO's
    quaternions `quat` [N, 4], or None if some is not such a turn (a tilted start)."""
    inverse = np.multiply(MESH_QUAT[category], (1, -1, -1, -1))
    w, x, y, z = np.moveaxis(controller.quat_mul(quat, inverse, xp=np), -1, 0)
    if max(np.abs(x).max(), np.abs(y).max()) > _TILT_TOL:
        return None
    return np.remainder(2 * np.arctan2(z, w) + math.pi, 2 * math.pi) - math.pi


def _placements(bddl):
    """object -> (predicate, target) of its :init placement."""
    return {p[1]: (p[0], p[2]) for p in bddl.init if p[0] in ("on", "in") and p[1] in bddl.objects}


def _qadr(model, joint):
    return int(model.jnt_qposadr[scenes._id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def libero_rows(task_id: int):
    """(the task's BddlTask, its [50, width] LIBERO states, their StateLayout)."""
    t = tasks.get(task_id)
    suite = libero_source.LIBERO_SUITE[t.suite]
    bddl = libero_source.load_task(suite, t.name)
    rows = libero_source.init_states(suite, t.name)
    return bddl, rows, libero_source.state_layout(bddl, rows.shape[1])


def map_rows(task_id: int) -> np.ndarray:
    """[50, nq] float64: LIBERO's states of `task_id` as our model's qpos (module doc), not yet
    validated (qpos_table validates)."""
    t = tasks.get(task_id)
    where = f"task {t.id} ({t.name})"
    bddl, rows, lay = libero_rows(t.id)
    model = world.build_model(t.scene)
    ours = {n: c for c, n in scenes.FREE_OBJECTS[t.scene]}
    layout = dict(t.layout)
    parked = {n for n, p in layout.items() if p == ("park",)}  # absent from LIBERO's task
    theirs = {n: CATEGORY.get(c) for n, c in bddl.objects.items()}
    for name in theirs.keys() - ours.keys():
        raise ValueError(f"{where}: LIBERO's object {name!r} ({bddl.objects[name]}) has no "
                         f"counterpart in scene {t.scene!r}")
    for name in theirs.keys() & parked:
        raise ValueError(f"{where}: LIBERO places {name!r}, which our task parks")
    for name in ours.keys() - theirs.keys() - parked:
        raise ValueError(f"{where}: our object {name!r} is not in LIBERO's states")
    for name, cat in theirs.items():
        if cat != ours[name]:
            raise ValueError(f"{where}: LIBERO's {name!r} is a {bddl.objects[name]!r}, ours a "
                             f"{ours[name]!r}")

    placements = _placements(bddl)
    ws_name, (wx, wy, _) = libero_source.workspace(bddl)
    compiled, row = layouts.LAYOUTS[t.scene], tasks.scene_rows(t.scene)[t.id]
    nominal = compiled["pos"][row]  # [n, 3]
    index = {n: j for j, (_, n) in enumerate(scenes.FREE_OBJECTS[t.scene])}
    xy = {}
    pending = list(theirs)
    while pending:  # stacked objects after their supports
        for name in list(pending):
            pred, target = placements.get(name, (None, None))
            mine = layout[name]
            libero_xy = rows[:, lay.objects[name]][:, :2]
            region = bddl.regions.get(target)
            if target in bddl.objects:
                if mine != ("on", target):
                    raise ValueError(f"{where}: LIBERO stacks {name!r} on {target!r}, our "
                                     f"layout places it {mine!r}")
                if target not in xy:
                    continue
                support = rows[:, lay.objects[target]][:, :2]
                xy[name] = xy[target] + (libero_xy - support)
            elif region is not None and region.ranges and region.target == ws_name:
                if mine[0] != "table":  # LIBERO-Object's floor is our table top
                    raise ValueError(f"{where}: LIBERO places {name!r} on the {ws_name} region "
                                     f"{target!r}, our layout {mine!r}")
                aim = np.add(region.centre, (wx, wy))
                xy[name] = np.asarray(scenes.world_xy(mine[1:3])) + (libero_xy - aim)
            elif region is not None and not region.ranges:
                if mine != ("fixture", target):
                    raise ValueError(f"{where}: LIBERO places {name!r} in the fixture region "
                                     f"{target!r}, our layout {mine!r}")
                aim = (libero_xy.max(axis=0) + libero_xy.min(axis=0)) / 2
                xy[name] = nominal[index[name], :2] + (libero_xy - aim)
            else:
                raise ValueError(f"{where}: LIBERO's :init places {name!r} by {pred!r} on "
                                 f"{target!r}, which this mapping does not read")
            pending.remove(name)

    qpos = np.tile(world.home_qpos(model), (rows.shape[0], 1))
    for name in ours:
        if name in parked:  # the registry's parked pose (it adds no noise there)
            xy[name] = nominal[index[name], :2]
            yaw = np.full(rows.shape[0], compiled["yaw"][row, index[name]])
        else:
            quat = rows[:, lay.objects[name]][:, 3:]
            yaw = mesh_yaw(quat, ours[name])
            if yaw is None:
                raise ValueError(f"{where}: LIBERO's {name!r} starts tilted (quaternion "
                                 f"{quat[0]}), not only turned about z from "
                                 f"{MESH_QUAT[ours[name]]}")
        adr = _qadr(model, f"{name}_free")
        qpos[:, adr:adr + 2] = xy[name]
        qpos[:, adr + 2] = nominal[index[name], 2]
        qpos[:, adr + 3:adr + 7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)],
                                            axis=-1)
    column = lay.fixture_joints.start
    for name, cat in bddl.fixtures.items():
        if name == ws_name:
            continue
        if cat not in FIXTURE_JOINTS:
            raise ValueError(f"{where}: LIBERO's fixture {name!r} ({cat}) has joints this "
                             "mapping does not know")
        suffixes, sign = FIXTURE_JOINTS[cat]
        for suffix in suffixes:
            if column >= lay.fixture_joints.stop:
                raise ValueError(f"{where}: LIBERO's states hold fewer fixture joints than "
                                 f"its fixtures have")
            j = scenes._id(model, mujoco.mjtObj.mjOBJ_JOINT, name + suffix)
            value = sign * rows[:, column]
            jlo, jhi = model.jnt_range[j]
            if np.any(value < jlo - 1e-6) or np.any(value > jhi + 1e-6):
                raise ValueError(f"{where}: joint {name + suffix!r} leaves its range "
                                 f"[{jlo:g}, {jhi:g}] (LIBERO's values {rows[:, column].min():g}"
                                 f" .. {rows[:, column].max():g}, sign {sign:g})")
            qpos[:, model.jnt_qposadr[j]] = np.clip(value, jlo, jhi)
            column += 1
    if column != lay.fixture_joints.stop:
        raise ValueError(f"{where}: LIBERO's states hold {lay.fixture_joints.stop - column} "
                         "fixture joints more than its fixtures have")
    return qpos


def check_rows(task_id: int, qpos) -> dict:
    """Validates initial states [N, nq] of `task_id` (module doc); returns the worst figures
    {"penetration" (m, deepest contact, > 0 = overlap), "settle" (m, largest free-object
    move), "goal_at_start"} or raises ValueError naming the row and what is wrong."""
    t = tasks.get(task_id)
    where = f"task {t.id} ({t.name})"
    model = world.build_model(t.scene)
    data = mujoco.MjData(model)
    table = goals.goal_table(model, t.scene)
    bodies = [scenes._id(model, mujoco.mjtObj.mjOBJ_BODY, n) for _, n in scenes.FREE_OBJECTS[
        t.scene]]
    ri = world.robot_indices(t.scene)
    worst = {"penetration": 0.0, "settle": 0.0, "goal_at_start": False}

    def goal_holds():
        return bool(_goal(table, _padded_state(data), t.id))

    for i, row in enumerate(np.asarray(qpos, np.float64)):
        hold(model, data, row, ri)
        depth = float(-data.contact.dist[:data.ncon].min()) if data.ncon else 0.0
        if depth > PENETRATION_TOL:
            k = int(np.argmin(data.contact.dist[:data.ncon]))
            g1, g2 = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
                      for g in data.contact.geom[k])
            raise ValueError(f"{where}: initial state {i} starts with {g1!r} {1000 * depth:.1f} "
                             f"mm into {g2!r} (tolerance {1000 * PENETRATION_TOL:g} mm)")
        if goal_holds():
            raise ValueError(f"{where}: the goal already holds in initial state {i}")
        moved = settle_moves(model, data, bodies)
        if moved.max() > SETTLE_TOL:
            name = scenes.FREE_OBJECTS[t.scene][int(np.argmax(moved))][1]
            raise ValueError(f"{where}: {name!r} moves {1000 * moved.max():.1f} mm in the "
                             f"{SETTLE_STEPS} settling steps of initial state {i} (tolerance "
                             f"{1000 * SETTLE_TOL:g} mm): it does not rest on its support")
        if goal_holds():
            raise ValueError(f"{where}: the goal holds after initial state {i} settles")
        worst["penetration"] = max(worst["penetration"], depth)
        worst["settle"] = max(worst["settle"], float(moved.max()))
    return worst


def hold(model, data, row, indices) -> None:
    """Resets the mujoco `data` to the state `row` [nq] at rest, its arm and fingers held there
    (the zero action: world.robot_indices `indices`), and runs a forward."""
    mujoco.mj_resetData(model, data)
    data.qpos[:] = row
    data.ctrl[:] = world.home_ctrl(model)
    data.ctrl[indices.arm_actuators] = row[indices.arm_qpos]
    data.ctrl[indices.finger_actuators] = row[indices.finger_qpos]
    mujoco.mj_forward(model, data)


def settle_moves(model, data, bodies, steps: int = SETTLE_STEPS) -> np.ndarray:
    """[len(bodies)] m each body moves in `steps` physics steps from `data` (advanced)."""
    start = data.xpos[bodies].copy()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return np.linalg.norm(data.xpos[bodies] - start, axis=1)


_CONTACT_ROWS = 256  # contacts a padded SimState holds: one compiled goal check for every row


@jax.jit
def _goal(table, state, task_id):
    return goals.success_from_state(table, state, task_id)


def _padded_state(data) -> predicates.SimState:
    """predicates.from_mujoco's SimState with the contacts padded to _CONTACT_ROWS."""
    n = data.ncon
    if n > _CONTACT_ROWS:
        raise ValueError(f"{n} contacts: more than the {_CONTACT_ROWS} the goal check holds")
    geom = np.full((_CONTACT_ROWS, 2), -1, np.int32)
    dist = np.ones((_CONTACT_ROWS,), np.float32)
    pos = np.zeros((_CONTACT_ROWS, 3), np.float32)
    geom[:n], dist[:n], pos[:n] = data.contact.geom[:n], data.contact.dist[:n], data.contact.pos[:n]
    return predicates.SimState(jnp.asarray(data.xpos), jnp.asarray(data.xmat).reshape(-1, 3, 3),
                               jnp.asarray(data.site_xpos),
                               jnp.asarray(data.site_xmat).reshape(-1, 3, 3),
                               jnp.asarray(data.qpos), jnp.asarray(geom), jnp.asarray(dist),
                               jnp.asarray(pos))


@functools.lru_cache(maxsize=None)
def _table(task_id: int) -> np.ndarray:
    qpos = map_rows(task_id)
    check_rows(task_id, qpos)
    qpos.flags.writeable = False
    return qpos


def qpos_table(task_id: int) -> np.ndarray:
    """[50, nq] float64 (read-only): LIBERO's initial states of registered task `task_id` as our
    model's qpos, mapped and validated (module doc); cached per task."""
    return _table(tasks.get(task_id).id)


def episode_qpos(task_ids, episodes: int) -> np.ndarray:
    """[len(task_ids) * episodes, nq] float32: each task's first `episodes` LIBERO states, task
    by task (the episode order of an evaluation); the tasks must share a scene."""
    check_episodes("libero", episodes)
    ids = [int(t) for t in task_ids]
    if len({tasks.get(t).scene for t in ids}) > 1:
        raise ValueError(f"tasks {ids} span scenes; one qpos table per scene")
    return np.concatenate([qpos_table(t)[:int(episodes)] for t in ids]).astype(np.float32)


def summary(task_id: int) -> dict:
    """Per object of `task_id` in LIBERO's file, LIBERO's states against ours (docs/decisions.md):
    {name: {"mean_xy" (LIBERO's, world), "nominal_xy" (our layout's), "residual" (m, |mean -
    nominal|), "spread_xy" (m, max - min over the 50 rows), "yaw_spread" (rad, of mesh_yaw)}}, plus
    "arm_spread" (rad, the largest |joint - HOME_QPOS|) and "tcp_shift" (m, the largest TCP move
    from home's, our kinematics)."""
    t = tasks.get(task_id)
    bddl, rows, lay = libero_rows(t.id)
    nominal = layouts.LAYOUTS[t.scene]["pos"][tasks.scene_rows(t.scene)[t.id]]
    out = {}
    for j, (kind, name) in enumerate(scenes.FREE_OBJECTS[t.scene]):
        if name not in bddl.objects:
            continue
        xy = rows[:, lay.objects[name]][:, :2]
        yaw = mesh_yaw(rows[:, lay.objects[name]][:, 3:], kind)
        out[name] = {"mean_xy": xy.mean(axis=0).tolist(), "nominal_xy": nominal[j, :2].tolist(),
                     "residual": float(np.linalg.norm(xy.mean(axis=0) - nominal[j, :2])),
                     "spread_xy": (xy.max(axis=0) - xy.min(axis=0)).tolist(),
                     "yaw_spread": float("nan") if yaw is None else float(np.ptp(yaw))}
    arm = rows[:, lay.arm]
    home = np.asarray(controller.forward_kinematics(jnp.asarray(robot.HOME_QPOS))[0])
    tcp = np.stack([np.asarray(controller.forward_kinematics(jnp.asarray(q))[0]) for q in arm])
    out["arm_spread"] = float(np.abs(arm - robot.HOME_QPOS).max())
    out["tcp_shift"] = float(np.linalg.norm(tcp - home, axis=1).max())
    return out
