"""The viewer writes a GIF of a recorded qpos sequence (skips cleanly without OpenGL)."""
import numpy as np
import pytest

from freqfm_jax.sim import robot, viewer, world


def test_render_episode_writes_gif(tmp_path):
    model = world.build_model("empty")
    qpos = np.stack([world.home_qpos(model)] * 4)
    idx = world.robot_indices("empty")
    qpos[:, idx.arm_qpos[0]] = np.linspace(0.0, 0.4, 4)  # sweep joint 1
    path = str(tmp_path / "episode.gif")
    try:
        viewer.render_episode(model, qpos, path, fps=20, size=(64, 48))
    except RuntimeError as e:
        pytest.skip(f"no OpenGL for mujoco.Renderer: {e}")
    from PIL import Image

    with Image.open(path) as im:
        assert im.size == (64, 48)
        assert im.n_frames == 4
    frames = viewer.render_frames(model, qpos, size=(64, 48))
    assert frames.shape == (4, 48, 64, 3) and frames.dtype == np.uint8
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).sum() > 0  # the arm moved
    assert robot.EEF_SITE == "robot/eef"


def test_render_rejects_bad_shapes():
    model = world.build_model("empty")
    with pytest.raises(ValueError):
        viewer.render_frames(model, np.zeros((3, model.nq + 1)))
    with pytest.raises(ValueError):
        viewer.write_video(np.zeros((1, 4, 4, 3), np.uint8), "x.avi")
