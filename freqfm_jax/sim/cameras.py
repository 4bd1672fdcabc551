"""The policy's camera images of a scene, rendered on device from simulator state (docs/design.md
§4, Pixel observations).

    cams = Cameras.of_scene("kitchen_table", image_size=224)
    cams.of_data(data, object_state)                           # uint8 [2, S, S, 3] (rollouts)
    cams.of_rows(joint_state, state, object_state)             # the same from a dataset's rows

`of_rows` rebuilds the scene's qpos from what the dataset stores per step: the arm joints
(joint_state), the finger joints (state[6:8]) and each object slot's pose and joint position
(object_state: a free object's qpos is its body's world pose, an articulated one's its joint
position). An absent slot (the objects a LIBERO-Object task parks at the table's edge) is moved
out of view, in rollouts too, so that both see the same scene (LIBERO's own scenes of those tasks
hold only the task's objects). Absent is what the observation's present column says: a parked
object that the robustness distractors put on the table is present in its episode
(sim/perturb.py), and in view. So training renders the demonstrations' images without storing a
single pixel. Fixed geoms (table,
walls, racks) come from the model; the images are those the rollouts see at the same state.

A `View` (the robustness families camera, light, background and sensor_noise of sim/perturb.py)
changes what the cameras see and nothing else: `of_data(data, object_state, view, key)` renders
with its renderer parameters and camera pose changes, then corrupts the agentview image
(sim/corruptions.py). Every field is traced; `default_view()` gives the plain images bitwise.
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from flax import struct

from freqfm_jax import embodiment
from freqfm_jax.sim import corruptions, render, scenes, world

_PARKED_Z = -10.0  # m: where an absent object's free body goes (below the floor, out of view)
AGENTVIEW = render.DEFAULT_CAMERAS.index(world.AGENTVIEW_CAMERA)  # the image sensor noise hits


@struct.dataclass
class View:
    """What a robustness study changes in one episode's images (batch it [B] under vmap): the
    renderer's parameters, each camera's pose (position + camera_shift [cameras, 3] m, world
    orientation camera_turn [cameras, 3, 3] @ the camera's) and the agentview image's sensor
    corruption (corruptions.KINDS[noise_kind] at noise_level int32 [], 0: none)."""
    params: render.RenderParams
    camera_shift: jax.Array
    camera_turn: jax.Array
    noise_kind: jax.Array
    noise_level: jax.Array


def default_view(params: render.RenderParams) -> View:
    """The View that changes nothing (identity turns, zero shifts, no corruption)."""
    cams = np.shape(params.fovy)[0]
    return View(params=params, camera_shift=jnp.zeros((cams, 3), jnp.float32),
                camera_turn=jnp.tile(jnp.eye(3, dtype=jnp.float32), (cams, 1, 1)),
                noise_kind=jnp.zeros((), jnp.int32), noise_level=jnp.zeros((), jnp.int32))


@dataclasses.dataclass(frozen=True, eq=False)
class Cameras:
    """One scene's two cameras (render.DEFAULT_CAMERAS: agentview, wrist) at image_size."""

    scene: str
    mjx_model: object
    render_scene: render.RenderScene
    params: render.RenderParams
    home_qpos: np.ndarray  # [nq]
    arm_qpos: np.ndarray  # [7] qpos addresses
    finger_qpos: np.ndarray  # [2]
    free_qpos: np.ndarray  # [slots] qpos address of the slot's free joint, -1: none
    joint_qpos: np.ndarray  # [slots] qpos address of the slot's slide / hinge, -1: none

    @classmethod
    def of_scene(cls, scene: str, image_size: int, rows_per_chunk: int = 0) -> "Cameras":
        """rows_per_chunk: image rows cast at once (0: all of a small image, else 16)."""
        model = world.build_model(scene)
        rows = rows_per_chunk or (image_size if image_size <= 64 else 16)
        rscene = render.RenderScene.from_model(model, render.DEFAULT_CAMERAS, image_size,
                                               image_size, rows_per_chunk=rows)
        indices = world.robot_indices(scene)
        free, joint = [], []
        if scene not in world.BUILTIN_SCENES:
            body, qadr, _ = scenes.slot_index(model, scene)
            for b in body:
                j = model.body_jntadr[b]
                is_free = j >= 0 and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
                free.append(int(model.jnt_qposadr[j]) if is_free else -1)
            joint = [int(a) for a in qadr]
        return cls(scene=scene, mjx_model=mjx.put_model(model), render_scene=rscene,
                   params=render.default_params(model, rscene),
                   home_qpos=world.home_qpos(model).astype(np.float32),
                   arm_qpos=np.asarray(indices.arm_qpos, np.int32),
                   finger_qpos=np.asarray(indices.finger_qpos, np.int32),
                   free_qpos=np.asarray(free, np.int32), joint_qpos=np.asarray(joint, np.int32))

    def of_qpos(self, qpos, view: View = None, key=None):
        """qpos [nq] -> uint8 [cameras, S, S, 3] (kinematics, camera poses, ray casting); with a
        View, as it changes them (`key`: the step's sensor noise randomness)."""
        data = mjx.make_data(self.mjx_model).replace(qpos=qpos)
        data = mjx.camlight(self.mjx_model, mjx.kinematics(self.mjx_model, data))
        if view is None:
            return render.render(self.params, self.render_scene, data).rgb
        cams = jnp.asarray(self.render_scene.camera_ids)
        mat = data.cam_xmat[cams].reshape(-1, 3, 3)
        # Products and sums written out, not a matmul (which a GPU may run in TF32): an identity
        # turn and a zero shift then leave the poses bitwise as they are.
        turned = jnp.sum(view.camera_turn[:, :, :, None] * mat[:, None, :, :], axis=2)
        data = data.replace(
            cam_xpos=data.cam_xpos.at[cams].add(view.camera_shift),
            cam_xmat=data.cam_xmat.at[cams].set(turned.reshape(data.cam_xmat[cams].shape)))
        rgb = render.render(view.params, self.render_scene, data).rgb
        key = jax.random.key(0) if key is None else key
        noisy = corruptions.corrupt(rgb[AGENTVIEW], view.noise_kind, view.noise_level, key)
        return rgb.at[AGENTVIEW].set(noisy)

    def default_view(self) -> View:
        return default_view(self.params)

    def of_episode(self, qpos_seq, present, frames_per_call: int = 32) -> np.ndarray:
        """A recorded episode (qpos_seq [T, nq]; present [MAX_OBJECTS], its presence: the
        task's layouts.presence, perturb.episode_presence with distractors) -> uint8
        [T, cameras, S, S, 3], what a pixel policy saw at each step."""
        qpos_seq = np.asarray(qpos_seq, np.float32)
        present = jnp.asarray(present) > 0
        if qpos_seq.ndim != 2 or qpos_seq.shape[1] != self.home_qpos.shape[0]:
            raise ValueError(f"qpos_seq must be [T, {self.home_qpos.shape[0]}], got "
                             f"{qpos_seq.shape}")
        render_many = self._render_frames
        out = []
        for start in range(0, len(qpos_seq), frames_per_call):  # bounded device memory
            chunk = qpos_seq[start:start + frames_per_call]
            padded = np.concatenate([chunk, np.repeat(chunk[-1:], frames_per_call - len(chunk),
                                                      axis=0)])
            out.append(np.asarray(render_many(padded, present))[:len(chunk)])
        return np.concatenate(out)

    @functools.cached_property
    def _render_frames(self):  # qpos [N, nq], present [MAX_OBJECTS] -> [N, cameras, S, S, 3]
        return jax.jit(jax.vmap(lambda q, present: self.of_qpos(self._hide(q, present)),
                                in_axes=(0, None)))

    def _hide_absent(self, qpos, object_state):
        return self._hide(qpos, embodiment.object_mask(object_state))

    def _hide(self, qpos, present):
        for slot, fa in enumerate(self.free_qpos):
            if fa >= 0:
                qpos = qpos.at[fa + 2].set(jnp.where(present[slot], qpos[fa + 2], _PARKED_Z))
        return qpos

    def of_data(self, data, object_state, view: View = None, key=None):
        """One env's mjx.Data and its observation's object_state -> uint8 [cameras, S, S, 3]
        (as a View changes them, if given)."""
        return self.of_qpos(self._hide_absent(jnp.asarray(data.qpos), object_state), view, key)

    def qpos(self, joint_state, state, object_state):
        """One step's rows (joint_state [7], raw state [8], object_state [MAX_OBJECTS, F]) ->
        qpos [nq] of this scene."""
        qpos = jnp.asarray(self.home_qpos)
        qpos = qpos.at[self.arm_qpos].set(joint_state)
        qpos = qpos.at[self.finger_qpos].set(state[6:8])
        present = embodiment.object_mask(object_state)
        for slot, (fa, ja) in enumerate(zip(self.free_qpos, self.joint_qpos)):
            row = object_state[slot]
            if fa >= 0:
                qpos = qpos.at[fa:fa + 7].set(jnp.where(present[slot], row[:7], qpos[fa:fa + 7]))
            if ja >= 0:
                qpos = qpos.at[ja].set(jnp.where(present[slot], row[7], qpos[ja]))
        return self._hide_absent(qpos, object_state)

    def of_rows(self, joint_state, state, object_state):
        """The images of one dataset step (see qpos) -> uint8 [cameras, S, S, 3]."""
        return self.of_qpos(self.qpos(joint_state, state, object_state))


def images_of_blocks(cameras, counts, joint_state, state, object_state):
    """A batch of dataset steps in blocks of one scene each -> uint8 [B, cameras, S, S, 3].

    cameras: a tuple of Cameras of one image size; counts: rows of each, in order (sum B). Each
    row renders once, in its block's scene (a per-row switch over scenes would, under vmap, run
    every scene's renderer on every row)."""
    if len(counts) != len(cameras) or sum(counts) != joint_state.shape[0]:
        raise ValueError(f"counts {tuple(counts)} must give a row count per camera set "
                         f"({len(cameras)}) and sum to the batch ({joint_state.shape[0]})")
    out, start = [], 0
    for cams, n in zip(cameras, counts):
        if n:
            rows = slice(start, start + n)
            out.append(jax.vmap(cams.of_rows)(joint_state[rows], state[rows], object_state[rows]))
            start += n
    return jnp.concatenate(out)
