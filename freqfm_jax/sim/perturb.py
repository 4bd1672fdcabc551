"""Robustness perturbations (LIBERO-Plus's families, arXiv 2510.13626), as data.

Nine families, levels 1..LEVELS (level 0 is the unperturbed evaluation). STATE_FAMILIES apply
to every policy:
  "robot_init"   the arm's initial joints moved along a random unit direction of joint space by
                 an L2 norm of ROBOT_INIT_NORM[level] rad (LIBERO-Plus's scheme);
  "layout"       the task's target object (the first object its goal names) moved on the table
                 by LAYOUT_SHIFT[level] m in a random direction; tasks whose target does not start
                 on the table (stacked, on a fixture, no free object) are not perturbed by it
                 (`layout_target` None);
  "distractors"  min(level, parked) of the objects the task parks (`parked_objects`: LIBERO-
                 Object's four, LIBERO-10's basket and living-room table tasks' one to six) put on
                 free spots of the table, upright at a random yaw, out of the task's goal regions
                 and its contacts' broad phase; the episode's object presence shows them
                 (`episode_presence`, env.reset_to's `present`), so the observation's rows and the
                 cameras hold them. Level L holds level L-1's distractors and one more. Tasks that
                 park nothing are not perturbed by it. With LIBERO-Plus's target displacement
                 ("layout") it makes LIBERO-Plus's "Layout" family;
  "state_noise"  Gaussian noise on the pose rows of the object-state observation the agent
                 reads, fresh every step: positions with std NOISE_POS_STD[level] m, orientations
                 turned by a rotation vector of std NOISE_ROT_STD[level] rad per axis. The
                 physics never sees it;
  "language"     every task's instruction reworded with the same meaning (sim/language.py's
                 rules: verb, then object and place synonyms, clauses, irrelevant context,
                 paraphrase), `instructions(level)`; the agent's token table is a traced
                 param, so every level runs the same program.
IMAGE_FAMILIES change only what a pixel policy's cameras see (sim/cameras.View; a state policy
sees no image, so they leave it out, `needs_pixels`):
  "camera"       the agentview camera moved about the point its axis meets the table: azimuth
                 +-CAMERA_AZIMUTH[level] deg, elevation +-CAMERA_ELEVATION[level] deg, distance
                 x (1 + CAMERA_DISTANCE[level]), then its look direction turned CAMERA_LOOK[level]
                 deg (random signs and direction); the wrist camera is untouched;
  "light"        every light's direction turned LIGHT_TURN[level] deg about a random axis (the
                 renderer's shadows follow), every source's intensity (lights, headlight,
                 ambient) x or / LIGHT_GAIN[level], the lights tinted by a random RGB direction of
                 norm LIGHT_TINT[level], shadows faded by LIGHT_SHADOW_FADE[level] (render.py
                 has no specular term to vary);
  "background"   the table's, the floor's (both checker colours) and the background's colours
                 moved by BACKGROUND_SHIFT[level] (RGB L2, in [0, 1]) in random directions
                 (render.py has colours, no textures);
  "sensor_noise" the agentview image corrupted per step by one of corruptions.KINDS (motion,
                 Gaussian, zoom or glass blur, fog), the kind drawn per episode from its seed
                 alone (so levels differ only in severity), at corruptions' severity `level`.

robot_init, layout and distractors change an episode's initial qpos, fixed per (task seed,
family, level) and drawn on the host (`perturbed_qpos`); the rollout resets to it as a traced
array (distractors: with the episode's presence, traced too), so a level change runs the same
compiled programs. A draw is kept only if it is valid (`robot_init_problem`, `layout_problem`;
`distractor_problem` and `settle_problem`); else layout turns its direction in 5 degree steps,
and the instance's generator draws again (at most MAX_DRAWS times; a distractor's spot
DISTRACTOR_SPOTS times): the same seed always gives the same instance.
state_noise is a traced function of the agent's step key (`noisy_object_state`). The image
families' instances are drawn on the host too (`image_views`, from instance_rng) and reach the
rendering as traced arrays (evaluation/agents.view_agent). Distractors are only the bodies a
scene already holds (a task's parked objects): adding bodies would recompile the scene, so the
scenes that park nothing have none. They meet the other objects only through the scene's contact
pairs (scenes.pairs, robot_pairs: the fingers touch it, a carried grocery item passes through).
"""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from freqfm_jax import embodiment
from freqfm_jax.sim import cameras as cameras_lib
from freqfm_jax.sim import controller, corruptions, language, layouts, libero_states, objects
from freqfm_jax.sim import physics, render, robot, scenes, world
from freqfm_jax.sim import tasks as tasks_lib

STATE_FAMILIES = ("robot_init", "layout", "distractors", "state_noise", "language")  # every policy
IMAGE_FAMILIES = ("camera", "light", "background", "sensor_noise")  # pixel policies only
FAMILIES = STATE_FAMILIES + IMAGE_FAMILIES
# perturb the initial state (state_noise perturbs the observation)
QPOS_FAMILIES = ("robot_init", "layout", "distractors")
PRESENCE_FAMILIES = ("distractors",)  # episodes that show objects their task parks
# Each family's index in its instances' generators (instance_rng): the order the families were
# built in, so that a family added later leaves every other family's instances as they were.
RNG_ORDER = ("robot_init", "layout", "state_noise", "language", "camera", "light", "background",
             "sensor_noise", "distractors")
LEVELS = 5
# Magnitudes per level 1..5 (docs/decisions.md, "Robustness perturbations").
ROBOT_INIT_NORM = (0.1, 0.2, 0.3, 0.4, 0.5)  # rad, L2 over the 7 arm joints (LIBERO-Plus)
LAYOUT_SHIFT = (0.02, 0.04, 0.06, 0.08, 0.10)  # m; the training placement noise is +-1 cm
NOISE_POS_STD = (0.0025, 0.005, 0.01, 0.02, 0.04)  # m
NOISE_ROT_STD = (0.025, 0.05, 0.1, 0.2, 0.4)  # rad per axis of the rotation vector
CAMERA_AZIMUTH = (16.0, 32.0, 48.0, 64.0, 80.0)  # deg about the vertical through the look point
CAMERA_ELEVATION = (3.0, 6.0, 9.0, 12.0, 15.0)  # deg
CAMERA_DISTANCE = (0.2, 0.4, 0.6, 0.8, 1.0)  # the distance to the look point x (1 + this)
CAMERA_LOOK = (1.0, 2.0, 3.0, 4.0, 5.0)  # deg, the optical axis turned off the look point
LIGHT_TURN = (10.0, 20.0, 30.0, 45.0, 60.0)  # deg
LIGHT_GAIN = (1.2, 1.4, 1.6, 1.8, 2.0)  # intensity x or / this
LIGHT_TINT = (0.06, 0.12, 0.18, 0.24, 0.3)  # RGB L2 of the lights' relative colour change
LIGHT_SHADOW_FADE = (0.1, 0.2, 0.3, 0.4, 0.5)  # a shadow keeps 1 - this of the blocked light out
BACKGROUND_SHIFT = (0.1, 0.2, 0.3, 0.4, 0.5)  # RGB L2 (colours in [0, 1]); <= 0.5 stays inside
CAMERA_ELEVATION_RANGE = (5.0, 85.0)  # deg, a moved camera stays above the table, not overhead
IMAGE_NOISE_STREAM = 0x1A6E  # folded into the agent's step key: the sensor noise's own stream

MAX_DRAWS = 64
CLEARANCE = 0.005  # m, least distance of a moved robot or target geom to other solid geoms
JOINT_MARGIN = 0.02  # rad, kept from each arm joint's limit
TABLE_MARGIN = 0.05  # m, a moved target's centre stays this far inside the table top's edge
REACH = 0.85  # m, the most a moved target's centre may be from the arm's base, horizontally
LAYOUT_TURNS = 72  # directions a layout draw tries: its random one, then turned by 5 degree steps
NOISE_STREAM = 0x5E45  # folded into the agent's step key: the noise is its own stream
DISTRACTOR_SPOTS = 256  # random spots a distractor tries before its instance fails
PARKED_TOL = 1e-3  # m, a parked object further than this from its parking spot is on the table


def check_spec(spec: str) -> list:
    """"FAMILY[:LEVEL]" (FAMILY one of FAMILIES or "all"; LEVEL 1..LEVELS, default all) ->
    [(family, level), ...]; ValueError naming what is wrong otherwise."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"perturbation must be FAMILY[:LEVEL], got {spec!r}")
    family, _, level = spec.strip().partition(":")
    if family != "all" and family not in FAMILIES:
        raise ValueError(f"unknown perturbation family {family!r}; known: "
                         f"{', '.join(FAMILIES)} or all")
    if level:
        if not level.isdigit() or not 1 <= int(level) <= LEVELS:
            raise ValueError(f"perturbation level must be an integer in [1, {LEVELS}], "
                             f"got {level!r}")
        levels = (int(level),)
    else:
        levels = tuple(range(1, LEVELS + 1))
    families = FAMILIES if family == "all" else (family,)
    return [(f, lv) for f in families for lv in levels]


def needs_pixels(family: str) -> bool:
    """Whether `family` changes only images (a state policy cannot meet it)."""
    _check(family, 0)
    return family in IMAGE_FAMILIES


def _check(family, level):
    if family not in FAMILIES:
        raise ValueError(f"unknown perturbation family {family!r}; known: {FAMILIES}")
    if not isinstance(level, (int, np.integer)) or not 0 <= level <= LEVELS:
        raise ValueError(f"perturbation level must be an integer in [0, {LEVELS}], got {level!r}")


def magnitude(family: str, level: int) -> dict:
    """The family's magnitudes at `level` (0: all zero), by name, as reports show them."""
    _check(family, level)
    pick = lambda table: 0.0 if level == 0 else float(table[level - 1])  # noqa: E731
    if family == "robot_init":
        return {"joint_l2_rad": pick(ROBOT_INIT_NORM)}
    if family == "layout":
        return {"shift_m": pick(LAYOUT_SHIFT)}
    if family == "camera":
        return {"azimuth_deg": pick(CAMERA_AZIMUTH), "elevation_deg": pick(CAMERA_ELEVATION),
                "distance_gain": pick(CAMERA_DISTANCE), "look_deg": pick(CAMERA_LOOK)}
    if family == "light":
        return {"turn_deg": pick(LIGHT_TURN), "gain": pick(LIGHT_GAIN),
                "tint_rgb": pick(LIGHT_TINT), "shadow_fade": pick(LIGHT_SHADOW_FADE)}
    if family == "background":
        return {"shift_rgb": pick(BACKGROUND_SHIFT)}
    if family == "sensor_noise":
        return {"severity": float(level)}
    if family == "language":
        return {"rewording_level": level}
    if family == "distractors":  # at most the task's parked objects (parked_objects)
        return {"distractors": level}
    return {"pos_std_m": pick(NOISE_POS_STD), "rot_std_rad": pick(NOISE_ROT_STD)}


def instance_rng(seed: int, family: str, level: int) -> np.random.Generator:
    """The generator of one perturbed instance: from the episode's seed, the family and level."""
    _check(family, level)
    return np.random.default_rng([int(seed), RNG_ORDER.index(family), int(level)])


def layout_target(task_id: int):
    """The free object the layout family moves in `task_id`: the object of its goal's first On or
    In term, when that starts on the table; None otherwise (the family leaves the task out)."""
    task = tasks_lib.get(task_id)
    args = next((args for kind, *args in task.goal if kind in ("on", "in")), None)
    if args is None:
        return None
    placement = dict(task.layout).get(args[0])
    if placement is None or placement[0] != "table":
        return None
    if any(p[0] == "on" and p[1] == args[0] for _, p in task.layout):
        return None  # something stacked on it would have to move too
    return args[0]


def parked_objects(task_id: int) -> tuple:
    """The free objects `task_id` parks (scenes.PARKING), in the scene's order: the bodies the
    distractors family may put on the table."""
    return tuple(n for n, placement in tasks_lib.get(task_id).layout if placement[0] == "park")


def applies(family: str, task_id: int) -> bool:
    """Whether `family` perturbs `task_id` (every family does, but layout only where
    layout_target names an object, distractors only where the task parks objects)."""
    _check(family, 0)
    if family == "layout":
        return layout_target(task_id) is not None
    if family == "distractors":
        return bool(parked_objects(task_id))
    return True


# --- validity ------------------------------------------------------------------------------
class Scene:
    """A scene's model with the index sets the validity checks need (host side, cached)."""

    def __init__(self, scene: str):
        self.scene = scene
        self.model = world.build_model(scene)
        m = self.model
        self.data = mujoco.MjData(m)
        name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""  # noqa: E731
        body_name = lambda b: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""  # noqa
        # Solid: every geom but the floor and the objects' floor-catch spheres.
        self.solid = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] != 0
                               and not name(g).endswith("_catch")])
        body = m.geom_bodyid[self.solid]
        is_robot = np.array([body_name(b).startswith(robot.PREFIX) for b in body])
        self.robot_moving = self.solid[is_robot & (m.body_weldid[body] != 0)]
        self.others_of_robot = self.solid[~is_robot]
        self.table_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, scenes.TABLE)
        self.indices = world.robot_indices(scene)
        arm = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.ARM_JOINTS]
        self.arm_range = m.jnt_range[arm]
        top = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{scenes.TABLE}_top")
        mujoco.mj_kinematics(m, self.data)
        self.table_xy = self.data.geom_xpos[top][:2].copy()
        self.table_half = m.geom_size[top][:2].copy()
        names = [n for _, n in scenes.FREE_OBJECTS[scene]]
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{n}_free")  # noqa
        self.free_qpos = {n: int(m.jnt_qposadr[jid(n)]) for n in names}
        self.object_body = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in names}

    def min_distance(self, qpos, geoms_a, geoms_b) -> float:
        """Least distance (m, < 0 inside) between the geoms of a and of b at `qpos`, up to
        CLEARANCE (further pairs read as CLEARANCE)."""
        m, d = self.model, self.data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        pa, pb = d.geom_xpos[geoms_a], d.geom_xpos[geoms_b]
        gap = (np.linalg.norm(pa[:, None] - pb[None], axis=-1) - m.geom_rbound[geoms_a][:, None]
               - m.geom_rbound[geoms_b][None])
        best = CLEARANCE
        for i, j in zip(*np.nonzero(gap < CLEARANCE)):  # bounding spheres near: exact distance
            best = min(best, mujoco.mj_geomDistance(m, d, int(geoms_a[i]), int(geoms_b[j]),
                                                    CLEARANCE, None))
        return float(best)


@functools.lru_cache(maxsize=None)
def scene_checks(scene: str) -> Scene:
    return Scene(scene)


def _floor(scene, base, geoms):
    """The least distance a perturbed state must keep: CLEARANCE, or what the unperturbed state
    `base` already has if less (some training layouts start a bowl 8 mm from the plate, or the
    wine bottle's neck at the open gripper's pad); None: CLEARANCE."""
    if base is None:
        return CLEARANCE
    return min(CLEARANCE, scene_checks(scene).min_distance(base, *geoms))


def _robot_geoms(s):
    return s.robot_moving, s.others_of_robot


def _target_geoms(s, target):
    body = s.model.geom_bodyid[s.solid]
    mine = body == s.object_body[target]
    return s.solid[mine], s.solid[~mine & (body != s.table_body)]


def robot_init_problem(scene: str, qpos, base=None) -> str | None:
    """Why `qpos` is not a valid perturbed robot start, or None: an arm joint within
    JOINT_MARGIN of its limit, or a moving robot geom nearer than CLEARANCE to the table, a
    fixture or an object (nearer than the unperturbed state `base` already is, if that is
    less)."""
    s = scene_checks(scene)
    q = np.asarray(qpos, np.float64)[s.indices.arm_qpos]
    lo, hi = s.arm_range[:, 0] + JOINT_MARGIN, s.arm_range[:, 1] - JOINT_MARGIN
    if np.any(q < lo) or np.any(q > hi):
        return "an arm joint beyond its limits"
    geoms = _robot_geoms(s)
    if s.min_distance(qpos, *geoms) < _floor(scene, base, geoms):
        return "the arm within the clearance of the scene"
    return None


def _spot_problem(s, xy):
    """Why a moved object's centre xy [2] is off the workspace, or None."""
    if np.any(np.abs(xy - s.table_xy) > s.table_half - TABLE_MARGIN):
        return "off the table"
    if np.hypot(*(xy - np.asarray(physics.ROBOT_BASE_POS[:2]))) > REACH:
        return "out of the arm's reach"
    return None


def layout_problem(scene: str, qpos, target: str, base=None) -> str | None:
    """Why `qpos` is not a valid moved target, or None: its centre off the table top (less
    TABLE_MARGIN) or beyond REACH from the arm's base, or a geom of it nearer than CLEARANCE to
    any solid geom but the table's (than the unperturbed state `base` already is, if less)."""
    s = scene_checks(scene)
    problem = _spot_problem(s, np.asarray(qpos, np.float64)[s.free_qpos[target]:][:2])
    if problem:
        return problem
    geoms = _target_geoms(s, target)
    if s.min_distance(qpos, *geoms) < _floor(scene, base, geoms):
        return "within the clearance of another object"
    return None


@functools.lru_cache(maxsize=None)
def goal_sites(task_id: int) -> tuple:
    """The site ids (in its scene's model) of the regions `task_id`'s On and In terms name: the
    places a distractor must stay out of."""
    task = tasks_lib.get(task_id)
    model = scene_checks(task.scene).model
    regions = scenes.regions(task.scene)
    return tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, regions[args[1]].site)
                 for kind, *args in task.goal if kind in ("on", "in") and args[1] in regions)


def distractor_problem(scene: str, qpos, name: str, task_id: int) -> str | None:
    """Why `qpos` is not a valid spot for the distractor `name` (a parked object of `task_id`
    moved onto the table), or None: its centre off the workspace (as layout_problem's), a geom
    of it nearer than CLEARANCE to any solid geom but the table's, or within a goal region of
    the task (a geom's bounding sphere over the region's box, in xy), or one of its contact
    pairs but its support on the table in MJX's broad phase (the pair's bounding spheres
    overlap: it would take a slot of the scene's max_geom_pairs, scenes.CONTACT_BUDGET, from the
    task's own contacts)."""
    s = scene_checks(scene)
    m, d = s.model, s.data
    problem = _spot_problem(s, np.asarray(qpos, np.float64)[s.free_qpos[name]:][:2])
    if problem:
        return problem
    mine, others = _target_geoms(s, name)
    if s.min_distance(qpos, mine, others) < CLEARANCE:  # runs the kinematics of qpos
        return "within the clearance of another object"
    for site in goal_sites(task_id):
        local = (d.geom_xpos[mine] - d.site_xpos[site]) @ d.site_xmat[site].reshape(3, 3)
        reach = m.site_size[site][:2] + m.geom_rbound[mine][:, None]
        if np.any(np.all(np.abs(local[:, :2]) < reach, axis=1)):
            return "inside a goal region"
    # MJX's broad phase (mjx collision_driver): a pair's centre distance less both rbounds.
    g1, g2 = m.pair_geom1, m.pair_geom2
    b1, b2 = m.geom_bodyid[g1], m.geom_bodyid[g2]
    body = s.object_body[name]
    pairs = ((b1 == body) != (b2 == body)) & ~np.isin(b1, [0, s.table_body]) & ~np.isin(
        b2, [0, s.table_body])  # its support on the table, its catch on the floor: as parked
    g1, g2 = g1[pairs], g2[pairs]
    gap = (np.linalg.norm(d.geom_xpos[g1] - d.geom_xpos[g2], axis=1) - m.geom_rbound[g1]
           - m.geom_rbound[g2])
    if np.any(gap <= 0.0):
        return "in the contact broad phase of another object"
    return None


def settle_problem(scene: str, qpos, names) -> str | None:
    """Why the objects `names` do not rest at `qpos`, or None: a contact of theirs deeper than
    libero_states.PENETRATION_TOL, or one of them moving more than libero_states.SETTLE_TOL in
    its SETTLE_STEPS physics steps with the arm held (the check of LIBERO's initial states)."""
    s = scene_checks(scene)
    m, d = s.model, s.data
    libero_states.hold(m, d, np.asarray(qpos, np.float64), s.indices)
    bodies = [s.object_body[n] for n in names]
    touching = np.isin(m.geom_bodyid[d.contact.geom[:d.ncon]], bodies).any(axis=1)
    if np.any(d.contact.dist[:d.ncon][touching] < -libero_states.PENETRATION_TOL):
        return "inside another geom"
    moved = libero_states.settle_moves(m, d, bodies)
    if moved.max() > libero_states.SETTLE_TOL:
        return f"{names[int(np.argmax(moved))]!r} does not rest on the table"
    return None


# --- instances ------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _initial_qpos_fn(scene):
    model = world.build_model(scene)
    return jax.jit(jax.vmap(lambda key, t: layouts.initial_qpos(model, t, key, scene)))


def registry_qpos(scene: str, task_ids, seeds) -> np.ndarray:
    """[B, nq] float32: the unperturbed initial states of the seeds, as env.reset builds them."""
    keys = jax.vmap(jax.random.key)(jnp.asarray(np.asarray(seeds)))
    qpos = _initial_qpos_fn(scene)(keys, jnp.asarray(np.asarray(task_ids, np.int32)))
    return np.asarray(jax.device_get(qpos), np.float32)


def _robot_init_draw(scene, qpos, rng, level):
    s = scene_checks(scene)
    u = rng.standard_normal(len(robot.ARM_JOINTS))
    out = qpos.copy()
    out[s.indices.arm_qpos] += ROBOT_INIT_NORM[level - 1] * u / np.linalg.norm(u)
    return out, robot_init_problem(scene, out, qpos)


def _layout_draw(scene, qpos, rng, level, target):
    # Near the cabinet or the table's far side few directions are free (4% at 8 cm for some
    # Spatial seeds): turning the drawn one finds them where independent draws might not.
    s = scene_checks(scene)
    start = rng.uniform(0.0, 2 * np.pi)
    adr = s.free_qpos[target]
    for k in range(LAYOUT_TURNS):
        angle = start + 2 * np.pi * k / LAYOUT_TURNS
        out = qpos.copy()
        out[adr:adr + 2] += LAYOUT_SHIFT[level - 1] * np.array([np.cos(angle), np.sin(angle)])
        problem = layout_problem(scene, out, target, qpos)
        if problem is None:
            break
    return out, problem


_DISTRACTORS = {}  # (scene, task, seed, base qpos bytes) -> placements, see _distractor_draws


def _distractor_draws(scene, task_id, seed, base):
    """((qpos address, pose [7]), ...) of up to LEVELS of `task_id`'s parked objects put on the
    table, in order, from instance_rng(seed, "distractors", 0): level L shows the first
    min(L, parked) of them, so a level holds the lower levels' distractors and one more. Each
    spot is drawn uniformly over the table top (less TABLE_MARGIN) with a uniform yaw, upright at
    its parked height, and kept when valid with the earlier ones in place (distractor_problem,
    then settle_problem); ValueError if none of DISTRACTOR_SPOTS is."""
    key = (scene, int(task_id), int(seed), base.tobytes())
    if key in _DISTRACTORS:
        return _DISTRACTORS[key]
    s = scene_checks(scene)
    rng = instance_rng(seed, "distractors", 0)
    names = list(rng.permutation(parked_objects(task_id)))[:LEVELS]
    qpos, placed, draws = base.copy(), [], []
    lo, hi = s.table_xy - s.table_half + TABLE_MARGIN, s.table_xy + s.table_half - TABLE_MARGIN
    for name in names:
        adr = s.free_qpos[name]
        for _ in range(DISTRACTOR_SPOTS):
            candidate = qpos.copy()
            candidate[adr:adr + 2] = rng.uniform(lo, hi)
            candidate[adr + 3:adr + 7] = objects.yaw_quat(rng.uniform(-np.pi, np.pi))
            problem = (distractor_problem(scene, candidate, name, task_id)
                       or settle_problem(scene, candidate, placed + [name]))
            if problem is None:
                break
        else:
            raise ValueError(f"no valid spot for distractor {name!r} of task {task_id} seed "
                             f"{seed} in {DISTRACTOR_SPOTS} draws (last: {problem})")
        qpos = candidate
        placed.append(name)
        draws.append((adr, candidate[adr:adr + 7].copy()))
    _DISTRACTORS[key] = tuple(draws)
    return _DISTRACTORS[key]


def perturbed_qpos(scene: str, family: str, level: int, task_ids, seeds, qpos) -> np.ndarray:
    """[B, nq] float32 initial states of a qpos family at `level` from the unperturbed `qpos`
    [B, nq] of the episodes (task_ids, seeds [B]): level 0 returns them unchanged. Each
    episode's instance is the first valid draw of instance_rng(seed, family, level); ValueError
    if none of MAX_DRAWS is. distractors: the first min(level, parked) objects of the episode's
    _distractor_draws (their presence: episode_presence); ValueError for a task that parks
    nothing."""
    _check(family, level)
    if family not in QPOS_FAMILIES:
        raise ValueError(f"{family!r} does not perturb the initial state")
    qpos = np.asarray(qpos, np.float32)
    if level == 0:
        return qpos.copy()
    out = np.empty_like(qpos)
    for b, (t, seed) in enumerate(zip(np.asarray(task_ids).tolist(), np.asarray(seeds).tolist())):
        if family == "distractors":
            if not applies(family, t):
                raise ValueError(f"the distractors family does not apply to task {t} (it parks "
                                 "no objects)")
            out[b] = qpos[b]
            for adr, pose in _distractor_draws(scene, t, seed, qpos[b].astype(np.float64))[:level]:
                out[b, adr:adr + 7] = pose
            continue
        if family == "layout":
            target = layout_target(t)
            if target is None:
                raise ValueError(f"the layout family does not apply to task {t} (its target "
                                 "does not start on the table)")
            draw = functools.partial(_layout_draw, target=target)
        else:
            draw = _robot_init_draw
        rng = instance_rng(seed, family, level)
        for _ in range(MAX_DRAWS):
            candidate, problem = draw(scene, qpos[b].astype(np.float64), rng, level)
            if problem is None:
                break
        else:
            raise ValueError(f"no valid {family} level-{level} instance for task {t} seed {seed} "
                             f"in {MAX_DRAWS} draws (last: {problem})")
        out[b] = candidate
    return out


def episode_presence(scene: str, task_ids, qpos) -> np.ndarray:
    """[B, MAX_OBJECTS] float32: each episode's object presence (env.reset_to's `present`) at
    its initial state qpos [B, nq]: its task's (layouts.presence), and 1 for a parked object that
    qpos puts off its parking spot (PARKED_TOL; the distractors family's)."""
    s = scene_checks(scene)
    names = [n for _, n in scenes.FREE_OBJECTS[scene]]
    qpos = np.asarray(qpos, np.float64)
    task_rows = {t: np.asarray(layouts.presence(scene, t)) for t in set(np.asarray(task_ids)
                                                                         .tolist())}
    out = np.stack([task_rows[t] for t in np.asarray(task_ids).tolist()]).astype(np.float32)
    for name, spot in scenes.PARKING.get(scene, {}).items():
        adr = s.free_qpos[name]
        away = np.linalg.norm(qpos[:, adr:adr + 2] - scenes.world_xy(spot), axis=1) > PARKED_TOL
        out[away, names.index(name)] = 1.0
    return out


# --- language ------------------------------------------------------------------------------
def instructions(level: int) -> list[str]:
    """[T] every registry task's instruction reworded at the language family's `level` (0: the
    registry's own text, as the plain evaluation tokenises it)."""
    _check("language", level)
    if level == 0:
        return [t.instruction for t in tasks_lib.TASKS]
    return [language.reword(t.instruction, int(level)) for t in tasks_lib.TASKS]


# --- observation noise ---------------------------------------------------------------------
def _rotvec_quat(v):
    """Rotation vectors [..., 3] -> unit quaternions wxyz; exactly (1, 0, 0, 0) at v = 0."""
    angle = jnp.linalg.norm(v, axis=-1, keepdims=True)
    scale = jnp.where(angle > 1e-12, jnp.sin(angle / 2) / jnp.maximum(angle, 1e-12), 0.5)
    return jnp.concatenate([jnp.cos(angle / 2), scale * v], axis=-1)


def noisy_object_state(object_state, key, pos_std, rot_std):
    """object_state [MAX_OBJECTS, OBJECT_FEATURES] (one episode's) with Gaussian noise on the
    present rows' positions (std pos_std) and orientations (turned in the world frame by a
    rotation vector of std rot_std per axis); joint, category and presence columns and padding
    rows untouched. At zero stds it returns object_state bitwise. Traced in every argument."""
    k_pos, k_rot = jax.random.split(key)
    rows = object_state.shape[0]
    present = object_state[:, embodiment.OBJECT_PRESENT_COLUMN:][:, :1] > 0
    pos = object_state[:, :3] + pos_std * jax.random.normal(k_pos, (rows, 3), object_state.dtype)
    turn = _rotvec_quat(rot_std * jax.random.normal(k_rot, (rows, 3), object_state.dtype))
    quat = controller.quat_mul(turn, object_state[:, 3:7])
    noisy = object_state.at[:, :3].set(pos).at[:, 3:7].set(quat)
    return jnp.where(present, noisy, object_state)


def noise_stds(level: int):
    """(pos_std, rot_std) float32 of state_noise at `level` (0: zeros): traced agent params."""
    mag = magnitude("state_noise", level)
    return np.float32(mag["pos_std_m"]), np.float32(mag["rot_std_rad"])


# --- image families --------------------------------------------------------------------------
class SceneView:
    """A scene's plain renderer parameters and camera poses (host side, cached)."""

    def __init__(self, scene: str):
        model = world.build_model(scene)
        # The parameters do not depend on the image size: any RenderScene gives them.
        rscene = render.RenderScene.from_model(model, render.DEFAULT_CAMERAS, 16, 16, 16)
        self.params = jax.tree_util.tree_map(np.asarray, render.default_params(model, rscene))
        data = mujoco.MjData(model)
        data.qpos[:] = world.home_qpos(model)
        mujoco.mj_forward(model, data)
        cam = list(rscene.camera_ids)
        self.cam_pos = data.cam_xpos[cam].astype(np.float64)  # [cameras, 3]
        self.cam_mat = data.cam_xmat[cam].reshape(-1, 3, 3).astype(np.float64)
        self.agentview = cameras_lib.AGENTVIEW


@functools.lru_cache(maxsize=None)
def scene_view(scene: str) -> SceneView:
    return SceneView(scene)


def _axis_angle(axis, angle):
    """Rodrigues: the rotation [3, 3] by `angle` rad about the unit `axis`."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _unit(rng, n=3):
    u = rng.standard_normal(n)
    return u / np.linalg.norm(u)


def _look_at(pos, target):
    """A camera frame [3, 3] (columns x right, y up, z back) at pos looking at target, level."""
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(right, forward), -forward], axis=1)


def camera_pose(scene: str, rng, level: int):
    """One camera instance: (position [3], orientation [3, 3]) of the moved agentview camera."""
    v = scene_view(scene)
    pos, mat = v.cam_pos[v.agentview], v.cam_mat[v.agentview]
    forward = -mat[:, 2]
    look = pos + forward * (physics.TABLE_HEIGHT - pos[2]) / forward[2]  # axis meets the table
    offset = pos - look
    radius = np.linalg.norm(offset)
    azimuth = np.arctan2(offset[1], offset[0])
    elevation = np.arcsin(offset[2] / radius)
    sign = lambda: rng.choice([-1.0, 1.0])  # noqa: E731
    azimuth += sign() * np.deg2rad(CAMERA_AZIMUTH[level - 1])
    elevation = np.clip(elevation + sign() * np.deg2rad(CAMERA_ELEVATION[level - 1]),
                        *np.deg2rad(CAMERA_ELEVATION_RANGE))
    radius *= 1.0 + CAMERA_DISTANCE[level - 1]
    new_pos = look + radius * np.array([np.cos(elevation) * np.cos(azimuth),
                                        np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    frame = _look_at(new_pos, look)
    phi = rng.uniform(0.0, 2 * np.pi)
    turn = np.deg2rad(CAMERA_LOOK[level - 1])
    # Turned in the camera's own frame: yaw about its y, pitch about its x.
    local = _axis_angle(np.array([np.sin(phi), np.cos(phi), 0.0]), turn)
    return new_pos, frame @ local


def _reflect_shift(colour, delta):
    """colour [..., 3] + delta [3], each component reflected (colour - delta) where it would
    leave [0, 1]: |delta| <= 0.5 keeps one of the two inside, so the shift's norm is exact."""
    up = colour + delta
    return np.where((up < 0.0) | (up > 1.0), colour - delta, up)


def _image_instance(scene, family, level, rng, seed):
    """(RenderParams of numpy arrays, camera_shift [C, 3], camera_turn [C, 3, 3], noise_kind,
    noise_level) of one episode."""
    v = scene_view(scene)
    params = v.params
    cams = len(v.cam_pos)
    shift, turn = np.zeros((cams, 3)), np.tile(np.eye(3), (cams, 1, 1))
    kind, noise_level = 0, 0
    if level == 0:
        pass
    elif family == "camera":
        pos, mat = camera_pose(scene, rng, level)
        a = v.agentview
        shift[a], turn[a] = pos - v.cam_pos[a], mat @ v.cam_mat[a].T
    elif family == "light":
        dirs = []
        for d in np.asarray(params.light_dir, np.float64):
            axis = np.cross(d, _unit(rng))
            axis /= np.linalg.norm(axis)
            dirs.append(_axis_angle(axis, np.deg2rad(LIGHT_TURN[level - 1])) @ d)
        gain = LIGHT_GAIN[level - 1] ** rng.choice([-1.0, 1.0])
        tint = 1.0 + LIGHT_TINT[level - 1] * _unit(rng)
        params = params.replace(
            light_dir=np.array(dirs), light_rgb=params.light_rgb * gain * tint,
            headlight_rgb=params.headlight_rgb * gain, ambient_rgb=params.ambient_rgb * gain,
            shadow=params.shadow * (1.0 - LIGHT_SHADOW_FADE[level - 1]))
    elif family == "background":
        d = BACKGROUND_SHIFT[level - 1]
        params = params.replace(
            table_rgb=_reflect_shift(params.table_rgb, d * _unit(rng)),
            floor_rgb=_reflect_shift(params.floor_rgb, d * _unit(rng)),
            background_rgb=_reflect_shift(params.background_rgb, d * _unit(rng)))
    elif family == "sensor_noise":
        # The kind from the seed alone: an episode meets the same corruption at every level.
        kind = int(instance_rng(seed, family, 0).integers(len(corruptions.KINDS)))
        noise_level = level
    else:
        raise ValueError(f"{family!r} is not an image family ({IMAGE_FAMILIES})")
    return params, shift, turn, kind, noise_level


def image_views(scene: str, family: str, level: int, seeds) -> "cameras_lib.View":
    """The View [B] (numpy float32 / int32 leaves) of image family `family` at `level` for the
    episodes of `seeds` [B] in `scene`; level 0: cameras.default_view's, per episode. Each
    episode's instance comes from instance_rng(seed, family, level)."""
    _check(family, level)
    if family not in IMAGE_FAMILIES:
        raise ValueError(f"{family!r} is not an image family ({IMAGE_FAMILIES})")
    rows = [_image_instance(scene, family, level, instance_rng(s, family, level), s)
            for s in np.asarray(seeds).tolist()]
    f32 = lambda *x: np.stack(x).astype(np.float32)  # noqa: E731
    return cameras_lib.View(
        params=jax.tree_util.tree_map(f32, *[r[0] for r in rows]),
        camera_shift=f32(*[r[1] for r in rows]), camera_turn=f32(*[r[2] for r in rows]),
        noise_kind=np.array([r[3] for r in rows], np.int32),
        noise_level=np.array([r[4] for r in rows], np.int32))
