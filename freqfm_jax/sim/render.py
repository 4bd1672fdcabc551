"""Camera images of the MJX world in JAX: a ray caster that runs inside jitted, batched rollouts
(docs/design.md §5, Rendering).

    scene = render.RenderScene.from_model(model)             # static: geoms, cameras, image size
    params = render.default_params(model, scene)             # a pytree: vary it per env
    frames = render.render(params, scene, data)              # one env's mjx.Data
    frames.rgb            # [cameras, H, W, 3] uint8
    frames.segmentation   # [cameras, H, W] int32 geom id, -1 for background
    jax.vmap(render.render, in_axes=(None, None, 0))(params, scene, batched_data)

Every scene is built from boxes, capsules, spheres and planes, so each pixel's ray is intersected
analytically with visible geoms, in the geom's frame. The nearest hit gives the geom id and
the surface normal, shaded by Lambert's law with the model's lights (directional or spot), a
headlight along the view and ambient light, and, optionally, shadow rays towards the first lights.
Culling (`RenderScene.cull`, on for images of 64 x 64 and more): each tile of 8 x 8 pixels tests
the planes and a few candidates of each other type, the geoms whose extent meets its frustum
(shadow rays: that can block them), and the tiles that meet more are cast again against every
geom; `overflow` says whether an image needed more such tiles than the scene allows
(`candidate_counts` for choosing the limits).
Visibility follows mujoco.Renderer's defaults: geom groups 0-2 with a non-zero alpha.
"""
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from freqfm_jax.sim import scenes, world

DEFAULT_CAMERAS = (world.AGENTVIEW_CAMERA, world.WRIST_CAMERA)  # LIBERO's two views
VISIBLE_GROUPS = 3  # mujoco.Renderer's default mjvOption shows geom groups 0, 1 and 2
TABLE_BODIES = (scenes.TABLE, "table")  # registry scenes' table, the built-in scene's
_EPS = 1e-4  # m, hits nearer than this along a ray are its own surface
_SHADOW_OFFSET = 1e-3  # m, shadow rays start this far off the surface (float32 acne)
_TINY = 1e-12
# Culling (docs/decisions.md, "Fewer geoms per ray"): tiles of TILE x TILE pixels; a tile's
# camera rays test at most CANDIDATES geoms of each type (GEOM_TYPES' order), its shadow rays at
# most SHADOW_CANDIDATES, and up to POOL tiles of an image that meet more (without, with shadow
# rays; a sixteenth of the tiles if that is more) are cast again against every geom.
TILE = 8
CANDIDATES = (8, 8, 16)
SHADOW_CANDIDATES = (8, 8, 16)
POOL = (16, 24)
CULL_MIN_PIXELS = 64 * 64  # smaller images are drawn unculled by default: too few tiles
GEOM_TYPES = ("sphere", "capsule", "box")
_CULL_MARGIN = 1e-4  # m, added to every geom's extent in the tile tests (float32 rounding)


@struct.dataclass
class RenderScene:
    """The static description of what to draw: the visible geoms by type, their colours, the
    cameras and the image size. Arrays are leaves (pass it to jit); the rest is static."""
    sphere_geoms: jax.Array  # [Ns] geom ids
    sphere_size: jax.Array  # [Ns] radius
    capsule_geoms: jax.Array  # [Nc]
    capsule_size: jax.Array  # [Nc, 2] radius, half length (along the geom's z)
    box_geoms: jax.Array  # [Nb]
    box_size: jax.Array  # [Nb, 3] half extents
    plane_geoms: jax.Array  # [Np]
    plane_size: jax.Array  # [Np, 2] half extents in x, y; 0 = infinite
    geom_type: jax.Array  # [ngeom] mjtGeom, for the normal at a hit
    geom_size: jax.Array  # [ngeom, 3]
    geom_rgb: jax.Array  # [ngeom, 3] material colour (MuJoCo's geom rgba / material rule)
    is_table: jax.Array  # [ngeom] bool: coloured by params.table_rgb
    checker_cell: jax.Array  # [ngeom] m, a checker texture's cell on a plane; 0 = plain colour
    znear: jax.Array  # [] m, MuJoCo's clip planes (vis.map.znear / zfar x stat.extent)
    zfar: jax.Array  # []
    camera_ids: tuple = struct.field(pytree_node=False, default=())
    width: int = struct.field(pytree_node=False, default=128)
    height: int = struct.field(pytree_node=False, default=128)
    rows_per_chunk: int = struct.field(pytree_node=False, default=16)
    shadow_lights: int = struct.field(pytree_node=False, default=1)
    cull: bool = struct.field(pytree_node=False, default=True)
    tile: int = struct.field(pytree_node=False, default=TILE)
    candidates: tuple = struct.field(pytree_node=False, default=CANDIDATES)
    shadow_candidates: tuple = struct.field(pytree_node=False, default=SHADOW_CANDIDATES)
    pool: int = struct.field(pytree_node=False, default=POOL[1])

    @classmethod
    def from_model(cls, model: mujoco.MjModel, cameras: Sequence[str] = DEFAULT_CAMERAS,
                   width: int = 128, height: int = 128, rows_per_chunk: int = 16,
                   shadow_lights: int = 1, cull: Optional[bool] = None, tile: int = TILE,
                   candidates=CANDIDATES, shadow_candidates=SHADOW_CANDIDATES,
                   pool: Optional[int] = None) -> "RenderScene":
        """`rows_per_chunk` image rows are cast at once (memory: envs x rows x width x geoms
        floats per intermediate); `shadow_lights`: how many of the first lights cast shadows
        (each costs one more ray per pixel).

        With `cull` (None: where `tile` divides width and rows_per_chunk and the image has at
        least CULL_MIN_PIXELS), the image is cut into tiles of `tile` x `tile` pixels. A tile's
        camera rays test the planes and at most `candidates` geoms of each type (an int, or
        one per GEOM_TYPES), chosen among those whose extent meets the tile's frustum; its
        shadow rays at most `shadow_candidates`, among those that can block them. The first
        `pool` tiles of an image that meet more (None: POOL's) are cast again against every
        geom; only past those are pixels wrong, and `overflow` counts such tiles. cull=False:
        every ray tests every geom."""
        if height % rows_per_chunk:
            raise ValueError(f"height {height} must be a multiple of rows_per_chunk "
                             f"{rows_per_chunk}")
        if shadow_lights < 0:
            raise ValueError(f"shadow_lights must be >= 0, got {shadow_lights}")
        limits = []
        for name, value in (("candidates", candidates), ("shadow_candidates", shadow_candidates)):
            value = (int(value),) * len(GEOM_TYPES) if np.ndim(value) == 0 else tuple(
                int(v) for v in value)
            if len(value) != len(GEOM_TYPES) or min(value) <= 0:
                raise ValueError(f"{name} must be an int > 0 or one per {GEOM_TYPES}, got "
                                 f"{value}")
            limits.append(value)
        fits = tile > 0 and width % tile == 0 and rows_per_chunk % tile == 0
        if cull is None:
            cull = fits and width * height >= CULL_MIN_PIXELS
        elif cull and not fits:
            raise ValueError(f"tile {tile} must divide width {width} and rows_per_chunk "
                             f"{rows_per_chunk} (or pass cull=False)")
        if pool is not None and pool < 0:
            raise ValueError(f"pool must be >= 0, got {pool}")
        if cull:
            tiles = (width // tile) * (height // tile)
            if pool is None:
                pool = max(POOL[min(shadow_lights, model.nlight) > 0], tiles // 16)
            pool = min(pool, tiles)
        camera_ids = []
        for name in cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ValueError(f"model has no camera {name!r}")
            camera_ids.append(cid)
        rgba = visible_rgba(model)
        visible = np.flatnonzero((model.geom_group < VISIBLE_GROUPS) & (rgba[:, 3] > 0))
        kinds = {int(mujoco.mjtGeom.mjGEOM_SPHERE): [], int(mujoco.mjtGeom.mjGEOM_CAPSULE): [],
                 int(mujoco.mjtGeom.mjGEOM_BOX): [], int(mujoco.mjtGeom.mjGEOM_PLANE): []}
        for g in visible:
            gtype = int(model.geom_type[g])
            if gtype not in kinds:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
                raise ValueError(f"geom {name!r} is a {mujoco.mjtGeom(gtype).name}: the renderer "
                                 "draws boxes, capsules, spheres and planes only")
            kinds[gtype].append(g)
        ids = {t: np.array(v, dtype=np.int32) for t, v in kinds.items()}
        size = model.geom_size.astype(np.float32)
        sphere, capsule, box, plane = (ids[int(t)] for t in (
            mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX,
            mujoco.mjtGeom.mjGEOM_PLANE))
        table_bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in TABLE_BODIES]
        extent = model.stat.extent
        return cls(
            sphere_geoms=jnp.asarray(sphere), sphere_size=jnp.asarray(size[sphere, 0]),
            capsule_geoms=jnp.asarray(capsule), capsule_size=jnp.asarray(size[capsule, :2]),
            box_geoms=jnp.asarray(box), box_size=jnp.asarray(size[box]),
            plane_geoms=jnp.asarray(plane), plane_size=jnp.asarray(size[plane, :2]),
            geom_type=jnp.asarray(model.geom_type.astype(np.int32)),
            geom_size=jnp.asarray(size),
            geom_rgb=jnp.asarray(rgba[:, :3].astype(np.float32)),
            is_table=jnp.asarray(np.isin(np.arange(model.ngeom), visible) & np.isin(
                model.geom_bodyid, [b for b in table_bodies if b >= 0])),
            checker_cell=jnp.asarray(_checker_cells(model)),
            znear=jnp.float32(model.vis.map.znear * extent),
            zfar=jnp.float32(model.vis.map.zfar * extent),
            camera_ids=tuple(camera_ids), width=int(width), height=int(height),
            rows_per_chunk=int(rows_per_chunk),
            shadow_lights=min(int(shadow_lights), model.nlight), cull=bool(cull),
            tile=int(tile), candidates=limits[0], shadow_candidates=limits[1],
            pool=int(pool) if cull else 0)


@struct.dataclass
class RenderParams:
    """What a robustness study may vary per env (vmap over any leaf). Colours are linear RGB in
    [0, 1]; directions are world-frame unit vectors along which the light travels."""
    fovy: jax.Array  # [cameras] degrees, vertical field of view
    light_dir: jax.Array  # [lights, 3]
    light_rgb: jax.Array  # [lights, 3] diffuse colour
    light_pos: jax.Array  # [lights, 3] where a spot light sits
    light_spot: jax.Array  # [lights] 1 for a spot light (MuJoCo's cone), 0 for directional
    light_cos_cutoff: jax.Array  # [lights] a spot lights what lies within its cone ...
    light_exponent: jax.Array  # [lights] ... as cos(angle off its axis) ** exponent
    headlight_rgb: jax.Array  # [3] a directional light along each camera's view
    ambient_rgb: jax.Array  # [3]
    background_rgb: jax.Array  # [3] where no geom is hit
    table_rgb: jax.Array  # [3] the table's geoms
    floor_rgb: jax.Array  # [2, 3] the two colours of a checkered plane
    shadow: jax.Array  # [] how much of a shadow light's light a blocker takes: 1 all, 0 none


@struct.dataclass
class Poses:
    """The kinematics `render` reads; mjx.Data has the same fields, `of` takes them from a
    mujoco.MjData (which jit cannot take)."""
    geom_xpos: jax.Array  # [ngeom, 3]
    geom_xmat: jax.Array  # [ngeom, 3, 3]
    cam_xpos: jax.Array  # [ncam, 3]
    cam_xmat: jax.Array  # [ncam, 3, 3]

    @classmethod
    def of(cls, data) -> "Poses":
        return cls(*(np.asarray(getattr(data, k), np.float32).reshape(shape) for k, shape in (
            ("geom_xpos", (-1, 3)), ("geom_xmat", (-1, 3, 3)), ("cam_xpos", (-1, 3)),
            ("cam_xmat", (-1, 3, 3)))))


@struct.dataclass
class Frames:
    rgb: jax.Array  # [..., cameras, H, W, 3] uint8
    segmentation: jax.Array  # [..., cameras, H, W] int32 geom id, -1 for background


def visible_rgba(model: mujoco.MjModel) -> np.ndarray:
    """[ngeom, 4] the colour MuJoCo draws each geom with: its material's rgba unless the geom sets
    an rgba of its own (anything but the default 0.5 0.5 0.5 1)."""
    rgba = np.array(model.geom_rgba, dtype=np.float64)
    has_material = model.geom_matid >= 0
    default = np.all(np.isclose(rgba, [0.5, 0.5, 0.5, 1.0]), axis=1)
    use_material = has_material & default
    rgba[use_material] = model.mat_rgba[model.geom_matid[use_material]]
    return rgba


def _texture_colours(model, texid):
    """The distinct colours of an RGB texture as floats in [0, 1] ([k, 3])."""
    adr, w, h = model.tex_adr[texid], model.tex_width[texid], model.tex_height[texid]
    nchannel = model.tex_nchannel[texid]
    pixels = model.tex_data[adr:adr + w * h * nchannel].reshape(-1, nchannel)[:, :3]
    return np.unique(pixels, axis=0)[::-1] / 255.0  # brighter first, as builtin rgb1 usually is


def _plane_texture(model, g):
    matid = model.geom_matid[g]
    if matid < 0:
        return -1
    texids = np.atleast_1d(model.mat_texid[matid])
    texids = texids[texids >= 0]
    return int(texids[0]) if len(texids) else -1


def _checker_cells(model) -> np.ndarray:
    """Per geom, the cell size of a two-colour texture on a plane (0 elsewhere). MuJoCo draws
    `texrepeat` texture periods per 2 m of an infinite plane (measured: 0.125 m cells at
    texrepeat 8), and a builtin checker holds 2 x 2 cells per period."""
    cells = np.zeros(model.ngeom, np.float32)
    for g in np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE):
        texid = _plane_texture(model, g)
        if texid >= 0 and len(_texture_colours(model, texid)) == 2:
            cells[g] = 1.0 / model.mat_texrepeat[model.geom_matid[g], 0]
    return cells


def default_params(model: mujoco.MjModel, scene: RenderScene) -> RenderParams:
    """The model's own cameras, lights and colours: the images then look like mujoco.Renderer's."""
    rgb = visible_rgba(model)[:, :3]
    table = np.flatnonzero(np.asarray(scene.is_table))
    floor = np.full((2, 3), 0.5)
    for g in np.flatnonzero(np.asarray(scene.checker_cell) > 0):
        floor = _texture_colours(model, _plane_texture(model, g))
    for g in np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE):
        if np.asarray(scene.checker_cell)[g] == 0:
            floor = np.stack([rgb[g], rgb[g]])
    light_dir = model.light_dir / np.linalg.norm(model.light_dir, axis=1, keepdims=True)
    active = model.light_active[:, None].astype(np.float64)
    spot = model.light_type == mujoco.mjtLightType.mjLIGHT_SPOT
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731
    return RenderParams(
        fovy=f32(model.cam_fovy[list(scene.camera_ids)]),
        light_dir=f32(light_dir), light_rgb=f32(model.light_diffuse * active),
        light_pos=f32(model.light_pos), light_spot=f32(spot),
        light_cos_cutoff=f32(np.cos(np.deg2rad(model.light_cutoff))),
        light_exponent=f32(model.light_exponent),
        headlight_rgb=f32(model.vis.headlight.diffuse * model.vis.headlight.active),
        ambient_rgb=f32(model.vis.headlight.ambient + (model.light_ambient * active).sum(0)),
        background_rgb=f32(np.zeros(3)),
        table_rgb=f32(rgb[table[0]] if len(table) else np.full(3, 0.5)),
        floor_rgb=f32(floor), shadow=f32(1.0))


# --- Ray-geom intersections in the geom's frame: o, d [..., 3] (d a unit vector) -> t [...],
# the distance to where the ray enters the geom, inf for none. Exits do not count: like OpenGL's
# back-face culling in mujoco.Renderer, a camera inside a geom (the wrist camera sits inside the
# last link's housing) does not see it.

def _dot(a, b):
    # Written out, not a sum over the last axis: XLA:CPU then fuses it with what it feeds
    # instead of writing both operands to memory for a separate reduction.
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _hit_sphere(o, d, radius):
    b = _dot(o, d)
    disc = b * b - (_dot(o, o) - radius * radius)
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0.0) & (t > _EPS), t, jnp.inf)


def _hit_capsule(o, d, size):
    """A cylinder of radius r along z for |z| <= h, capped by spheres at z = +-h: the ray meets
    the infinite cylinder first, and where that point lies beyond a cap, that cap's sphere.
    Component by component (as _dot) so that XLA fuses it whole."""
    radius, half = size[..., 0], size[..., 1]
    (ox, oy, oz), (dx, dy, dz) = (o[..., k] for k in range(3)), (d[..., k] for k in range(3))
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - a * c
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, _TINY)
    z_side = oz + t_side * dz
    side = (a > _TINY) & (jnp.abs(z_side) <= half) & (t_side > _EPS)
    # Parallel to the axis: the cap that faces the ray. The cap's sphere as _hit_sphere.
    cap_sign = jnp.where(a > _TINY, jnp.sign(z_side), -jnp.sign(dz))
    oz = oz - cap_sign * half
    b_cap = ox * dx + oy * dy + oz * dz
    disc_cap = b_cap * b_cap - ((ox * ox + oy * oy + oz * oz) - radius * radius)
    t_cap = -b_cap - jnp.sqrt(jnp.maximum(disc_cap, 0.0))
    t_cap = jnp.where((disc_cap >= 0.0) & (t_cap > _EPS), t_cap, jnp.inf)
    return jnp.where(disc >= 0.0, jnp.where(side, t_side, t_cap), jnp.inf)


def _hit_box(o, d, half):
    """Slabs: the ray is inside all three slabs between its latest entry and earliest exit."""
    inv = 1.0 / jnp.where(jnp.abs(d) < _TINY, jnp.where(d < 0, -_TINY, _TINY), d)
    t1, t2 = (-half - o) * inv, (half - o) * inv
    near, far = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    t_in = jnp.maximum(jnp.maximum(near[..., 0], near[..., 1]), near[..., 2])  # as _dot: fused
    t_out = jnp.minimum(jnp.minimum(far[..., 0], far[..., 1]), far[..., 2])
    return jnp.where((t_out >= t_in) & (t_in > _EPS), t_in, jnp.inf)


def _hit_plane(o, d, half):
    """z = 0, seen from above (+z) only, as MuJoCo draws it; a zero half extent is infinite."""
    dz = jnp.where(jnp.abs(d[..., 2]) < _TINY, -_TINY, d[..., 2])
    t = -o[..., 2] / dz
    p = o + t[..., None] * d
    inside = (half <= 0.0) | (jnp.abs(p[..., :2]) <= half)
    ok = (o[..., 2] > 0.0) & (t > _EPS) & inside[..., 0] & inside[..., 1]
    return jnp.where(ok, t, jnp.inf)


def _to_geom_frames(origin, direction, pos, rot):
    """origin [..., P, 3] (P may be 1), direction [..., P, 3] -> the same rays in each geom's frame
    [..., P, G, 3], for geoms at pos [..., G, 3] turned by rot [..., G, 3, 3].

    Written out as products and sums, not a matmul: XLA then fuses the transform into each
    intersection test and the nearest-hit reduction instead of writing [P, G, 3] to memory,
    and no GPU runs it in TF32 (a 1 mm error per metre)."""
    rel = origin[..., :, None, :] - pos[..., None, :, :]  # [..., P, G, 3]
    o = sum(rel[..., k, None] * rot[..., None, :, k, :] for k in range(3))
    d = sum(direction[..., :, None, k, None] * rot[..., None, :, k, :] for k in range(3))
    return o, d


_HIT = {"sphere": _hit_sphere, "capsule": _hit_capsule, "box": _hit_box, "plane": _hit_plane}


def _groups(scene, with_planes=True):
    """(type, geom ids [G], sizes [G, ...]) for each geom type the scene has, in one fixed
    order (the nearest-hit reduction breaks ties by it)."""
    groups = [("sphere", scene.sphere_geoms, scene.sphere_size),
              ("capsule", scene.capsule_geoms, scene.capsule_size),
              ("box", scene.box_geoms, scene.box_size)]
    if with_planes:
        groups.append(("plane", scene.plane_geoms, scene.plane_size))
    return [g for g in groups if g[1].shape[0]]


def _cast(scene, geom_xpos, geom_xmat, origin, direction, with_planes=True, candidates=None):
    """Rays, origin [..., P or 1, 3] and direction [..., P, 3] -> distances [..., P, G'] to the
    geoms tested and those geoms' ids [..., G'].

    candidates: None (every ray tests every geom) or one entry per group of
    `_groups(scene, with_planes)`: None (every geom of that type) or [N, K] indices into the
    group's geoms, for rays in N tiles (`...` = N): tile n's rays test those of row n."""
    groups = _groups(scene, with_planes)
    candidates = candidates or [None] * len(groups)
    lead = direction.shape[:-2]
    ts, ids = [], []
    for (kind, geoms, size), chosen in zip(groups, candidates):
        if chosen is None:
            gid, size = geoms, size[None]
        else:
            gid, size = geoms[chosen], size[chosen][:, None]  # [N, K], [N, 1, K, ...]
        o, d = _to_geom_frames(origin, direction, geom_xpos[gid], geom_xmat[gid])
        ts.append(_HIT[kind](o, d, size))
        ids.append(jnp.broadcast_to(gid, lead + gid.shape[-1:]))
    return jnp.concatenate(ts, axis=-1), jnp.concatenate(ids, axis=-1)


# --- Culling: which geoms a tile's rays can hit. Every test is conservative (a geom a ray of
# the tile could hit is never dropped), so the nearest hit over the candidates is the nearest
# hit over all geoms (up to float rounding: XLA fuses the tiled program differently).

def _extent(kind, size, rot, normal):
    """How far geoms reach from their centres along unit vectors normal [..., 3]: [..., G]
    (sizes [G, ...], orientations rot [G, 3, 3])."""
    if kind == "sphere":
        return jnp.broadcast_to(size, normal.shape[:-1] + size.shape)
    along = jnp.abs(sum(normal[..., None, k, None] * rot[:, k, :] for k in range(3)))  # [..., G, 3]
    if kind == "capsule":
        return size[:, 0] + size[:, 1] * along[..., 2]
    return jnp.sum(size * along, axis=-1)  # a box: its half extents projected


def _radius(kind, size):
    """[G] the radius of a sphere about each geom's centre that holds it."""
    return {"sphere": lambda: size, "capsule": lambda: size[:, 0] + size[:, 1],
            "box": lambda: jnp.linalg.norm(size, axis=-1)}[kind]()


def _first(mask, k):
    """The indices of the first k True entries along the last axis of mask [..., G] ([..., k],
    in increasing order, padded with 0) and how many entries are True ([...])."""
    rank = jnp.cumsum(mask, axis=-1) - 1
    slot = jnp.where(mask & (rank < k), rank, k)  # the rest to a slot past the end, dropped
    flat = slot.reshape(-1, mask.shape[-1])
    index = jnp.zeros((flat.shape[0], k + 1), jnp.int32).at[
        jnp.arange(flat.shape[0])[:, None], flat].set(jnp.arange(mask.shape[-1], dtype=jnp.int32))
    return index[:, :k].reshape(mask.shape[:-1] + (k,)), jnp.sum(mask, axis=-1)


def _select(groups, masks, limits):
    """Per group, the candidates `_cast` takes (None where the type has no more geoms than its
    limit) and the counts of geoms the masks [..., G] let through [..., groups]."""
    chosen, counts = [], []
    for (kind, geoms, _), mask in zip(groups, masks):
        k = limits[GEOM_TYPES.index(kind)]
        index, count = _first(mask, min(k, geoms.shape[0]))
        chosen.append(index if geoms.shape[0] > k else None)
        counts.append(count)
    return chosen, jnp.stack(counts, -1)


def _camera_candidates(scene, geom_xpos, geom_xmat, fovy, cam_pos, cam_mat):
    """For each tile of the image (row-major, [T] = tiles), the geoms of each non-plane type
    whose extent meets the frustum through the tile's edges and between the clip planes:
    (candidates per group [T, K] or None, counts [T, groups])."""
    tile, width, height = scene.tile, scene.width, scene.height
    tan = jnp.tan(jnp.deg2rad(fovy) / 2.0)
    # Edges between tiles in the image plane at distance 1 (_camera_rays' pixel grid): a ray
    # through (x, y, -1) is inside a tile iff x_edge[c] <= x <= x_edge[c + 1] and
    # y_edge[r + 1] <= y <= y_edge[r], i.e. on the inner side of the planes through the
    # camera and those edges, with camera-frame normals (1, 0, x_edge) and (0, 1, y_edge).
    x_edge = (2.0 * jnp.arange(0, width + 1, tile, dtype=jnp.float32) / width - 1.0) * (
        tan * width / height)
    y_edge = (1.0 - 2.0 * jnp.arange(0, height + 1, tile, dtype=jnp.float32) / height) * tan
    zeros, ones = jnp.zeros_like(x_edge), jnp.ones_like(x_edge)
    normals_x = jnp.stack([ones, zeros, x_edge], -1)
    zeros, ones = jnp.zeros_like(y_edge), jnp.ones_like(y_edge)
    normals_y = jnp.stack([zeros, ones, y_edge], -1)
    forward = -cam_mat[:, 2]
    groups = _groups(scene, with_planes=False)
    masks = []
    for kind, geoms, size in groups:
        rot, rel = geom_xmat[geoms], geom_xpos[geoms] - cam_pos  # [G, 3, 3], [G, 3]

        def signed(normals):  # world normals [E, 3]: centres' distances and reaches [E, G]
            normals = normals / jnp.linalg.norm(normals, axis=-1, keepdims=True)
            normals = jnp.sum(normals[:, None, :] * cam_mat[None], -1)  # products: no TF32
            return (jnp.sum(normals[:, None] * rel[None], -1),
                    _extent(kind, size, rot, normals) + _CULL_MARGIN)

        sx, rx = signed(normals_x)
        sy, ry = signed(normals_y)
        ok_x = (sx[:-1] >= -rx[:-1]) & (sx[1:] <= rx[1:])  # [columns, G]
        ok_y = (sy[1:] >= -ry[1:]) & (sy[:-1] <= ry[:-1])  # [rows, G]
        depth = jnp.sum(rel * forward, -1)
        reach = _extent(kind, size, rot, forward) + _CULL_MARGIN
        ok_z = (depth - reach <= scene.zfar) & (depth + reach >= scene.znear)
        masks.append((ok_y[:, None] & ok_x[None] & ok_z).reshape(-1, geoms.shape[0]))
    return _select(groups, masks, scene.candidates)


def _light_frame(light):
    """Two unit vectors [2, 3] across the unit vector light [3], and light: [3, 3] rows."""
    # Crossed with the world axis least along the light: never near parallel.
    axis = jax.nn.one_hot(jnp.argmin(jnp.abs(light)), 3, dtype=light.dtype)
    u = jnp.cross(light, axis)
    u = u / jnp.linalg.norm(u)
    return jnp.stack([u, jnp.cross(light, u), light])


def _shadow_candidates(scene, geom_xpos, geom_xmat, start, lit, towards, spot, light_pos):
    """For each tile's shadow rays that matter (from start [N, P, 3] where lit [N, P]), towards
    a light (directional along towards [3], or a spot at light_pos [3]), the geoms that can
    block them: (candidates per group [N, K] or None, counts [N, groups]).

    Directional: a ray p + s * light (s >= 0) meets only geoms whose extent, in a frame with
    the light as third axis, reaches over p across the light and beyond p along it (each
    pixel's ray tested: a tile across a depth edge spans far more than its rays). Spot: every
    ray of a tile ends at the light, so it stays within the starts' spread of the segment from
    their centre to the light (geoms' bounding spheres)."""
    light = towards / jnp.maximum(jnp.linalg.norm(towards), _TINY)
    frame = _light_frame(light)
    local = [_dot(start, axis) for axis in frame]  # [N, P] each: the starts in the frame
    any_lit = jnp.any(lit, axis=1)  # [N]
    centre = jnp.sum(jnp.where(lit[..., None], start, 0.0), axis=1) / jnp.maximum(
        jnp.sum(lit, axis=1), 1)[:, None]  # [N, 3]
    spread = jnp.max(jnp.where(lit, jnp.linalg.norm(start - centre[:, None], axis=-1), 0.0),
                     axis=1)
    to_light = light_pos - centre
    length = jnp.linalg.norm(to_light, axis=-1)
    to_light = to_light / jnp.maximum(length, _TINY)[:, None]
    groups = _groups(scene, with_planes=False)
    masks = []
    for kind, geoms, size in groups:
        pos, rot = geom_xpos[geoms], geom_xmat[geoms]
        reach = _extent(kind, size, rot, frame) + _CULL_MARGIN  # [3, G]
        at = [_dot(pos, axis) for axis in frame]  # [G] each: the centres in the frame
        over = ((jnp.abs(local[0][..., None] - at[0]) <= reach[0])
                & (jnp.abs(local[1][..., None] - at[1]) <= reach[1])
                & (local[2][..., None] <= at[2] + reach[2]) & lit[..., None])  # [N, P, G]
        directional = jnp.any(over, axis=1)
        radius = _radius(kind, size) + _CULL_MARGIN  # [G]
        rel = pos[None] - centre[:, None]  # [N, G, 3]
        s = jnp.clip(_dot(rel, to_light[:, None]), 0.0, length[:, None])
        gap = jnp.linalg.norm(rel - s[..., None] * to_light[:, None], axis=-1)
        # The spot's rays start _SHADOW_OFFSET off the surface yet aim from the surface.
        near_spot = (gap <= radius + spread[:, None] + 2.0 * _SHADOW_OFFSET) & any_lit[:, None]
        masks.append(jnp.where(spot, near_spot, directional))
    return _select(groups, masks, scene.shadow_candidates)


def _local_normal(gtype, size, q):
    """Outward normal at a point q [P, 3] on a geom's surface, in its frame, per type [P]."""
    sphere = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    axis_point = jnp.stack([jnp.zeros_like(q[:, 0]), jnp.zeros_like(q[:, 0]),
                            jnp.clip(q[:, 2], -size[:, 1], size[:, 1])], -1)
    capsule = q - axis_point
    capsule = capsule / jnp.linalg.norm(capsule, axis=-1, keepdims=True)
    face = jnp.argmax(jnp.abs(q) / jnp.maximum(size, _TINY), axis=-1)
    box = jax.nn.one_hot(face, 3, dtype=q.dtype) * jnp.sign(
        jnp.take_along_axis(q, face[:, None], axis=-1))
    plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], q.dtype), q.shape)
    gtype = gtype[:, None]
    return jnp.where(gtype == int(mujoco.mjtGeom.mjGEOM_SPHERE), sphere,
                     jnp.where(gtype == int(mujoco.mjtGeom.mjGEOM_CAPSULE), capsule,
                               jnp.where(gtype == int(mujoco.mjtGeom.mjGEOM_BOX), box, plane)))


def _camera_rays(fovy, width, height, rows, cols):
    """Unit ray directions [..., 3] in the camera frame (MuJoCo's: looking along -z, image up
    +y) through the centres of the pixels at rows, cols [...]; row 0 is the image's top."""
    tan = jnp.tan(jnp.deg2rad(fovy) / 2.0)
    y = (1.0 - 2.0 * (rows.astype(jnp.float32) + 0.5) / height) * tan
    x = (2.0 * (cols.astype(jnp.float32) + 0.5) / width - 1.0) * tan * width / height
    d = jnp.stack([x, y, -jnp.ones_like(x)], -1)
    return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def _shade(params, scene, geom_xpos, geom_xmat, geom, t, origin, direction, forward, tiles):
    """Linear RGB [P, 3] of the hits (geom [P], -1 for none, at distances t [P]) seen along
    direction [P, 3] by a camera looking along forward [3], and the shadow rays' candidate
    counts [shadow lights, tiles, groups]. tiles: None (shadow rays test every geom) or how
    many tiles of equal size the P pixels are, in order (their shadow rays are culled)."""
    hit = geom >= 0
    g = jnp.maximum(geom, 0)
    point = origin + t[:, None] * direction
    point = jnp.where(hit[:, None], point, origin)
    local = jnp.einsum("pk,pkj->pj", point - geom_xpos[g], geom_xmat[g])
    normal = jnp.einsum("pij,pj->pi", geom_xmat[g],
                        _local_normal(scene.geom_type[g], scene.geom_size[g], local))
    normal = jnp.where(_dot(normal, direction)[:, None] > 0, -normal, normal)  # facing the eye

    base = jnp.where(scene.is_table[g][:, None], params.table_rgb, scene.geom_rgb[g])
    cell = scene.checker_cell[g]
    parity = (jnp.floor(local[:, 0] / jnp.maximum(cell, _TINY))
              + jnp.floor(local[:, 1] / jnp.maximum(cell, _TINY))) % 2
    checker = jnp.where(parity[:, None] == 0, params.floor_rgb[0], params.floor_rgb[1])
    base = jnp.where((cell > 0)[:, None], checker, base)

    light = params.ambient_rgb + params.headlight_rgb * jnp.maximum(
        _dot(normal, -forward), 0.0)[:, None]
    start = point + _SHADOW_OFFSET * normal
    in_tiles = lambda x: x.reshape((tiles, -1) + x.shape[1:])  # noqa: E731
    counts = []
    for i in range(params.light_dir.shape[0]):
        to_spot = params.light_pos[i] - point
        distance = jnp.linalg.norm(to_spot, axis=-1)
        to_spot = to_spot / jnp.maximum(distance, _TINY)[:, None]
        spot = params.light_spot[i] > 0
        towards = jnp.where(spot, to_spot, -params.light_dir[i])
        cos_axis = _dot(-to_spot, params.light_dir[i])
        cone = jnp.where(cos_axis >= params.light_cos_cutoff[i],
                         jnp.maximum(cos_axis, 0.0) ** params.light_exponent[i], 0.0)
        lit = jnp.maximum(_dot(normal, towards), 0.0) * jnp.where(spot, cone, 1.0)
        if i < scene.shadow_lights:
            # Planes cast no shadows here: the floor is under everything. A blocker beyond a spot
            # light does not shade.
            if tiles is None:
                t_block, _ = _cast(scene, geom_xpos, geom_xmat, start, towards, with_planes=False)
            else:
                # Only rays from lit points matter (lit * (1 - shadow) is lit where lit is 0):
                # the others leave the bounds, and a wall facing away from the light with them.
                chosen, count = _shadow_candidates(
                    scene, geom_xpos, geom_xmat, in_tiles(start), in_tiles(hit & (lit > 0)),
                    -params.light_dir[i], spot, params.light_pos[i])
                counts.append(count)
                t_block, _ = _cast(scene, geom_xpos, geom_xmat, in_tiles(start),
                                   in_tiles(towards), with_planes=False, candidates=chosen)
            t_block = jnp.min(t_block, axis=-1).reshape(-1)
            blocked = jnp.isfinite(t_block) & (~spot | (t_block < distance))
            lit = jnp.where(blocked, lit * (1.0 - params.shadow), lit)  # 0 exactly at 1
        light = light + params.light_rgb[i] * lit[:, None]
    return jnp.where(hit[:, None], base * light, params.background_rgb), counts


def _cast_pixels(params, scene, geom_xpos, geom_xmat, fovy, cam_pos, cam_mat, rows, cols,
                 chosen=None):
    """The pixels at rows, cols [N, P] -> rgb [N, P, 3] uint8, geom ids [N, P] and the shadow
    rays' candidate counts ([shadow lights, N, groups]). chosen: None (every ray tests every
    geom) or the N tiles' camera-ray candidates (`_camera_candidates`; shadow rays culled too)."""
    d_cam = _camera_rays(fovy, scene.width, scene.height, rows, cols)
    # Products, not a matmul: a TF32 matmul would bend rays out of their tile's frustum.
    direction = sum(d_cam[..., k, None] * cam_mat[:, k] for k in range(3))
    forward = -cam_mat[:, 2]
    origin = cam_pos[None]
    if chosen is None:
        # One batch of rays: faster on XLA:CPU than the same rays in tiles.
        direction = direction.reshape(-1, 3)
        t, ids = _cast(scene, geom_xpos, geom_xmat, origin, direction)
    else:
        t, ids = _cast(scene, geom_xpos, geom_xmat, origin[None], direction,
                       candidates=chosen + [None])  # planes: every one
        direction, t = direction.reshape(-1, 3), t.reshape(-1, t.shape[-1])
    depth = t * _dot(direction, forward)[:, None]
    t = jnp.where((depth >= scene.znear) & (depth <= scene.zfar), t, jnp.inf)
    nearest = jnp.argmin(t, axis=1)
    t_near = jnp.min(t, axis=1)
    if chosen is None:
        nearest = ids[nearest]
    else:
        nearest = jnp.take_along_axis(ids, nearest.reshape(rows.shape), axis=1).reshape(-1)
    geom = jnp.where(jnp.isfinite(t_near), nearest, -1)
    colour, counts = _shade(params, scene, geom_xpos, geom_xmat, geom,
                            jnp.where(jnp.isfinite(t_near), t_near, 0.0), origin, direction,
                            forward, None if chosen is None else rows.shape[0])
    rgb = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    groups = len(_groups(scene, with_planes=False))
    counts = jnp.stack(counts) if counts else jnp.zeros((0, rows.shape[0], groups), jnp.int32)
    return rgb.reshape(rows.shape + (3,)), geom.reshape(rows.shape), counts


def _over(scene, camera_counts, shadow_counts):
    """[tiles] bool: the tiles whose candidates (camera_counts [tiles, groups], shadow_counts
    [lights, tiles, groups]) exceed the scene's limits."""
    kinds = [kind for kind, _, _ in _groups(scene, with_planes=False)]
    limit = lambda limits: jnp.array([limits[GEOM_TYPES.index(k)] for k in kinds])  # noqa
    over = jnp.any(camera_counts > limit(scene.candidates), axis=-1)
    return over | jnp.any(shadow_counts > limit(scene.shadow_candidates), axis=(0, 2))


def _render_camera(params, scene, geom_xpos, geom_xmat, fovy, cam_pos, cam_mat):
    """One camera's rgb [H, W, 3], segmentation [H, W], how many of its tiles exceed the
    candidate limits beyond the pool ([]) and its tiles' candidate counts (camera rays [tiles,
    groups], shadow rays [shadow lights, tiles, groups]; zero size without culling)."""
    width, height, rows = scene.width, scene.height, scene.rows_per_chunk
    chunks = height // rows
    cast = lambda r, c, chosen=None: _cast_pixels(  # noqa: E731
        params, scene, geom_xpos, geom_xmat, fovy, cam_pos, cam_mat, r, c, chosen)
    if not scene.cull:
        r, c = jnp.meshgrid(jnp.arange(rows), jnp.arange(width), indexing="ij")
        rgb, seg, _ = jax.lax.map(lambda first: cast(first + r.reshape(1, -1), c.reshape(1, -1)),
                                  jnp.arange(0, height, rows))
        return (rgb.reshape(height, width, 3), seg.reshape(height, width), jnp.int32(0),
                jnp.zeros((0, 0), jnp.int32), jnp.zeros((0, 0, 0), jnp.int32))

    tile = scene.tile
    across, down = width // tile, height // tile
    # Each tile's pixels [tiles, tile * tile], tiles row-major over the image.
    r, c = jnp.meshgrid(jnp.arange(height), jnp.arange(width), indexing="ij")
    tile_rows, tile_cols = (x.reshape(down, tile, across, tile).swapaxes(1, 2).reshape(
        down * across, tile * tile) for x in (r, c))
    chosen, camera_counts = _camera_candidates(scene, geom_xpos, geom_xmat, fovy, cam_pos,
                                               cam_mat)
    by_chunk = lambda x: None if x is None else x.reshape((chunks, -1) + x.shape[1:])  # noqa: E731
    rgb, seg, shadow_counts = jax.lax.map(
        lambda xs: cast(*xs), (by_chunk(tile_rows), by_chunk(tile_cols),
                               [by_chunk(x) for x in chosen]))
    rgb, seg = rgb.reshape(down * across, tile * tile, 3), seg.reshape(down * across, -1)
    lights, groups = shadow_counts.shape[1], shadow_counts.shape[-1]
    shadow_counts = jnp.moveaxis(shadow_counts, 0, 1).reshape(lights, down * across, groups)
    over = _over(scene, camera_counts, shadow_counts)
    if scene.pool:
        # The pool's tiles again, every ray against every geom (a padded slot casts tile 0).
        pool, count = _first(over, scene.pool)
        pool_rgb, pool_seg, _ = cast(tile_rows[pool], tile_cols[pool])
        rgb, seg = rgb.at[pool].set(pool_rgb), seg.at[pool].set(pool_seg)
    else:
        count = jnp.sum(over)
    def image(x):  # tiles [tiles, tile * tile, ...] -> [H, W, ...]
        x = x.reshape((down, across, tile, tile) + x.shape[2:]).swapaxes(1, 2)
        return x.reshape((height, width) + x.shape[4:])

    return (image(rgb), image(seg), jnp.maximum(count - scene.pool, 0).astype(jnp.int32),
            camera_counts, shadow_counts)


def _render_all(params, scene, data):
    geom_xpos = jnp.asarray(data.geom_xpos, jnp.float32)
    geom_xmat = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)
    cams = jnp.asarray(scene.camera_ids, jnp.int32)
    cam_xpos = jnp.asarray(data.cam_xpos, jnp.float32)[cams]
    cam_xmat = jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3)[cams]
    return jax.vmap(_render_camera, in_axes=(None, None, None, None, 0, 0, 0))(
        params, scene, geom_xpos, geom_xmat, params.fovy, cam_xpos, cam_xmat)


def render(params: RenderParams, scene: RenderScene, data) -> Frames:
    """One env's images from `data` (mjx.Data after kinematics, or Poses): Frames(rgb
    [C, H, W, 3] uint8, segmentation [C, H, W] int32)."""
    rgb, seg = _render_all(params, scene, data)[:2]
    return Frames(rgb=rgb, segmentation=seg)


def overflow(params: RenderParams, scene: RenderScene, data) -> jax.Array:
    """[C] int32: per camera, the tiles over the candidate limits that the pool did not take
    (their pixels may be wrong). 0 everywhere: every ray met the geoms it would meet with
    cull=False (the images then differ at most where two distances agree to float rounding)."""
    return _render_all(params, scene, data)[2]


def candidate_counts(params: RenderParams, scene: RenderScene, data):
    """How many geoms of each type the scene has (GEOM_TYPES order, those present) each tile's
    rays would test without a limit: (camera rays [C, tiles, types], shadow rays [C, shadow
    lights, tiles, types]), tiles row-major. For choosing the limits; needs cull=True."""
    if not scene.cull:
        raise ValueError("candidate_counts needs a RenderScene with cull=True")
    unlimited = (np.iinfo(np.int32).max,) * len(GEOM_TYPES)
    scene = scene.replace(candidates=unlimited, shadow_candidates=unlimited, pool=0)
    return _render_all(params, scene, data)[3:]


__all__ = ["DEFAULT_CAMERAS", "Frames", "Poses", "RenderParams", "RenderScene", "candidate_counts",
           "default_params", "overflow", "render", "visible_rgba"]
