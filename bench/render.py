"""Frames per second of the JAX ray caster (freqfm_jax/sim/render.py): N envs, each from both of
LIBERO's cameras, in one jitted vmap over the envs' (here identical) kinematics.

    python bench/render.py --envs 1 4 16 --size 128 [--shadow-lights 0 1] [--cull on off]
    python bench/render.py --limits [--size 128] [--states 16]
    MUJOCO_GL=osmesa python bench/render.py --side-by-side docs/render_side_by_side.png

A frame is one camera's image of one env; the table reports envs x cameras / step time, culled
(the default) and unculled (RenderScene cull=False). --limits checks the culling limits
(render.CANDIDATES, SHADOW_CANDIDATES, POOL) on every registry scene: its tasks' initial
states, the home pose and random arm poses, also seen from the robustness suite's moved
cameras and under its turned lights; it reports the most candidates a tile met, the most
tiles of an image over the limits (the pool takes up to render.POOL) and the images drawn
wrong (overflow > 0; must be 0). --side-by-side writes ours next to mujoco.Renderer's for
every camera, for a human to look at.
"""
import argparse
import itertools
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from bench import common  # noqa: E402
from freqfm_jax.sim import perturb, render, robot, scenes, tasks, viewer, world  # noqa: E402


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


def arm_states(scene_name, states, rng, amplitude=1.0):
    """qpos [states, nq]: the home pose, then poses after 0.4 s of random joint targets each (up
    to `amplitude` rad off home) and random finger openings (tests/test_render.py's too)."""
    model = world.build_model(scene_name)
    idx = world.robot_indices(scene_name)
    data = mujoco.MjData(model)
    data.qpos[:] = world.home_qpos(model)
    data.ctrl[idx.arm_actuators] = robot.HOME_QPOS
    data.ctrl[idx.finger_actuators] = robot.GRIPPER_OPEN
    mujoco.mj_forward(model, data)
    out = [data.qpos.copy()]
    for _ in range(states - 1):
        data.ctrl[idx.arm_actuators] = robot.HOME_QPOS + rng.uniform(-amplitude, amplitude, 7)
        data.ctrl[idx.finger_actuators] = robot.GRIPPER_OPEN * rng.uniform(0.0, 1.0)
        for _ in range(40):
            mujoco.mj_step(model, data)
        out.append(data.qpos.copy())
    return np.stack(out)


def limits(size, states, shadow_lights, tile):
    """The culling limits on every registry scene (see the module docstring)."""
    rows = []
    for scene_name, shadows in itertools.product(scenes.SCENES, shadow_lights):
        model = world.build_model(scene_name)
        ids = [t.id for t in tasks.tasks_of_scene(scene_name)]
        qpos = np.concatenate([
            perturb.registry_qpos(scene_name, ids, [int(tasks.seeds(i, "test", 1)[0])
                                                    for i in ids]),
            arm_states(scene_name, states, np.random.default_rng(0))])
        rscene = render.RenderScene.from_model(model, width=size, height=size,
                                               shadow_lights=shadows, tile=tile)
        data = mujoco.MjData(model)
        poses = []
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            poses.append(render.Poses.of(data))
        base = render.default_params(model, rscene)
        cases = [(p, base) for p in poses]
        cams = list(rscene.camera_ids)
        for family in ("camera", "light"):
            for level in range(1, 6):
                view = perturb.image_views(scene_name, family, level, [0, 1])
                for s in range(2):
                    for p in (poses[0], poses[len(ids) + 1]):  # a task's start, a moved arm
                        xpos, xmat = p.cam_xpos.copy(), p.cam_xmat.copy()
                        xpos[cams] += view.camera_shift[s]
                        xmat[cams] = view.camera_turn[s] @ xmat[cams]
                        cases.append((p.replace(cam_xpos=xpos, cam_xmat=xmat),
                                      jax.tree_util.tree_map(lambda x: x[s], view.params)))
        stack = lambda *x: np.stack([np.asarray(v, np.float32) for v in x])  # noqa: E731
        batch = jax.tree_util.tree_map(stack, *[c[0] for c in cases])
        params = jax.tree_util.tree_map(stack, *[c[1] for c in cases])
        counts = jax.jit(jax.vmap(render.candidate_counts, in_axes=(0, None, 0)))
        camera, shadow = (np.asarray(x) for x in counts(params, rscene, batch))
        kinds = [k for k in render.GEOM_TYPES if getattr(rscene, k + "_geoms").shape[0]]
        limit = lambda lims: np.array([lims[render.GEOM_TYPES.index(k)] for k in kinds])  # noqa
        over = ((camera > limit(rscene.candidates)).any(-1)
                | (shadow > limit(rscene.shadow_candidates)).any((2, 4))).sum(-1)  # [B, C]
        worst = lambda x: "/".join(str(int(v)) for v in x.reshape(-1, len(kinds)).max(0))  # noqa
        rows.append((scene_name, shadows, len(cases), "/".join(kinds), worst(camera),
                     worst(shadow) if shadows else "-", int(over.max()), rscene.pool,
                     int((over > rscene.pool).sum())))
    common.print_table(
        f"Culling limits at {size}x{size}: camera {render.CANDIDATES}, shadow "
        f"{render.SHADOW_CANDIDATES} candidates (sphere/capsule/box), tile {tile}",
        ["scene", "shadow lights", "cases", "types", "most camera candidates", "most shadow candidates",
         "most tiles over the limits", "pool", "images with overflow"], rows)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="kitchen_table")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--rows-per-chunk", type=int, default=16)
    parser.add_argument("--tile", type=int, default=render.TILE, help="culling tile, pixels")
    parser.add_argument("--shadow-lights", type=int, nargs="+", default=[1])
    parser.add_argument("--cull", nargs="+", choices=("on", "off"), default=["on", "off"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--side-by-side", metavar="PNG")
    parser.add_argument("--limits", action="store_true")
    parser.add_argument("--states", type=int, default=16, help="--limits: arm poses a scene")
    args = parser.parse_args()
    if args.side_by_side:
        side_by_side(args.scene, args.size, args.side_by_side)
        return
    if args.limits:
        limits(args.size, args.states, args.shadow_lights, args.tile)
        return

    model = world.build_model(args.scene)
    poses = render.Poses.of(_home(model))
    rows = []
    for shadows in args.shadow_lights:
        for cull in args.cull:
            scene = render.RenderScene.from_model(model, width=args.size, height=args.size,
                                                  rows_per_chunk=args.rows_per_chunk,
                                                  shadow_lights=shadows, cull=cull == "on",
                                                  tile=args.tile)
            params = render.default_params(model, scene)
            step = jax.jit(jax.vmap(render.render, in_axes=(None, None, 0)))
            for n in args.envs:
                batch = jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (n,) + x.shape),
                                               poses)
                seconds, _ = common.time_fn(step, params, scene, batch, warmup=1,
                                            repeats=args.repeats)
                frames = n * len(scene.camera_ids)
                rows.append((n, f"{args.size}x{args.size}", scene.shadow_lights, cull,
                             f"{seconds * 1e3:.1f}", f"{frames / seconds:.1f}"))
    common.print_table(f"JAX ray caster, {args.scene}, cameras {render.DEFAULT_CAMERAS}",
                       ["envs", "image", "shadow lights", "cull", "step ms", "frames/s"], rows)


if __name__ == "__main__":
    main()
