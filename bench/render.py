"""Frames per second of the JAX ray caster (freqfm_jax/sim/render.py): N envs, each from both of
LIBERO's cameras, in one jitted vmap over the envs' (here identical) kinematics.

    python bench/render.py --envs 1 4 16 --size 128 [--shadow-lights 0 1] [--scene kitchen_table]
    MUJOCO_GL=osmesa python bench/render.py --side-by-side docs/render_side_by_side.png

A frame is one camera's image of one env; the table reports envs x cameras / step time.
--side-by-side writes ours next to mujoco.Renderer's for every camera, for a human to look at.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from bench import common  # noqa: E402
from freqfm_jax.sim import render, viewer, world  # noqa: E402


def _home(model):
    data = mujoco.MjData(model)
    data.qpos[:] = world.home_qpos(model)
    mujoco.mj_forward(model, data)
    return data


def side_by_side(scene_name, size, path):
    """ours | mujoco.Renderer, one row per camera, 2x enlarged, as a PNG."""
    from PIL import Image

    model = world.build_model(scene_name)
    data = _home(model)
    scene = render.RenderScene.from_model(model, width=size, height=size)
    ours = jax.jit(render.render)(render.default_params(model, scene), scene,
                                  render.Poses.of(data))
    theirs, _ = viewer.render_reference(model, data.qpos[None], render.DEFAULT_CAMERAS,
                                        size=(size, size))
    rows = [np.concatenate([np.asarray(ours.rgb[c]), theirs[0, c]], axis=1)
            for c in range(len(render.DEFAULT_CAMERAS))]
    image = Image.fromarray(np.concatenate(rows, axis=0))
    image.resize((image.width * 2, image.height * 2), Image.NEAREST).save(path)
    print(f"wrote {path}: left ours, right mujoco.Renderer; rows {render.DEFAULT_CAMERAS}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="kitchen_table")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--rows-per-chunk", type=int, default=16)
    parser.add_argument("--shadow-lights", type=int, nargs="+", default=[1])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--side-by-side", metavar="PNG")
    args = parser.parse_args()
    if args.side_by_side:
        side_by_side(args.scene, args.size, args.side_by_side)
        return

    model = world.build_model(args.scene)
    poses = render.Poses.of(_home(model))
    rows = []
    for shadows in args.shadow_lights:
        scene = render.RenderScene.from_model(model, width=args.size, height=args.size,
                                              rows_per_chunk=args.rows_per_chunk,
                                              shadow_lights=shadows)
        params = render.default_params(model, scene)
        step = jax.jit(jax.vmap(render.render, in_axes=(None, None, 0)))
        for n in args.envs:
            batch = jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (n,) + x.shape), poses)
            seconds, _ = common.time_fn(step, params, scene, batch, warmup=1,
                                        repeats=args.repeats)
            frames = n * len(scene.camera_ids)
            rows.append((n, f"{args.size}x{args.size}", scene.shadow_lights,
                         f"{seconds * 1e3:.1f}", f"{frames / seconds:.1f}"))
    common.print_table(f"JAX ray caster, {args.scene}, cameras {render.DEFAULT_CAMERAS}",
                       ["envs", "image", "shadow lights", "step ms", "frames/s"], rows)


if __name__ == "__main__":
    main()
