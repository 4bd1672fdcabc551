"""The JAX ray caster (sim/render.py) against mujoco.Renderer, its determinism and per-env
parameters, and the wrist camera's neutrality for physics."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from freqfm_jax.sim import render, robot, world

SCENES = ("kitchen_table", "kitchen_goal", "living_room_floor")
SIZE = 128
SEGMENTATION_AGREEMENT = 0.95  # fraction of pixels with mujoco.Renderer's geom id
# Mean absolute RGB difference (0-255): Lambert shading against MuJoCo's OpenGL lighting, which
# adds specular highlights, attenuates differently and casts shadows from every light (measured:
# 22 to 41, the worst on close-ups of the bright table, where our Lambert saturates).
COLOUR_TOLERANCE = 45.0
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _states(scene, rng):
    """qpos [3, nq]: the home pose, then two states after 0.4 s of random joint targets each."""
    model = world.build_model(scene)
    idx = world.robot_indices(scene)
    data = mujoco.MjData(model)
    data.qpos[:] = world.home_qpos(model)
    data.ctrl[idx.arm_actuators] = robot.HOME_QPOS
    data.ctrl[idx.finger_actuators] = robot.GRIPPER_OPEN
    mujoco.mj_forward(model, data)
    states = [data.qpos.copy()]
    for _ in range(2):
        data.ctrl[idx.arm_actuators] = robot.HOME_QPOS + rng.uniform(-0.4, 0.4, 7)
        data.ctrl[idx.finger_actuators] = robot.GRIPPER_OPEN * rng.uniform(0.0, 1.0)
        for _ in range(40):
            mujoco.mj_step(model, data)
        states.append(data.qpos.copy())
    return np.stack(states)


def _mujoco_reference(tmp_path, qpos_by_scene):
    """mujoco.Renderer's (rgb, geom ids) per scene, rendered in a subprocess: MuJoCo fixes its GL
    backend at import, and this process imported it for EGL."""
    inputs, outputs = tmp_path / "qpos.npz", tmp_path / "reference.npz"
    np.savez(inputs, **qpos_by_scene)
    script = (
        "import sys, numpy as np\n"
        "from freqfm_jax.sim import render, viewer, world\n"
        "qpos = np.load(sys.argv[1]); out = {}\n"
        "for scene in qpos.files:\n"
        "    rgb, seg = viewer.render_reference(world.build_model(scene), qpos[scene],\n"
        f"        render.DEFAULT_CAMERAS, size=({SIZE}, {SIZE}))\n"
        "    out[scene + '/rgb'], out[scene + '/seg'] = rgb, seg\n"
        "np.savez(sys.argv[2], **out)\n")
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa",
               PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", script, str(inputs), str(outputs)], env=env,
                          capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        pytest.fail("mujoco.Renderer with MUJOCO_GL=osmesa failed (is libosmesa6 installed? "
                    f"apt-get install -y libosmesa6):\n{proc.stderr[-3000:]}")
    return np.load(outputs)


def _ours(scene, qpos_seq):
    model = world.build_model(scene)
    rscene = render.RenderScene.from_model(model, width=SIZE, height=SIZE)
    params = render.default_params(model, rscene)
    data = mujoco.MjData(model)
    poses = []
    for qpos in qpos_seq:
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        poses.append(render.Poses.of(data))
    poses = jax.tree_util.tree_map(lambda *x: np.stack(x), *poses)
    frames = jax.jit(jax.vmap(render.render, in_axes=(None, None, 0)))(params, rscene, poses)
    return np.asarray(frames.rgb), np.asarray(frames.segmentation)


def test_images_agree_with_mujoco_renderer(tmp_path):
    rng = np.random.default_rng(0)
    qpos = {scene: _states(scene, rng) for scene in SCENES}
    reference = _mujoco_reference(tmp_path, qpos)
    failures = []
    for scene in SCENES:
        rgb, seg = _ours(scene, qpos[scene])
        ref_rgb, ref_seg = reference[scene + "/rgb"], reference[scene + "/seg"]
        for state in range(len(qpos[scene])):
            for c, camera in enumerate(render.DEFAULT_CAMERAS):
                agree = float(np.mean(seg[state, c] == ref_seg[state, c]))
                error = float(np.abs(rgb[state, c].astype(int) - ref_rgb[state, c]).mean())
                print(f"{scene} state {state} {camera}: segmentation {100 * agree:.2f}% "
                      f"colour error {error:.1f}")
                if agree < SEGMENTATION_AGREEMENT or error > COLOUR_TOLERANCE:
                    failures.append((scene, state, camera, agree, error))
    assert not failures, failures


def test_same_state_gives_bit_identical_images_and_params_vary_per_env():
    model = world.build_model("kitchen_table")
    rscene = render.RenderScene.from_model(model, width=32, height=32)
    params = render.default_params(model, rscene)
    data = mujoco.MjData(model)
    data.qpos[:] = world.home_qpos(model)
    mujoco.mj_forward(model, data)
    poses = render.Poses.of(data)
    first = jax.jit(render.render)(params, rscene, poses)
    second = jax.jit(lambda p, s, d: render.render(p, s, d))(params, rscene, poses)
    assert first.rgb.dtype == jnp.uint8 and first.rgb.shape == (2, 32, 32, 3)
    assert first.segmentation.dtype == jnp.int32 and first.segmentation.shape == (2, 32, 32)
    np.testing.assert_array_equal(np.asarray(first.rgb), np.asarray(second.rgb))
    np.testing.assert_array_equal(np.asarray(first.segmentation), np.asarray(second.segmentation))

    # Two envs, one with a green table: only the table's pixels change colour.
    both = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), params)
    both = both.replace(table_rgb=both.table_rgb.at[1].set(jnp.array([0.0, 1.0, 0.0])))
    frames = jax.jit(jax.vmap(render.render, in_axes=(0, None, None)))(both, rscene, poses)
    np.testing.assert_array_equal(np.asarray(frames.rgb[0]), np.asarray(first.rgb))
    table = np.asarray(rscene.is_table)[np.maximum(np.asarray(first.segmentation), 0)] & (
        np.asarray(first.segmentation) >= 0)
    assert table.any()
    changed = np.any(np.asarray(frames.rgb[1]) != np.asarray(first.rgb), axis=-1)
    assert np.array_equal(changed, table & changed) and changed.sum() > 0.5 * table.sum()


def test_wrist_camera_changes_no_physics():
    """The same world without the camera steps to bit-identical qpos and qvel."""
    scene = "kitchen_table"
    xml = world.model_xml(scene)
    start = xml.index(f'<camera name="{robot.WRIST_CAMERA}"')
    without = xml[:start] + xml[xml.index("/>", start) + 2:]
    models = [mujoco.MjModel.from_xml_string(x) for x in (xml, without)]
    assert models[0].ncam == models[1].ncam + 1
    np.testing.assert_array_equal(models[0].body_mass, models[1].body_mass)
    rng = np.random.default_rng(1)
    ctrl = robot.HOME_QPOS + rng.uniform(-0.5, 0.5, (60, 7))
    trajectories = []
    for model in models:
        idx = world.robot_indices(scene)
        data = mujoco.MjData(model)
        data.qpos[:] = world.home_qpos(model)
        out = []
        for target in ctrl:
            data.ctrl[idx.arm_actuators] = target
            mujoco.mj_step(model, data)
            out.append(np.concatenate([data.qpos, data.qvel]))
        trajectories.append(np.stack(out))
    np.testing.assert_array_equal(trajectories[0], trajectories[1])


def test_unsupported_geoms_and_bad_sizes_are_refused():
    model = world.build_model("kitchen_table")
    with pytest.raises(ValueError, match="rows_per_chunk"):
        render.RenderScene.from_model(model, height=100, rows_per_chunk=16)
    with pytest.raises(ValueError, match="no camera"):
        render.RenderScene.from_model(model, cameras=("nope",))
    cylinder = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="cylinder" size="0.1 0.1"/>'
        '<camera name="c" pos="0 0 1"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="CYLINDER"):
        render.RenderScene.from_model(cylinder, cameras=("c",))
