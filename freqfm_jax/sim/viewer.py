"""Render a recorded episode (qpos sequence) to GIF / MP4 with mujoco.Renderer on the CPU.

MuJoCo picks its GL backend when it is first imported, from MUJOCO_GL; `freqfm_jax.sim` sets
MUJOCO_GL=egl if nothing chose one yet. If no GL context can be made, `render_episode` raises a
RuntimeError saying so (set MUJOCO_GL=osmesa for software rendering).
"""
import os

import mujoco
import numpy as np

from freqfm_jax.sim import world


def make_renderer(model: mujoco.MjModel, size=(256, 256)) -> mujoco.Renderer:
    """A mujoco.Renderer of `size` (width, height); RuntimeError if no GL backend works."""
    width, height = int(size[0]), int(size[1])
    if width <= 0 or height <= 0:
        raise ValueError(f"size must be positive (width, height), got {size}")
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # GL missing / no display: one clear error for callers and tests
        raise RuntimeError(
            f"no OpenGL context for mujoco.Renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
            f"{type(e).__name__}: {e}. Install EGL (libegl1) or OSMesa (libosmesa6) and set "
            "MUJOCO_GL=egl or MUJOCO_GL=osmesa before importing mujoco.") from e


def render_frames(model: mujoco.MjModel, qpos_seq, camera=None, size=(256, 256)) -> np.ndarray:
    """qpos_seq [T, nq] -> uint8 frames [T, height, width, 3] (camera: name or id; default
    world.AGENTVIEW_CAMERA when the model has it, else the free camera)."""
    qpos_seq = np.asarray(qpos_seq, dtype=np.float64)
    if qpos_seq.ndim != 2 or qpos_seq.shape[1] != model.nq:
        raise ValueError(f"qpos_seq must be [T, nq={model.nq}], got {qpos_seq.shape}")
    if camera is None and mujoco.mj_name2id(
            model, mujoco.mjtObj.mjOBJ_CAMERA, world.AGENTVIEW_CAMERA) >= 0:
        camera = world.AGENTVIEW_CAMERA
    renderer = make_renderer(model, size)
    data = mujoco.MjData(model)
    frames = []
    try:
        for qpos in qpos_seq:
            data.qpos[:] = np.nan_to_num(qpos)
            mujoco.mj_forward(model, data)
            if camera is None:
                renderer.update_scene(data)
            else:
                renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames)


def render_reference(model: mujoco.MjModel, qpos_seq, cameras, size=(128, 128)):
    """mujoco.Renderer's images of each qpos from each camera, for comparison with
    sim/render.py: (rgb [T, C, H, W, 3] uint8, geom ids [T, C, H, W] int32, -1 where no geom).
    Sites are hidden: they are markers, not part of the world a camera sees."""
    qpos_seq = np.asarray(qpos_seq, dtype=np.float64)
    renderer = make_renderer(model, size)
    data = mujoco.MjData(model)
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0
    rgb, seg = [], []
    try:
        for qpos in qpos_seq:
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            for camera in cameras:
                renderer.disable_segmentation_rendering()
                renderer.update_scene(data, camera=camera, scene_option=option)
                rgb.append(renderer.render().copy())
                renderer.enable_segmentation_rendering()
                renderer.update_scene(data, camera=camera, scene_option=option)
                ids = renderer.render().copy()
                seg.append(np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1))
    finally:
        renderer.close()
    shape = (len(qpos_seq), len(cameras))
    return (np.stack(rgb).reshape(shape + rgb[0].shape),
            np.stack(seg).astype(np.int32).reshape(shape + seg[0].shape))


def write_video(frames, path: str, fps: int = 20) -> str:
    """frames [T, H, W, 3] uint8 -> GIF (Pillow) or MP4 (imageio, if installed) at `path`."""
    path = str(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:],
                       duration=max(1, int(round(1000.0 / fps))), loop=0)
    elif ext == ".mp4":
        try:
            import imageio.v2 as imageio
        except ImportError as e:
            raise RuntimeError("MP4 output needs imageio[ffmpeg]; write a .gif instead") from e
        imageio.mimwrite(path, list(frames), fps=fps)
    else:
        raise ValueError(f"video path must end in .gif or .mp4, got {path!r}")
    return path


def render_episode(model: mujoco.MjModel, qpos_seq, path: str, fps: int = 20, camera=None,
                   size=(256, 256)) -> str:
    """Render qpos_seq [T, nq] from `camera` and write it to `path` (.gif / .mp4); returns path."""
    return write_video(render_frames(model, qpos_seq, camera=camera, size=size), path, fps=fps)
