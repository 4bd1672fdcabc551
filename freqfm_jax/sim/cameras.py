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
hold only the task's objects). So training renders the demonstrations' images without storing a
single pixel. Fixed geoms (table,
walls, racks) come from the model; the images are those the rollouts see at the same state.
"""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from freqfm_jax import embodiment
from freqfm_jax.sim import render, scenes, world

_PARKED_Z = -10.0  # m: where an absent object's free body goes (below the floor, out of view)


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

    def of_qpos(self, qpos):
        """qpos [nq] -> uint8 [cameras, S, S, 3] (kinematics, camera poses, ray casting)."""
        data = mjx.make_data(self.mjx_model).replace(qpos=qpos)
        data = mjx.camlight(self.mjx_model, mjx.kinematics(self.mjx_model, data))
        return render.render(self.params, self.render_scene, data).rgb

    def _hide_absent(self, qpos, object_state):
        present = embodiment.object_mask(object_state)
        for slot, fa in enumerate(self.free_qpos):
            if fa >= 0:
                qpos = qpos.at[fa + 2].set(jnp.where(present[slot], qpos[fa + 2], _PARKED_Z))
        return qpos

    def of_data(self, data, object_state):
        """One env's mjx.Data and its observation's object_state -> uint8 [cameras, S, S, 3]."""
        return self.of_qpos(self._hide_absent(jnp.asarray(data.qpos), object_state))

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


def images_of_rows(cameras, scene_index, joint_state, state, object_state):
    """A batch of dataset steps from several scenes -> uint8 [B, cameras, S, S, 3].

    cameras: a tuple of Cameras of one image size; scene_index int32 [B] into it. Under vmap a
    lax.switch runs every branch, so each row costs one render per scene (few scenes per suite
    selection; sorting a batch by scene would remove the factor)."""
    branches = [c.of_rows for c in cameras]

    def one(i, j, s, o):
        if len(branches) == 1:
            return branches[0](j, s, o)
        return jax.lax.switch(i, branches, j, s, o)

    return jax.vmap(one)(scene_index, joint_state, state, object_state)
