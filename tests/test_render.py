"""The JAX ray caster (sim/render.py) against mujoco.Renderer, its determinism and per-env
parameters, and the wrist camera's neutrality for physics."""
import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from bench import render as render_bench
from freqfm_jax.sim import perturb, render, robot, world

SCENES = ("kitchen_table", "kitchen_goal", "living_room_floor")
CULLED_SCENES = ("kitchen_table",)  # the default (culled) render against the unculled one
SIZE = 128
SEGMENTATION_AGREEMENT = 0.95  # fraction of pixels with mujoco.Renderer's geom id
# Mean absolute RGB difference (0-255): Lambert shading against MuJoCo's OpenGL lighting, which
# adds specular highlights, attenuates differently and casts shadows from every light (measured:
# 22 to 41, the worst on close-ups of the bright table, where our Lambert saturates).
COLOUR_TOLERANCE = 45.0
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _states(scene, rng):
    """qpos [3, nq]: the home pose, then two states after 0.4 s of random joint targets each."""
    return render_bench.arm_states(scene, 3, rng, amplitude=0.4)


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


def _poses_and_params(scene, qpos_seq):
    """Poses [E, ...] of the states, then the first moved state again seen from a moved
    agentview camera (the robustness suite's farthest) under a turned overhead light; params
    [E, ...] to match."""
    model = world.build_model(scene)
    rscene = render.RenderScene.from_model(model, width=SIZE, height=SIZE)
    params = render.default_params(model, rscene)
    data = mujoco.MjData(model)
    poses = []
    for qpos in list(qpos_seq) + [qpos_seq[1]]:
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        poses.append(render.Poses.of(data))
    pos, mat = perturb.camera_pose(scene, np.random.default_rng(0), level=5)
    agentview = rscene.camera_ids[render.DEFAULT_CAMERAS.index(world.AGENTVIEW_CAMERA)]
    poses[-1].cam_xpos[agentview], poses[-1].cam_xmat[agentview] = pos, mat
    poses = jax.tree_util.tree_map(lambda *x: np.stack(x), *poses)
    params = jax.tree_util.tree_map(lambda x: jnp.stack([x] * len(poses.geom_xpos)), params)
    turned = jnp.array([0.0, -np.sin(np.pi / 4), -np.cos(np.pi / 4)], jnp.float32)
    params = params.replace(light_dir=params.light_dir.at[-1, 0].set(turned))
    return rscene, params, poses


@pytest.fixture(scope="module")
def renders():
    """Per scene: the states' qpos [3, nq] (`_states`) and, for those and one more view
    (`_poses_and_params`), the unculled render's rgb and segmentation; for CULLED_SCENES also
    the default (culled) render's, its overflow [E, C] and its tiles' over-limit flags [E, C,
    tiles]."""
    rng = np.random.default_rng(0)
    out = {}
    for scene in SCENES:
        qpos = _states(scene, rng)
        rscene, params, poses = _poses_and_params(scene, qpos)
        exact = jax.jit(jax.vmap(lambda p, d: render.render(p, rscene.replace(cull=False), d)))(
            params, poses)
        out[scene] = dict(qpos=qpos, exact_rgb=np.asarray(exact.rgb),
                          exact_seg=np.asarray(exact.segmentation))
        if scene in CULLED_SCENES:
            # One program for the images, overflow and the tiles' candidate counts.
            rgb, seg, over, camera, shadow = jax.jit(jax.vmap(
                lambda p, d: render._render_all(p, rscene, d)))(params, poses)
            out[scene].update(rgb=np.asarray(rgb), seg=np.asarray(seg), overflow=np.asarray(over),
                              over_limits=np.asarray(jax.vmap(jax.vmap(functools.partial(
                                  render._over, rscene)))(camera, shadow)))
    return out


def test_images_agree_with_mujoco_renderer(tmp_path, renders):
    reference = _mujoco_reference(tmp_path, {scene: renders[scene]["qpos"] for scene in SCENES})
    failures = []
    for scene in SCENES:
        rgb, seg = renders[scene]["exact_rgb"], renders[scene]["exact_seg"]
        ref_rgb, ref_seg = reference[scene + "/rgb"], reference[scene + "/seg"]
        for state in range(len(renders[scene]["qpos"])):
            for c, camera in enumerate(render.DEFAULT_CAMERAS):
                agree = float(np.mean(seg[state, c] == ref_seg[state, c]))
                error = float(np.abs(rgb[state, c].astype(int) - ref_rgb[state, c]).mean())
                print(f"{scene} state {state} {camera}: segmentation {100 * agree:.2f}% "
                      f"colour error {error:.1f}")
                if agree < SEGMENTATION_AGREEMENT or error > COLOUR_TOLERANCE:
                    failures.append((scene, state, camera, agree, error))
    assert not failures, failures


def test_culled_images_are_the_unculled_ones(renders):
    """Home, two moved arms and a moved camera under a turned light, both cameras: every tile
    within its limits or in the pool (which some take), the same geom at every pixel, colours
    within 1 of 255."""
    pooled = 0
    for scene in CULLED_SCENES:
        r = renders[scene]
        assert r["rgb"].shape == (4, 2, SIZE, SIZE, 3)
        assert np.all(r["overflow"] == 0), (scene, r["overflow"])
        mismatch = r["seg"] != r["exact_seg"]
        assert not mismatch.any(), (scene, np.argwhere(mismatch)[:5])
        colour = np.abs(r["rgb"].astype(int) - r["exact_rgb"]).max()
        assert colour <= 1, (scene, colour)
        assert len(np.unique(r["seg"][-1, 0])) > 10  # the moved camera sees the scene
        pooled += r["over_limits"].sum()
    assert pooled > 0


def test_tiles_within_the_limits_are_exact_and_overflow_counts_the_others():
    """A second scene at 32 x 32 under limits of two geoms per type and no pool: every tile
    that candidate_counts keeps within them draws the unculled pixels, and overflow counts the
    others (a few, some drawn wrong)."""
    scene_name, size, tile = "living_room_floor", 32, render.TILE
    model = world.build_model(scene_name)
    data = mujoco.MjData(model)
    data.qpos[:] = _states(scene_name, np.random.default_rng(1))[1]
    mujoco.mj_forward(model, data)
    poses = render.Poses.of(data)
    scene = render.RenderScene.from_model(model, width=size, height=size, rows_per_chunk=size,
                                          cull=True, candidates=2, shadow_candidates=2, pool=0)
    params = render.default_params(model, scene)
    camera, shadow = jax.jit(render.candidate_counts)(params, scene, poses)
    assert camera.shape == (2, 16, 2) and shadow.shape == (2, 1, 16, 2)  # capsules, boxes
    over = (np.asarray(camera) > 2).any(-1) | (np.asarray(shadow) > 2).any((1, 3))  # [C, tiles]
    frames, overflow = jax.jit(lambda p, d: (render.render(p, scene, d),
                                             render.overflow(p, scene, d)))(params, poses)
    np.testing.assert_array_equal(np.asarray(overflow), over.sum(-1))
    exact = jax.jit(render.render)(params, scene.replace(cull=False), poses)
    in_tiles = lambda x: np.asarray(x).reshape(2, size // tile, tile, size // tile, tile, -1  # noqa
                                               ).swapaxes(2, 3).reshape(2, over.shape[1], -1)
    differs = np.any(in_tiles(frames.segmentation) != in_tiles(exact.segmentation), axis=-1)
    colour = np.abs(in_tiles(frames.rgb).astype(int) - in_tiles(exact.rgb)).max(-1)  # [C, tiles]
    assert 0 < over.sum() < over.size and differs.any()
    assert not differs[~over].any() and colour[~over].max() <= 1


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
    with pytest.raises(ValueError, match="tile 8 must divide width 100"):
        render.RenderScene.from_model(model, width=100, cull=True)
    assert not render.RenderScene.from_model(model, width=100).cull  # the default: where it fits
    assert not render.RenderScene.from_model(model, width=32, height=32).cull  # too small
    for bad in (0, (8, 8)):
        with pytest.raises(ValueError, match="candidates must be"):
            render.RenderScene.from_model(model, candidates=bad)
    cylinder = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="cylinder" size="0.1 0.1"/>'
        '<camera name="c" pos="0 0 1"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="CYLINDER"):
        render.RenderScene.from_model(cylinder, cameras=("c",))
