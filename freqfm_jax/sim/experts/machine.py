"""The phase machine: an expert runs its task's plan (plans.py) as rows of a table, in JAX.

    expert = Expert(env)                                   # tables for env.scene's tasks
    es = expert.init(task_id, rng, data)                   # ExpertState
    action, es = expert.action(env_state, es, task_id, rng)   # LIBERO action [7], in [-1, 1]
    agent = expert.agent()                                 # the same, as a sim.agent.Agent

Task variation is data: every task's phases are one row of [tasks, MAX_PHASES] tables, indexed by
the traced task id and phase, so one compiled program serves every task of a scene. Per episode:
random offsets per noise group (a few mm), a speed scale, and per-step Gaussian action noise.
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
                                           RELEASE, home_rotation, rot_y, rot_z)

WORLD, ENTRY = 0, 1  # special reference points
POS_GAIN = 0.8  # fraction of the position error asked for in one control step
ROT_GAIN = 0.8
ROT_TOL = 0.12  # rad, orientation error under which a phase may end
CARRY_SLIP = 0.02  # m, how far the live grasp offset may drift from the recorded one
ACTION_NOISE = 0.03  # std of the per-step Gaussian action noise (action units)
WAYPOINT_NOISE = 0.003  # m, default +- uniform xy offset of a noise group
SPEED_RANGE = (0.85, 1.15)  # per-episode speed scale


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
                "group": np.zeros((nt, npn), np.int32), "held": np.zeros((nt, npn), np.int32)}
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
        # A PUSH limits only its travel (x, y) and holds its height at full gain: the pitched
        # arm's self-motion lifts the TCP, and a speed-limited step corrects too little of it to
        # keep a pad below a plate's top.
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
