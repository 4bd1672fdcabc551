"""The phase machine: an expert runs its task's plan (plans.py) as rows of a table, in JAX.

    expert = Expert(env)                                   # tables for env.scene's tasks
    es = expert.init(task_id, rng, data)                   # ExpertState
    action, es = expert.action(env_state, es, task_id, rng)   # LIBERO action [7], in [-1, 1]
    agent = expert.agent()                                 # the same, as a sim.agent.Agent

Task variation is data: every task's phases are one row of [tasks, MAX_PHASES] tables, indexed by
the traced task id and phase, so one compiled program serves every task of a scene.

The motion is written to look like teleoperation rather than a saturated controller
(docs/decisions.md, "Human-like demonstrations"):
- the command's speed along the error is min(limit, sqrt(a |e|), POS_GAIN |e|): a braking
  profile, so a reach decelerates before its waypoint instead of stopping in one step;
- the command is slew-limited, |u_t - u_{t-1}| <= a per step, and this state carries across phase
  switches, so velocity is continuous through every via-point;
- the variation is low-pass: an AR(1) drift with a time constant of DRIFT_TAU steps instead of
  white per-step noise, plus per-episode waypoint offsets per noise group, a speed scale and an
  acceleration a;
- rotation is real: objects start with a random yaw and the grasps that need it turn with them.
"""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from freqfm_jax.sim import controller as controller_lib
from freqfm_jax.sim import tasks
from freqfm_jax.sim.agent import Agent
from freqfm_jax.sim.experts.plans import task_phases
from freqfm_jax.sim.experts.skills import (CARRY, DONE, GRASP, MAX_PHASES, NOISE_GROUPS, PUSH,
                                           RELEASE, YAW_GRASP, YAW_OBJECT, home_rotation, rot_y,
                                           rot_z)

WORLD, ENTRY = 0, 1  # special reference points
POS_GAIN = 0.8  # fraction of the position error asked for in one control step
ROT_GAIN = 0.8
ROT_TOL = 0.12  # rad, orientation error under which a phase may end
CARRY_SLIP = 0.02  # m, how far the live grasp offset may drift from the recorded one
WAYPOINT_NOISE = 0.003  # m, default +- uniform xy offset of a noise group
SPEED_RANGE = (0.85, 1.15)  # per-episode speed scale
ACCEL_RANGE = (0.08, 0.14)  # per-episode slew limit a of the command (action units per step)
ROT_ACCEL = 0.1  # slew limit of the rotation command (action units per step)
DRIFT_STD = 0.03  # stationary std of the AR(1) drift on every motion dim (action units)
DRIFT_TAU = 12.0  # steps: the drift's time constant (0.6 s at 20 Hz)
SMOOTHING = 0.5  # first-order low-pass on the slew-limited command: rounds its corners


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
    align: jnp.ndarray  # YAW_FIXED / YAW_OBJECT / YAW_GRASP
    yaw_body: jnp.ndarray  # the held body's mujoco id (its yaw for YAW_OBJECT), 0 = world


class ExpertState(NamedTuple):
    phase: jnp.ndarray  # [] int32
    t: jnp.ndarray  # [] int32, steps spent in the phase
    entry_tcp: jnp.ndarray  # [3] TCP when the phase began
    last_target: jnp.ndarray  # [3]
    grasp_offset: jnp.ndarray  # [3] TCP - held object at the last GRASP step
    noise: jnp.ndarray  # [NOISE_GROUPS, 3] per-episode waypoint offsets
    speed_scale: jnp.ndarray  # []
    accel: jnp.ndarray  # [] per-episode slew limit of the translation command
    grasp_yaw: jnp.ndarray  # [] the yaw added to the hand at the last aligned GRASP step
    slewed: jnp.ndarray  # [6] the last slew-limited command
    command: jnp.ndarray  # [6] the last smooth command (slewed, low-passed; before the drift)
    drift: jnp.ndarray  # [6] AR(1) state



class Expert:
    """The scripted experts of one scene's tasks (tables built host-side from env.model)."""

    def __init__(self, env):
        if env.registry is None:
            raise ValueError("Expert needs a registry scene (scenes.SCENES)")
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
        home = home_rotation()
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
                "group": np.zeros((nt, npn), np.int32), "held": np.zeros((nt, npn), np.int32),
                "align": np.zeros((nt, npn), np.int32), "yaw_body": np.zeros((nt, npn), np.int32)}
        for tid, ps in phase_lists.items():
            for j, p in enumerate(ps):
                cols["kind"][tid, j] = p.kind
                cols["a"][tid, j] = refs[p.a]
                cols["b"][tid, j] = refs[p.b]
                cols["mask_b"][tid, j] = p.mask_b
                cols["offset"][tid, j] = p.offset
                cols["grip"][tid, j] = p.grip
                cols["rot"][tid, j] = rot_z(p.yaw) @ rot_y(p.pitch) @ home
                cols["speed"][tid, j] = p.speed
                cols["tol"][tid, j] = p.tol
                cols["hold"][tid, j] = p.hold
                cols["timeout"][tid, j] = p.timeout
                cols["group"][tid, j] = p.group
                cols["held"][tid, j] = refs[p.held]
                cols["align"][tid, j] = p.align
                if p.align == YAW_OBJECT:
                    kind, name = p.held.split(":", 1)
                    if kind != "body":
                        raise ValueError(f"task {tid}: an aligned phase follows a body's yaw, "
                                         f"got held={p.held!r}")
                    cols["yaw_body"][tid, j] = mujoco.mj_name2id(model, kinds["body"][0], name)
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
        k_noise, k_speed, k_accel, k_drift = jax.random.split(rng, 4)
        noise = jax.random.uniform(k_noise, (NOISE_GROUPS, 3), minval=-1.0, maxval=1.0)
        noise = noise * jnp.array([WAYPOINT_NOISE, WAYPOINT_NOISE, 0.3 * WAYPOINT_NOISE])
        noise = noise.at[0].set(0.0)
        speed = jax.random.uniform(k_speed, (), minval=SPEED_RANGE[0], maxval=SPEED_RANGE[1])
        accel = jax.random.uniform(k_accel, (), minval=ACCEL_RANGE[0], maxval=ACCEL_RANGE[1])
        drift = DRIFT_STD * jax.random.normal(k_drift, (6,))  # the stationary AR(1) law
        tcp = jnp.zeros(3) if data is None else self._tcp(data)[0]
        zero = jnp.zeros((), jnp.int32)
        return ExpertState(zero, zero, tcp, tcp, jnp.zeros(3), noise, speed, accel,
                           jnp.zeros(()), jnp.zeros(6), jnp.zeros(6), drift)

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
        object_yaw = _half_turn_yaw(data.xmat[row.yaw_body])
        extra_yaw = jnp.where(row.align == YAW_OBJECT, object_yaw,
                              jnp.where(row.align == YAW_GRASP, es.grasp_yaw, 0.0))
        turn = controller_lib.rot_z(extra_yaw)
        # YAW_OBJECT offsets are in the object's frame; YAW_GRASP offsets stay in the world's.
        offset = jnp.where(row.align == YAW_OBJECT, turn @ row.offset, row.offset)
        point = jnp.where(row.mask_b, pts[row.b], pts[row.a]) + offset + es.noise[row.group]
        live = tcp - pts[row.held]
        carry_offset = es.grasp_offset + jnp.clip(live - es.grasp_offset, -CARRY_SLIP, CARRY_SLIP)
        target = jnp.where(row.kind == CARRY, point + carry_offset, point)
        target = jnp.where((row.kind == RELEASE) | (row.kind == DONE), es.last_target, target)
        err = target - tcp
        limit = row.speed * es.speed_scale
        # A PUSH limits only its travel (x, y) and holds its height at full gain: the pitched
        # arm's self-motion lifts the TCP, and a speed-limited step corrects too little of it to
        # keep a pad below a plate's top.
        push = row.kind == PUSH
        e = err / controller_lib.POS_SCALE  # action units
        travel = jnp.where(push, e.at[2].set(0.0), e)
        height = jnp.where(push, POS_GAIN * e * jnp.array([0.0, 0.0, 1.0]), 0.0)
        want_pos = braked(travel, limit, es.accel, POS_GAIN) + height
        target_rot = turn @ row.rot
        rot_err = controller_lib.mat_to_axis_angle(target_rot @ rot.T)
        want_rot = braked(rot_err / controller_lib.ROT_SCALE, 1.0, ROT_ACCEL, ROT_GAIN)
        slewed = jnp.concatenate([slew(es.slewed[:3], want_pos, es.accel),
                                  slew(es.slewed[3:], want_rot, ROT_ACCEL)])
        command = es.command + SMOOTHING * (slewed - es.command)
        drift = ar1_step(es.drift, rng)
        action = jnp.clip(jnp.concatenate([command + drift, row.grip[None]]), -1.0, 1.0)
        t = es.t + 1
        reached = (jnp.linalg.norm(err) < row.tol) & (jnp.linalg.norm(rot_err) < ROT_TOL)
        advance = ((reached & (t >= row.hold)) | (t >= row.timeout)) & (row.kind != DONE)
        grasp = row.kind == GRASP
        grasp_offset = jnp.where(grasp, live, es.grasp_offset)
        grasp_yaw = jnp.where(grasp & (row.align == YAW_OBJECT), object_yaw, es.grasp_yaw)
        keep_target = (row.kind == RELEASE) | (row.kind == DONE)
        last_target = jnp.where(keep_target, es.last_target, target)
        new = es._replace(
            phase=jnp.where(advance, jnp.minimum(ph + 1, MAX_PHASES - 1), ph),
            t=jnp.where(advance, 0, t),
            entry_tcp=jnp.where(advance, tcp, es.entry_tcp),
            last_target=last_target, grasp_offset=grasp_offset, grasp_yaw=grasp_yaw,
            slewed=slewed, command=command, drift=drift)
        return action, new

    def agent(self) -> Agent:
        """This expert as an Agent: its per-episode noise comes from the agent's init rng."""
        def init(params, task_id, rng, env_state):
            return self.init(task_id, rng, env_state.data)

        def act(params, carry, env_state, task_id, rng):
            return self.action(env_state, carry, task_id, rng)

        return Agent(init, act, (), None, ("expert", self.scene))


def expert_agent(env) -> Agent:
    """The scripted expert of env's scene as an Agent (a `make_agent` for evaluation)."""
    return Expert(env).agent()


def ar1_step(drift, rng):
    """The drift's next value: AR(1) with time constant DRIFT_TAU and stationary std DRIFT_STD."""
    rho = np.exp(-1.0 / DRIFT_TAU)
    return rho * drift + np.sqrt(1 - rho ** 2) * DRIFT_STD * jax.random.normal(rng, drift.shape)


def braked(e, limit, accel, gain):
    """The command along the error e (action units): speed min(limit, sqrt(accel |e|), gain |e|).
    The braking part decelerates at accel / 2 and the linear part, where it takes over (|e| =
    accel / gain²), asks for a change of exactly accel: the slew limit never cuts a deceleration
    short, which would overshoot the target and chatter around it."""
    dist = jnp.linalg.norm(e)
    speed = jnp.minimum(jnp.minimum(limit, jnp.sqrt(accel * dist)), gain * dist)
    return e * (speed / (dist + 1e-9))


def slew(previous, wanted, accel):
    """The command moved from `previous` toward `wanted` by at most `accel` (L2, per step)."""
    delta = wanted - previous
    norm = jnp.linalg.norm(delta)
    return previous + delta * jnp.minimum(1.0, accel / (norm + 1e-9))


def _half_turn_yaw(xmat):
    """A body's yaw from its [3, 3] rotation, folded into [-pi/2, pi/2): the boxes and square
    bowls are symmetric under a half turn, so the hand never turns further than a quarter."""
    yaw = jnp.arctan2(xmat[1, 0], xmat[0, 0])
    return jnp.mod(yaw + np.pi / 2, np.pi) - np.pi / 2

