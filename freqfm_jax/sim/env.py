"""Batched functional env in the MuJoCo Playground style (docs/design.md §5).

    env = Env("empty")                       # or a registry scene, e.g. Env("kitchen_table")
    reset = jax.jit(jax.vmap(env.reset))     # rng [B, 2], task_id [B]      -> State [B]
    step = jax.jit(jax.vmap(env.step))       # State [B], action [B, 7]     -> State [B]

Task variation is data: `task_id` indexes per-task tables (max_steps here; initial layouts in
sim/layouts.py, success predicates in sim/goals.py, object slots in sim/scenes.py), never a Python
branch. In scenes whose tasks park objects, which object-state rows read as padding is data of
the episode too: info["present"], the task's unless reset_to is given another (the robustness
distractors, sim/perturb.py). A diverging env (non-finite or huge qpos / qvel) is marked done,
failed and frozen: its data stops advancing and holds its last good qpos with zero velocity, so
it never poisons its batch.
"""
import copy
from typing import Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from freqfm_jax import embodiment
from freqfm_jax.sim import controller as controller_lib
from freqfm_jax.sim import goals, layouts, physics, scenes, world
from freqfm_jax.sim import tasks as registry

DEFAULT_MAX_STEPS = 300  # for the built-in "empty" scene (LIBERO-Goal's horizon)
DIVERGENCE_LIMIT = 1e3  # |qpos| (m or rad) or |qvel| beyond this counts as diverged


@struct.dataclass
class State:
    """One env's state (batched by vmap: every leaf gains a leading [B])."""
    data: mjx.Data
    obs: dict  # state [8], joint_state [7], object_state [MAX_OBJECTS, OBJECT_FEATURES]
    reward: jax.Array  # [] float: 1 on a step where the task is satisfied
    done: jax.Array  # [] bool, latched: success, timeout or divergence
    success: jax.Array  # [] bool, latched (never true for a diverged env)
    metrics: dict  # success, diverged (floats)
    # task_id, step, joint_target [7], diverged, last_good_qpos [nq]; present [MAX_OBJECTS] in
    # scenes that park objects (the episode's object presence, reset_to)
    info: dict


def _tree_where(cond, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


def _sanitize(tree):
    def fix(x):
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
        return x
    return jax.tree_util.tree_map(fix, tree)


def _override_options(model, options):
    """Set MjOption fields (e.g. {"ls_iterations": 2}) on `model` in place; the timestep is not
    one of them: physics.SUBSTEPS ties it to the 20 Hz control."""
    for name, value in options.items():
        if name == "timestep":
            raise ValueError("physics option 'timestep' cannot be overridden per env: physics."
                             f"SUBSTEPS x TIMESTEP is the {physics.CONTROL_DT} s control step")
        if name.startswith("_") or not hasattr(model.opt, name):
            raise ValueError(f"unknown physics option {name!r} (a field of mujoco.MjOption)")
        try:
            setattr(model.opt, name, value)
        except TypeError:
            raise ValueError(f"physics option {name!r}: {value!r} is not a "
                             f"{type(getattr(model.opt, name)).__name__}") from None


class Env:
    """LIBERO-like tasks of one scene. `tasks`: registry task ids this env may be reset to (default:
    every registry task of `scene`; ignored for "empty"). `physics_options`: MjOption fields that
    replace physics.py's for this env, to measure a solver setting (bench/env.py --opt)."""

    def __init__(self, scene: str = "empty", tasks: Optional[Sequence[int]] = None,
                 max_steps: Optional[int] = None,
                 physics_options: Optional[Mapping[str, float]] = None):
        self.scene = scene
        self.model = world.build_model(scene)
        if physics_options:  # on a copy: build_model's models are shared, one per scene
            self.model = copy.copy(self.model)
            _override_options(self.model, physics_options)
        self.mjx_model = mjx.put_model(self.model)
        self.indices = world.robot_indices(scene)
        self.controller = controller_lib.Controller.from_indices(self.indices)
        self._home_qpos = world.home_qpos(self.model).astype(np.float32)
        self._home_ctrl = world.home_ctrl(self.model).astype(np.float32)
        self.registry = None  # the task registry module, for registry scenes
        if scene in world.BUILTIN_SCENES:
            self.task_ids = (0,)
            self._max_steps = np.array([max_steps or DEFAULT_MAX_STEPS], dtype=np.int32)
        else:
            self.registry = registry
            for i, t in enumerate(registry.TASKS):
                if t.id != i:
                    raise ValueError(f"tasks.TASKS[{i}].id is {t.id}; env indexes tasks by id")
            in_scene = [t.id for t in registry.TASKS if t.scene == scene]
            if not in_scene:
                raise ValueError(f"no registry task uses scene {scene!r}")
            ids = tuple(int(i) for i in (in_scene if tasks is None else tasks))
            wrong = [i for i in ids if i not in in_scene]
            if wrong:
                raise ValueError(f"tasks {wrong} are not tasks of scene {scene!r} ({in_scene})")
            self.task_ids = ids
            self._goals = goals.goal_table(self.model, scene)  # host-compiled index arrays
            self._max_steps = np.array([max_steps or t.max_steps for t in registry.TASKS],
                                       dtype=np.int32)

    # --- observations -------------------------------------------------------------------------
    @property
    def parks(self) -> bool:
        """Whether some task of this scene parks objects (their rows then read as padding, by
        the episode's presence)."""
        return self.registry is not None and not layouts.LAYOUTS[self.scene]["present"].all()

    def _object_state(self, data, task_id, present):
        if self.registry is None:
            return jnp.zeros((embodiment.MAX_OBJECTS, embodiment.OBJECT_FEATURES), jnp.float32)
        # The objects a task parks (LIBERO-Object) read as padding rows; scenes that park none
        # keep their program as it was.
        if not self.parks:
            if present is not None:
                raise ValueError(f"scene {self.scene!r} parks no objects: its presence is fixed")
        elif present is None and task_id is not None:
            present = layouts.presence(self.scene, task_id)
        return scenes.object_state(self.model, data, self.scene, present)

    def observe(self, data, task_id=None, present=None) -> dict:
        """The observation of `data`; `task_id` (a registry scene's task) zeroes the rows of the
        objects that task parks, or `present` [MAX_OBJECTS] (an episode's own presence, in a
        scene that parks objects) those of its 0 entries."""
        return {"state": self.controller.proprio(data),
                "joint_state": self.controller.arm_q(data),
                "object_state": self._object_state(data, task_id, present)}

    def _success(self, data, task_id):
        if self.registry is None:
            return jnp.zeros((), bool)
        return jnp.asarray(goals.success(self._goals, data, task_id), bool)

    # --- API ----------------------------------------------------------------------------------
    def reset(self, rng: jax.Array, task_id) -> State:
        """rng [2] key, task_id [] int -> State at the task's initial layout (robot at home)."""
        task_id = jnp.asarray(task_id, jnp.int32)
        if self.registry is None:
            qpos = jnp.asarray(self._home_qpos)
        else:
            qpos = jnp.asarray(layouts.initial_qpos(self.model, task_id, rng, self.scene),
                               jnp.float32)
        return self.reset_to(qpos, task_id)

    def reset_to(self, qpos, task_id, present=None) -> State:
        """qpos [nq] (traced: a precomputed initial state, e.g. sim/libero_states.py's), task_id
        [] int -> State at rest there, the servos holding its arm and finger joints. present
        [MAX_OBJECTS] (traced; scenes that park objects only): the episode's object presence,
        1 for the rows its observations show, kept in info["present"] (None: the task's,
        layouts.presence; sim/perturb.py's distractors show parked objects it put on the
        table)."""
        task_id = jnp.asarray(task_id, jnp.int32)
        qpos = jnp.asarray(qpos, jnp.float32)
        info = {}
        if self.parks:
            present = (layouts.presence(self.scene, task_id) if present is None
                       else jnp.asarray(present, jnp.float32))
            if present.shape != (embodiment.MAX_OBJECTS,):
                raise ValueError(f"present must be [{embodiment.MAX_OBJECTS}], got "
                                 f"{present.shape}")
            info["present"] = present
        elif present is not None:
            raise ValueError(f"scene {self.scene!r} parks no objects: its presence is fixed")
        arm_q = qpos[self.indices.arm_qpos]
        ctrl = jnp.asarray(self._home_ctrl).at[self.indices.arm_actuators].set(arm_q)
        ctrl = ctrl.at[self.indices.finger_actuators].set(qpos[self.indices.finger_qpos])
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), ctrl=ctrl)
        # Kinematics, not mjx.forward: observations and the experts read only poses, and every step
        # recomputes the rest from qpos / qvel (the trajectory is bitwise the same), while a full
        # forward makes the reset program compile about as long as a step.
        data = mjx.kinematics(self.mjx_model, data)
        zero = jnp.zeros((), jnp.float32)
        return State(
            data=data, obs=self.observe(data, task_id, info.get("present")), reward=zero,
            done=jnp.zeros((), bool), success=jnp.zeros((), bool),
            metrics={"success": zero, "diverged": zero},
            info={"task_id": task_id, "step": jnp.zeros((), jnp.int32), "joint_target": arm_q,
                  "diverged": jnp.zeros((), bool), "last_good_qpos": qpos, **info})

    def step(self, state: State, action: jax.Array) -> State:
        """action [7] in [-1, 1] (clipped) -> State one 20 Hz control step later."""
        action = jnp.asarray(action, jnp.float32)
        data, joint_target = self.controller.step(self.mjx_model, state.data, action)
        bad = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        bad = bad | (jnp.max(jnp.abs(jnp.nan_to_num(data.qpos))) > DIVERGENCE_LIMIT)
        bad = bad | (jnp.max(jnp.abs(jnp.nan_to_num(data.qvel))) > DIVERGENCE_LIMIT)
        bad = bad | ~jnp.all(jnp.isfinite(joint_target))
        diverged = state.info["diverged"] | bad
        # Frozen: the previous data with its last good qpos, zero velocity and no NaN anywhere.
        frozen = _sanitize(state.data).replace(qpos=state.info["last_good_qpos"],
                                               qvel=jnp.zeros_like(state.data.qvel))
        data = _tree_where(diverged, frozen, data)
        joint_target = jnp.where(diverged, jnp.nan_to_num(state.info["joint_target"]),
                                 joint_target)
        task_id = state.info["task_id"]
        step = state.info["step"] + 1
        success_now = self._success(data, task_id) & ~diverged
        success = (state.success | success_now) & ~diverged
        max_steps = jnp.take(jnp.asarray(self._max_steps), task_id, mode="clip")
        done = state.done | success | diverged | (step >= max_steps)
        obs = self.observe(data, task_id, state.info.get("present"))
        obs = _tree_where(diverged, _sanitize(state.obs), obs)
        return State(
            data=data, obs=obs, reward=success_now.astype(jnp.float32), done=done,
            success=success,
            metrics={"success": success.astype(jnp.float32),
                     "diverged": diverged.astype(jnp.float32)},
            info={**state.info, "step": step, "joint_target": joint_target,
                  "diverged": diverged, "last_good_qpos": data.qpos})

    @property
    def control_dt(self) -> float:
        return physics.CONTROL_DT
