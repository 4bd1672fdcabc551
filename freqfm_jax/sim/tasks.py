"""The task registry: LIBERO-Spatial and LIBERO-Goal, as data.

A task is a frozen `Task`: LIBERO's bddl name and exact instruction, its scene, max steps, goal
(a tuple of predicate specs, AND-ed) and initial layout (a placement per free object + initial
joint values). Adding a task (or a suite on an existing scene) means adding a `Task` to TASKS; no
code path changes. Everything a jitted rollout needs is compiled from TASKS into arrays:

  goal_table(model, scene)          -> Goals (pytree of index arrays; host-side, cache it)
  success(goals, data, task_id) -> bool (jitted; one function for every task of a scene)
  initial_qpos(model, task_id, rng)  -> [nq] (jittable in task_id and rng)

Goal specs (LIBERO's names): ("on", obj, obj_or_region), ("in", obj, region), ("open", region),
("close", region), ("turn_on", stove), ("turn_off", stove).

Placements: ("table", x, y) a table point (offset from TABLE_CENTER); ("on", obj) stacked on another
free object (inherits its noise); ("fixture", region) on the cabinet top / the stove's cook region
/ inside a drawer region (the drawer's initial opening is taken from the task's joint_init).

Seeds: DEMO_SEEDS, VALIDATION_SEEDS, TEST_SEEDS are disjoint ranges; task k of the registry owns
the block [start + k * SEEDS_PER_TASK, start + (k + 1) * SEEDS_PER_TASK) of each split, so no two
(task, split) pairs share a seed. The 50 evaluation initial states of a task are
`eval_seeds(task_id, "test")` fed through `initial_qpos(model, task_id, jax.random.key(seed))`.
"""
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from freqfm_jax.sim import objects, physics, predicates, scenes
from freqfm_jax.sim.robot import ARM_JOINTS, FINGER_JOINTS, GRIPPER_OPEN, HOME_QPOS

SUITES = ("spatial", "goal")
SUITE_SCENE = {"spatial": "kitchen_table", "goal": "kitchen_goal"}
MAX_STEPS = {"spatial": 220, "goal": 300}  # LIBERO's (openpi's LIBERO example)
MAX_GOAL_TERMS = 2
SPLITS = ("validation", "test")  # the evaluation initial states; demonstrations use "demo"
DEMO_SEEDS = range(0, 10_000)
VALIDATION_SEEDS = range(10_000, 20_000)
TEST_SEEDS = range(20_000, 30_000)
SEED_RANGES = {"demo": DEMO_SEEDS, "validation": VALIDATION_SEEDS, "test": TEST_SEEDS}
SEEDS_PER_TASK = 250  # 40 tasks (all four LIBERO suites) x 250 = one split's 10_000 seeds
NUM_EVAL_STATES = 50
PLACE_CLEARANCE = 0.002  # m, objects start this far above their support
NOISE = 0.01  # m, uniform +-NOISE in x and y (LIBERO's placement regions are 2 cm boxes)
YAW_NOISE = 0.0  # rad (square bowls: keep the grasp-relevant orientation fixed)


@dataclasses.dataclass(frozen=True)
class Task:
    id: int
    suite: str
    name: str  # LIBERO's bddl file stem
    instruction: str
    scene: str
    max_steps: int
    goal: tuple  # predicate specs, AND-ed (<= MAX_GOAL_TERMS)
    layout: tuple  # ((object, placement), ...) for every free object of the scene
    joint_init: tuple = ()  # ((joint name, value), ...); others start at 0
    noise: float = NOISE  # m, xy half-width of the uniform placement noise
    yaw_noise: float = YAW_NOISE


# --- LIBERO-Spatial ---------------------------------------------------------------------------
# LIBERO's bddl table regions (centres), nudged apart where our primitive objects would overlap
# (LIBERO: next_to_plate (0.01, 0.31), next_to_box (0.13, -0.07), between (-0.05, 0.20),
# ramekin (-0.20, 0.20), next_to_ramekin (-0.18, 0.32), table_center (-0.075, 0)).
SPATIAL_POINTS = {
    "plate_region": (0.06, 0.20),
    "next_to_plate_region": (0.0, 0.34),
    "box_region": (0.07, 0.03),
    "next_to_box_region": (0.14, -0.09),
    "between_plate_ramekin_region": (-0.08, 0.20),
    "ramekin_region": (-0.21, 0.20),
    "next_to_ramekin_region": (-0.20, 0.31),
    "table_center": (-0.09, 0.0),
}
_TOP_DRAWER_OPEN = 0.15  # LIBERO: Open(top_region) samples the open range [0.14, 0.16]


def _t(region):
    return ("table",) + SPATIAL_POINTS[region]


_CAB_TOP = ("fixture", "wooden_cabinet_1_top_side")
_STOVE = ("fixture", "flat_stove_1_cook_region")
_SPATIAL = (
    ("between_the_plate_and_the_ramekin", _t("between_plate_ramekin_region"),
     _t("next_to_ramekin_region")),
    ("next_to_the_ramekin", _t("next_to_ramekin_region"), _t("next_to_box_region")),
    ("from_table_center", _t("table_center"), _t("next_to_plate_region")),
    ("on_the_cookie_box", ("on", "cookies_1"), _CAB_TOP),
    ("in_the_top_drawer_of_the_wooden_cabinet", ("fixture", "wooden_cabinet_1_top_region"),
     _CAB_TOP),
    ("on_the_ramekin", ("on", "glazed_rim_porcelain_ramekin_1"), ("on", "cookies_1")),
    ("next_to_the_cookie_box", _t("next_to_box_region"), _STOVE),
    ("on_the_stove", _STOVE, _CAB_TOP),
    ("next_to_the_plate", _t("next_to_plate_region"), _t("next_to_ramekin_region")),
    ("on_the_wooden_cabinet", _CAB_TOP, _STOVE),
)

# --- LIBERO-Goal: one shared initial layout (LIBERO's bddl regions) --------------------------
_GOAL_LAYOUT = (
    ("akita_black_bowl_1", ("table", -0.09, 0.0)),
    ("plate_1", ("table", 0.05, -0.02)),
    ("cream_cheese_1", ("table", -0.05, 0.13)),
    ("wine_bottle_1", ("table", -0.20, -0.05)),
)
_GOAL = (
    ("open_the_middle_drawer_of_the_cabinet", (("open", "wooden_cabinet_1_middle_region"),)),
    ("put_the_bowl_on_the_stove", (("on", "akita_black_bowl_1", "flat_stove_1_cook_region"),)),
    ("put_the_wine_bottle_on_top_of_the_cabinet",
     (("on", "wine_bottle_1", "wooden_cabinet_1_top_side"),)),
    ("open_the_top_drawer_and_put_the_bowl_inside",
     (("in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"),)),
    ("put_the_bowl_on_top_of_the_cabinet",
     (("on", "akita_black_bowl_1", "wooden_cabinet_1_top_side"),)),
    ("push_the_plate_to_the_front_of_the_stove",
     (("on", "plate_1", "main_table_stove_front_region"),)),
    # LIBERO's goal for this instruction is (On cream_cheese_1 akita_black_bowl_1).
    ("put_the_cream_cheese_in_the_bowl", (("on", "cream_cheese_1", "akita_black_bowl_1"),)),
    ("turn_on_the_stove", (("turn_on", "flat_stove_1"),)),
    ("put_the_bowl_on_the_plate", (("on", "akita_black_bowl_1", "plate_1"),)),
    ("put_the_wine_bottle_on_the_rack", (("on", "wine_bottle_1", "wine_rack_1_top_region"),)),
)


def _build_tasks():
    tasks = []
    for what, bowl1, bowl2 in _SPATIAL:
        name = f"pick_up_the_black_bowl_{what}_and_place_it_on_the_plate"
        layout = (("akita_black_bowl_1", bowl1), ("akita_black_bowl_2", bowl2),
                  ("plate_1", _t("plate_region")),
                  ("glazed_rim_porcelain_ramekin_1", _t("ramekin_region")),
                  ("cookies_1", _t("box_region")))
        joint_init = ((("wooden_cabinet_1_top_level", _TOP_DRAWER_OPEN),)
                      if "drawer" in what else ())
        tasks.append(Task(len(tasks), "spatial", name, name.replace("_", " "), "kitchen_table",
                          MAX_STEPS["spatial"], (("on", "akita_black_bowl_1", "plate_1"),),
                          layout, joint_init))
    for name, goal in _GOAL:
        tasks.append(Task(len(tasks), "goal", name, name.replace("_", " "), "kitchen_goal",
                          MAX_STEPS["goal"], goal, _GOAL_LAYOUT))
    return tuple(tasks)


TASKS = _build_tasks()


def get(task_id: int) -> Task:
    if not 0 <= int(task_id) < len(TASKS):
        raise ValueError(f"task_id must be in [0, {len(TASKS)}), got {task_id}")
    return TASKS[int(task_id)]


def instruction(task_id: int) -> str:
    return get(task_id).instruction


def tasks_of_suite(suite: str) -> tuple:
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; known suites: {SUITES}")
    return tuple(t for t in TASKS if t.suite == suite)


def tasks_of_scene(scene: str) -> tuple:
    scenes._check_scene(scene)
    return tuple(t for t in TASKS if t.scene == scene)


def select_tasks(suites=None, tasks=None) -> list:
    """Task ids from suite names and/or task ids or bddl names (None: all built suites)."""
    if tasks:
        by_name = {t.name: t.id for t in TASKS}
        out = []
        for t in tasks:
            if isinstance(t, str) and not t.strip().lstrip("-").isdigit():
                if t not in by_name:
                    raise ValueError(f"unknown task {t!r}; give a task id in [0, "
                                     f"{len(TASKS)}) or a bddl name")
                out.append(by_name[t])
            else:
                out.append(get(int(t)).id)
        if suites:
            for s in suites:
                tasks_of_suite(s)
            out = [t for t in out if get(t).suite in suites]
        return out
    suites = SUITES if not suites else tuple(suites)
    return [t.id for s in suites for t in tasks_of_suite(s)]


def check_selection(task_ids, episodes: int, split: str) -> list:
    """Validates an evaluation's selection before anything compiles; returns the ids as ints."""
    if split not in ("validation", "test"):
        raise ValueError(f"split must be 'validation' or 'test', got {split!r}")
    if not isinstance(episodes, (int, np.integer)) or not 1 <= episodes <= SEEDS_PER_TASK:
        raise ValueError(f"episodes per task must be an integer in [1, "
                         f"{SEEDS_PER_TASK}], got {episodes!r}")
    ids = [int(t) for t in task_ids]
    if not ids:
        raise ValueError("no tasks selected")
    for t in ids:
        get(t)  # raises naming the bad id
    if len(set(ids)) != len(ids):
        raise ValueError(f"task ids repeat: {ids}")
    return ids


def seeds(task_id: int, split: str, n: int) -> np.ndarray:
    """[n] int seeds of `task_id` in `split` (disjoint across tasks and splits)."""
    if split not in SEED_RANGES:
        raise ValueError(f"split must be one of {tuple(SEED_RANGES)}, got {split!r}")
    if not 0 < n <= SEEDS_PER_TASK:
        raise ValueError(f"n must be in [1, {SEEDS_PER_TASK}], got {n}")
    start = SEED_RANGES[split].start + get(task_id).id * SEEDS_PER_TASK
    return np.arange(start, start + n)


def eval_seeds(task_id: int, split: str = "test", n: int = NUM_EVAL_STATES) -> np.ndarray:
    """[n] the fixed evaluation seeds of a task (validation or test split)."""
    if split not in SPLITS:
        raise ValueError(f"evaluation seeds come from one of {SPLITS}, not {split!r}")
    return seeds(task_id, split, n)


# --- Layout compilation -----------------------------------------------------------------------
def _drawer_level(region):
    for level in scenes.DRAWERS:
        if region == f"{scenes.CABINET}_{level}_region":
            return level
    return None


def _fixture_pose(scene, name):
    for cat, fname, off, yaw in scenes.FIXTURES[scene]:
        if fname == name:
            x, y = scenes.world_xy(off)
            return np.array([x, y, physics.TABLE_HEIGHT]), yaw
    raise ValueError(f"scene {scene!r} has no fixture {name!r}")


def _place(scene, task, placement, resolved):
    """World (x, y, z) of a placement, and the support object's name (stacks) or None."""
    top = physics.TABLE_HEIGHT
    kind = placement[0]
    if kind == "table":
        x, y = scenes.world_xy(placement[1:3])
        return np.array([x, y, top]), None
    if kind == "on":
        sup = placement[1]
        cat = dict((n, c) for c, n in scenes.FREE_OBJECTS[scene])[sup]
        p = resolved[sup][0].copy()
        p[2] += objects.FOOTPRINT[cat][1]
        return p, sup
    if kind == "fixture":
        region = placement[1]
        if region == f"{scenes.CABINET}_top_side":
            p, _ = _fixture_pose(scene, scenes.CABINET)
            return p + [0, 0, objects.CABINET_HEIGHT], None
        if region == f"{scenes.STOVE}_cook_region":
            p, yaw = _fixture_pose(scene, scenes.STOVE)
            c, s = np.cos(yaw), np.sin(yaw)
            bx = objects.BURNER_OFFSET_X
            return p + [c * bx, s * bx, 2 * objects.BURNER_HALF[2]], None
        level = _drawer_level(region)
        if level is not None:
            p, yaw = _fixture_pose(scene, scenes.CABINET)
            q = dict(task.joint_init).get(f"{scenes.CABINET}_{level}_level", 0.0)
            z = objects.DRAWER_LEVELS[level] + 2 * objects.DRAWER_FLOOR_HALF_Z
            return p + [-np.cos(yaw) * q, -np.sin(yaw) * q, z], None
    raise ValueError(f"task {task.name!r}: unknown placement {placement!r}")


def articulated_joints(scene: str) -> tuple:
    """Names of the scene's drawer and knob joints, in the order of the joint_init arrays."""
    return tuple(f"{scenes.CABINET}_{lv}_level" for lv in scenes.DRAWERS) + (
        f"{scenes.STOVE}_knob",)


def _compile_layouts(scene):
    """numpy arrays over the scene's tasks: pos [T, n, 3], yaw [T, n], noise [T, n],
    yaw_noise [T, n], support [T, n] (-1 or object index), joints [T, J]."""
    names = [n for _, n in scenes.FREE_OBJECTS[scene]]
    joints = articulated_joints(scene)
    ts = tasks_of_scene(scene)
    pos = np.zeros((len(ts), len(names), 3))
    support = -np.ones((len(ts), len(names)), np.int32)
    noise = np.zeros((len(ts), len(names)))
    yaw_noise = np.zeros((len(ts), len(names)))
    jvals = np.zeros((len(ts), len(joints)))
    for i, t in enumerate(ts):
        layout = dict(t.layout)
        if set(layout) != set(names):
            raise ValueError(f"task {t.name!r}: layout must place exactly {names}")
        for jn, v in t.joint_init:
            if jn not in joints:
                raise ValueError(f"task {t.name!r}: unknown joint {jn!r}")
            jvals[i, joints.index(jn)] = v
        resolved = {}
        pending = list(names)
        while pending:  # stacked objects after their supports
            for n in list(pending):
                pl = layout[n]
                if pl[0] == "on" and pl[1] not in resolved:
                    continue
                resolved[n] = _place(scene, t, pl, resolved)
                pending.remove(n)
        for j, n in enumerate(names):
            p, sup = resolved[n]
            pos[i, j] = p + [0, 0, PLACE_CLEARANCE]
            support[i, j] = -1 if sup is None else names.index(sup)
            # a stacked object adds only a small offset to its support's noise
            noise[i, j] = t.noise * (0.5 if sup is not None else 1.0)
            yaw_noise[i, j] = t.yaw_noise
    return dict(pos=pos, yaw=np.zeros_like(noise), noise=noise, yaw_noise=yaw_noise,
                support=support, joints=jvals)


LAYOUTS = {s: _compile_layouts(s) for s in scenes.SCENES}


def scene_of_model(model: mujoco.MjModel) -> str:
    for s in scenes.SCENES:
        if all(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) >= 0
               for _, n in scenes.FREE_OBJECTS[s]):
            return s
    raise ValueError("the model holds none of the known scenes' objects")


def _local_index(scene, task_id):
    """Row of a (global) task id inside its scene's arrays; concrete ids are validated."""
    ids = np.array([t.id for t in tasks_of_scene(scene)])
    if isinstance(task_id, (int, np.integer)):
        if int(task_id) not in ids:
            raise ValueError(f"task {task_id} is not a task of scene {scene!r} "
                             f"(ids {ids.tolist()})")
    lut = np.zeros(len(TASKS), np.int32)
    lut[ids] = np.arange(len(ids))
    return jnp.asarray(lut)[jnp.clip(task_id, 0, len(TASKS) - 1)]


_QPOS_CACHE = {}


def _qpos_index(model, scene):
    key = (id(model), scene)
    hit = _QPOS_CACHE.get(key)
    if hit is not None and hit[0] is model:
        return hit[1]
    jid = lambda n: scenes._id(model, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
    free = np.array([model.jnt_qposadr[jid(f"{n}_free")] for _, n in scenes.FREE_OBJECTS[scene]])
    art = np.array([model.jnt_qposadr[jid(n)] for n in articulated_joints(scene)])
    base = np.array(model.qpos0, np.float64)
    for n, v in zip(ARM_JOINTS + FINGER_JOINTS, list(HOME_QPOS) + list(GRIPPER_OPEN)):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
        if i >= 0:
            base[model.jnt_qposadr[i]] = v
    out = (free, art, base)
    _QPOS_CACHE[key] = (model, out)
    return out


def initial_qpos(model: mujoco.MjModel, task_id, rng, scene: str | None = None):
    """[nq] initial qpos of `task_id` (a task of the model's scene) for key `rng`.

    Free objects: the task's nominal placement + uniform xy noise (+-noise; stacked objects move
    with their support); drawers / knob: the task's joint_init; the robot: HOME_QPOS and an open
    gripper (freqfm_jax.sim.robot), everything else model.qpos0. Jittable in task_id and rng.
    """
    scene = scene or scene_of_model(model)
    free, art, base = _qpos_index(model, scene)
    lay = {k: jnp.asarray(v) for k, v in LAYOUTS[scene].items()}
    i = _local_index(scene, task_id)
    n = free.shape[0]
    k_xy, k_yaw = jax.random.split(rng)
    u = jax.random.uniform(k_xy, (n, 2), minval=-1.0, maxval=1.0) * lay["noise"][i][:, None]
    sup = lay["support"][i]
    u = u + jnp.where(sup[:, None] >= 0, u[jnp.maximum(sup, 0)], 0.0)
    pos = lay["pos"][i].at[:, :2].add(u)
    yaw = lay["yaw"][i] + lay["yaw_noise"][i] * jax.random.uniform(k_yaw, (n,), minval=-1.0,
                                                                    maxval=1.0)
    quat = jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw),
                      jnp.sin(yaw / 2)], axis=-1)
    qpos = jnp.asarray(base)
    addr = free[:, None] + np.arange(7)[None]
    qpos = qpos.at[addr].set(jnp.concatenate([pos, quat], axis=-1).astype(qpos.dtype))
    return qpos.at[art].set(lay["joints"][i].astype(qpos.dtype))


def eval_initial_qpos(model: mujoco.MjModel, task_id: int, split: str = "test",
                      n: int = NUM_EVAL_STATES):
    """[n, nq] the fixed evaluation initial states of a task."""
    keys = jax.vmap(jax.random.key)(jnp.asarray(eval_seeds(task_id, split, n)))
    return jax.vmap(lambda k: initial_qpos(model, task_id, k))(keys)


# --- Goal compilation -------------------------------------------------------------------------
class Goals(NamedTuple):
    """Compiled goals of one scene (rows = the scene's tasks, columns = goal terms).

    kind/a/b/site/parent/qadr [T, MAX_GOAL_TERMS] int32, threshold [T, K] float32,
    site_size [T, K, 3], mask [T, K] bool, geom_body [ngeom] int32, task_row [len(TASKS)] int32.
    """
    kind: jnp.ndarray
    a: jnp.ndarray
    b: jnp.ndarray
    site: jnp.ndarray
    site_size: jnp.ndarray
    parent: jnp.ndarray
    qadr: jnp.ndarray
    threshold: jnp.ndarray
    mask: jnp.ndarray
    geom_body: jnp.ndarray
    task_row: jnp.ndarray


_THRESHOLD = {"open": predicates.DRAWER_OPEN_Q, "close": predicates.DRAWER_CLOSE_Q,
              "turn_on": predicates.KNOB_ON_Q, "turn_off": predicates.KNOB_OFF_Q}


def compile_term(model, scene, spec):
    """One goal spec -> (kind, a, b, site, site_size [3], parent, qadr, threshold)."""
    bid = lambda n: scenes._id(model, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    sid = lambda n: scenes._id(model, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
    regs = scenes.regions(scene)
    free = {n for _, n in scenes.FREE_OBJECTS[scene]}
    zero3 = np.zeros(3)
    word = spec[0]
    if word == "on" and spec[2] in free:
        return (predicates.KIND_INDEX["on_object"], bid(spec[1]), bid(spec[2]), 0, zero3, -1, -1,
                0.0)
    if word in ("on", "in"):
        if spec[2] not in regs:
            raise ValueError(f"goal {spec}: {spec[2]!r} is neither an object nor a region of "
                             f"scene {scene!r}")
        r = regs[spec[2]]
        s = sid(r.site)
        parent = bid(r.parent) if (r.parent and word == "on") else -1
        kind = "on_region" if word == "on" else "in_region"
        return (predicates.KIND_INDEX[kind], bid(spec[1]), 0, s, np.array(model.site_size[s]),
                parent, -1, 0.0)
    if word in ("open", "close"):
        r = regs.get(spec[1])
        if r is None or r.joint is None:
            raise ValueError(f"goal {spec}: {spec[1]!r} is not a drawer region of {scene!r}")
        j = scenes._id(model, mujoco.mjtObj.mjOBJ_JOINT, r.joint)
        return (predicates.KIND_INDEX[word], 0, 0, 0, zero3, -1, int(model.jnt_qposadr[j]),
                _THRESHOLD[word])
    if word in ("turn_on", "turn_off"):
        if spec[1] != scenes.STOVE:
            raise ValueError(f"goal {spec}: only {scenes.STOVE!r} can be turned on/off")
        j = scenes._id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{scenes.STOVE}_knob")
        return (predicates.KIND_INDEX[word], 0, 0, 0, zero3, -1, int(model.jnt_qposadr[j]),
                _THRESHOLD[word])
    raise ValueError(f"unknown goal predicate {spec!r}; known: on, in, open, close, turn_on, "
                     "turn_off")


def goal_table(model: mujoco.MjModel, scene: str | None = None) -> Goals:
    """Compile the goals of every task of the model's scene into index arrays (host side)."""
    scene = scene or scene_of_model(model)
    ts = tasks_of_scene(scene)
    K = MAX_GOAL_TERMS
    cols = [np.zeros((len(ts), K), np.int32) for _ in range(6)]
    size = np.zeros((len(ts), K, 3), np.float32)
    thr = np.zeros((len(ts), K), np.float32)
    mask = np.zeros((len(ts), K), bool)
    for i, t in enumerate(ts):
        if not 1 <= len(t.goal) <= K:
            raise ValueError(f"task {t.name!r}: needs 1..{K} goal terms, has {len(t.goal)}")
        for k, spec in enumerate(t.goal):
            kind, a, b, s, ss, parent, qadr, th = compile_term(model, scene, spec)
            for c, v in zip(cols, (kind, a, b, s, parent, qadr)):
                c[i, k] = v
            size[i, k], thr[i, k], mask[i, k] = ss, th, True
    row = np.zeros(len(TASKS), np.int32)
    row[[t.id for t in ts]] = np.arange(len(ts))
    kind, a, b, s, parent, qadr = (jnp.asarray(c) for c in cols)
    return Goals(kind, a, b, s, jnp.asarray(size), parent, qadr, jnp.asarray(thr),
                 jnp.asarray(mask), jnp.asarray(np.array(model.geom_bodyid, np.int32)),
                 jnp.asarray(row))


def success_from_state(goals: Goals, state: predicates.SimState, task_id):
    """bool: every goal term of `task_id` holds in `state` (no branching on task_id)."""
    i = goals.task_row[task_id]

    def term(k):
        return predicates.evaluate(state, goals.geom_body, goals.kind[i, k], goals.a[i, k],
                                   goals.b[i, k], goals.site[i, k], goals.site_size[i, k],
                                   goals.parent[i, k], goals.qadr[i, k], goals.threshold[i, k])

    vals = jnp.stack([term(k) for k in range(MAX_GOAL_TERMS)])
    return jnp.all(jnp.where(goals.mask[i], vals, True))


@jax.jit
def success(goals: Goals, data, task_id):
    """bool: task `task_id` is solved in the mjx.Data `data` (vmap over data / task_id)."""
    return success_from_state(goals, predicates.from_mjx(data), task_id)
