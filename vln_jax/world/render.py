"""Pure-JAX ray caster over a house (:class:`SceneArrays`): RGB, depth and semantic images.

Written for ONE ray (:func:`cast_ray`), vmapped over the pixels of one camera (:func:`render`)
and over environments (:func:`render_batch`, every env in its own house).

Geometry: masked axis-aligned boxes (slab test), vertical cylinders (side + entering cap), the
floor plane z = 0 (seen from above) and the ceiling plane z = ``ceiling_height`` (seen from
below). The nearest hit with ``T_MIN < t <= max_t`` wins. A camera *inside* a box or cylinder
does not see that primitive (only entering hits count, like back-face culling).

How it stays fast on a GPU
--------------------------
Per ray the work is ``[primitives]`` elementwise tests followed by one variadic
(min, argmin) reduction per primitive class (:func:`_min_argmin`, a single ``lax.reduce`` over
(t, index) pairs). Vmapped over rays this is a ``[rays, primitives]`` elementwise computation
feeding a row reduction, which XLA fuses into one reduction kernel per class: the
``[rays x primitives]`` intermediate is never written to memory, and there are no gathers inside
the reduction (primitive data is read by broadcast; per-ray constants like 1/d are hoisted out
of it). Only the single winning primitive's attributes are gathered afterwards (O(1) per ray).
Per-scene constants (box lo/hi corners, r^2, cylinder z range) are computed once per house:
inside ``vmap`` over rays the scene is unbatched, so those ops stay unbatched. They are kept as
a structure of arrays (one [N] array per coordinate): with [N, 3] arrays sliced per axis, XLA on
GPU materialised a [B, rays, NB] t_near array (3.3 GB for 64 x 224 x 224 x 256 boxes) instead
of fusing it into the reduction; check ``jax.jit(render_batch).lower(...).compile().as_text()``
for ``[B, H*W, NB]`` shapes after changing the tests.

FLOPs per ray-primitive test (every add/sub/mul/min/max/compare/and/select/sqrt counts as 1)
-----------------------------------------------------------------------------------------
All rays of a camera share its origin, so the origin-only terms (box ``lo - o``, ``hi - o``;
cylinder ``o - c`` and ``|o - c|^2 - r^2``) are per camera, not per ray: XLA hoists them out
of the ray loop (seen in the GPU HLO). Per ray and primitive what remains is:

Box (slab): 6 mul (* 1/d) + 3 min + 3 max (per-axis entering/leaving t) + 2 max (t_near) +
2 min (t_far) + 2 compare + 2 and (t_near <= t_far, t_near > T_MIN, mask) + 1 select +
7 for the (min, argmin) combine (3 compare, and, or, 2 select) = **28** (``FLOPS_PER_BOX``;
34 with the 6 hoisted subtractions).
Cylinder: 3 (b = ox dx + oy dy) + 3 (disc = b^2 - a c) + 1 max + 1 sqrt + 3 (t_side) + 2 (z at
t_side) + 4 compare + 4 and (side valid) + 1 select (entering cap) + 2 (t_cap) + 4 (cap hit xy)
+ 4 (cap radius^2 <= r^2) + 2 (cap valid) + 3 (nearer of side/cap) + 1 (mask) + 7 (combine)
= **45** (``FLOPS_PER_CYLINDER``; 51 with the 6 hoisted ones).
Per-ray fixed work (rotation, 1/d, planes, the winner's attributes, two room lookups over 8
rooms, patterns, shading) is about ``FLOPS_PER_RAY_FIXED`` = 450. Total per ray
~= 28 NB + 45 NC + 450: with the paper budget (NB = 256, NC = 48) ~ 9.8 kFLOP per ray, so a
224 x 224 frame is ~ 0.49 GFLOP (``flops_per_frame``). None of it is matmul work: compare it
with the FP32 (non-tensor-core) peak.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from vln_jax.config import CameraConfig
from vln_jax.world import scene_arrays as sa
from vln_jax.world.camera import check_pose, pose_valid, quat_to_mat, ray_directions, rotate
from vln_jax.world.catalog import CAT_CEILING, CAT_FLOOR, CAT_VOID, CAT_WALL, CEILING_RGB

# Primitive kinds of a hit.
KIND_NONE, KIND_BOX, KIND_CYLINDER, KIND_FLOOR, KIND_CEILING = 0, 1, 2, 3, 4

T_MIN = 1e-4  # metres: hits closer than this along the ray are ignored
_TINY = 1e-9  # |d_i| below this is replaced by +_TINY so 1/d stays finite

# Shading: Lambert with a fixed "sun" + ambient + a small headlight (light at the camera).
SUN_DIR = tuple(
    np.array([0.35, 0.25, 0.90]) / np.linalg.norm([0.35, 0.25, 0.90])
)  # towards the light
AMBIENT = 0.45
SUN = 0.35
HEADLIGHT = 0.30
WALL_PROBE = 0.05  # metres: a wall takes the style of the room containing hit + 0.05 * normal
OUTSIDE_FLOOR_RGB = (0.5, 0.5, 0.5)  # floor outside every room

FLOPS_PER_BOX = 28
FLOPS_PER_CYLINDER = 45
FLOPS_PER_RAY_FIXED = 450


def flops_per_ray(n_boxes: int, n_cylinders: int) -> int:
    """FLOPs of one ray against a house of this budget (see the module docstring)."""
    return FLOPS_PER_BOX * n_boxes + FLOPS_PER_CYLINDER * n_cylinders + FLOPS_PER_RAY_FIXED


def flops_per_frame(cfg: CameraConfig, n_boxes: int, n_cylinders: int) -> int:
    return cfg.width * cfg.height * flops_per_ray(n_boxes, n_cylinders)


class Hit(NamedTuple):
    """What one ray hits (the nearest surface)."""

    t: jax.Array  # [] float32 metres along the unit ray; inf when nothing is hit within max_t
    normal: jax.Array  # [3] float32 unit outward surface normal, world frame (0 on no hit)
    kind: jax.Array  # [] int32 KIND_* of the primitive
    index: jax.Array  # [] int32 primitive index within its kind (box/cylinder index), -1 otherwise
    rgb: jax.Array  # [3] float32 shaded colour in [0, 1] (black on no hit)
    obj: jax.Array  # [] int32 object id, -1 for walls/floor/ceiling/no hit
    cat: jax.Array  # [] int32 category id (catalog.CATEGORY_NAMES), CAT_VOID on no hit
    region: jax.Array  # [] int32 room id, -1 when none


class Frame(NamedTuple):
    """One camera image (batch: leading axis B on every field)."""

    rgb: jax.Array  # [H, W, 3] uint8
    depth: jax.Array  # [H, W] float32 metres, z-buffer depth clipped to max_depth; NaN if not valid
    semantic: jax.Array  # [H, W, 3] int32 (object id, category id, region id); -1 if not valid
    valid: jax.Array  # [] bool: False when the camera pose was non-finite (the images are poison)


class _Prep(NamedTuple):
    """Per-house constants of the ray tests (computed once per scene, outside the ray vmap).

    Structure of arrays (one [N] array per coordinate): the ray tests then never slice a minor
    axis of size 3, which keeps XLA (GPU) fusing the [rays, primitives] tests into the reduction
    instead of materialising a [rays, primitives] array.
    """

    lo: tuple[jax.Array, jax.Array, jax.Array]  # 3 x [NB] box min corner (x, y, z)
    hi: tuple[jax.Array, jax.Array, jax.Array]  # 3 x [NB] box max corner
    cx: jax.Array  # [NC] cylinder axis x
    cy: jax.Array  # [NC] cylinder axis y
    r2: jax.Array  # [NC] radius^2
    zlo: jax.Array  # [NC] bottom cap z
    zhi: jax.Array  # [NC] top cap z


def _prepare(scene: sa.SceneArrays) -> _Prep:
    c = scene.box_center.astype(jnp.float32)  # [NB, 3]
    h = scene.box_half.astype(jnp.float32)  # [NB, 3]
    cc = scene.cyl_center.astype(jnp.float32)  # [NC, 3]
    hh = scene.cyl_half_height.astype(jnp.float32)  # [NC]
    r = scene.cyl_radius.astype(jnp.float32)  # [NC]
    lo, hi = c - h, c + h  # [NB, 3]
    return _Prep(
        lo=(lo[:, 0], lo[:, 1], lo[:, 2]),
        hi=(hi[:, 0], hi[:, 1], hi[:, 2]),
        cx=cc[:, 0],
        cy=cc[:, 1],
        r2=r * r,
        zlo=cc[:, 2] - hh,
        zhi=cc[:, 2] + hh,
    )


def _take(prep: _Prep, ib: jax.Array, ic: jax.Array) -> _Prep:
    """The winning box ib and cylinder ic of a ray (scalar leaves)."""
    return _Prep(
        lo=tuple(x[ib] for x in prep.lo),
        hi=tuple(x[ib] for x in prep.hi),
        cx=prep.cx[ic],
        cy=prep.cy[ic],
        r2=prep.r2[ic],
        zlo=prep.zlo[ic],
        zhi=prep.zhi[ic],
    )


def _min_argmin(t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(min, first argmin) of t [N] in ONE variadic reduction (fuses with its producer)."""
    n = t.shape[-1]
    idx = lax.iota(jnp.int32, n)  # [N]

    def comb(a, b):
        (ta, ia), (tb, ib) = a, b
        take_b = (tb < ta) | ((tb == ta) & (ib < ia))
        return jnp.where(take_b, tb, ta), jnp.where(take_b, ib, ia)

    return lax.reduce((t, idx), (jnp.float32(jnp.inf), jnp.int32(n)), comb, (t.ndim - 1,))


# ---------------------------------------------------------------------------------------------
# Primitive tests (broadcast over primitives: the same code tests all of them or just the winner)
# ---------------------------------------------------------------------------------------------


def _box_test(o, inv, lo, hi):
    """Slab test. o, inv: [3]; lo, hi: 3 x [...] -> (t_near [...], t_far [...], per-axis entering t 3 x [...])."""
    tn, tf = [], []
    for k in range(3):  # the 3 axes (not primitives): unrolled elementwise code
        t1 = (lo[k] - o[k]) * inv[k]  # [...]
        t2 = (hi[k] - o[k]) * inv[k]  # [...]
        tn.append(jnp.minimum(t1, t2))  # [...] entering t along axis k
        tf.append(jnp.maximum(t1, t2))  # [...] leaving t along axis k
    t_near = jnp.maximum(jnp.maximum(tn[0], tn[1]), tn[2])  # [...]
    t_far = jnp.minimum(jnp.minimum(tf[0], tf[1]), tf[2])  # [...]
    return t_near, t_far, tn


def _cyl_test(o, d, inv_a, inv_dz, cx, cy, r2, zlo, zhi):
    """Vertical cylinder. o, d: [3]; cx, cy, r2, zlo, zhi: [...].

    Returns (t_side [...], side_ok [...] bool, t_cap [...], cap_ok [...] bool).
    """
    ox = o[0] - cx  # [...]
    oy = o[1] - cy  # [...]
    a = d[0] * d[0] + d[1] * d[1]  # [] (per ray)
    b = ox * d[0] + oy * d[1]  # [...]
    c = ox * ox + oy * oy - r2  # [...]
    disc = b * b - a * c  # [...]
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) * inv_a  # [...] entering root
    z_side = o[2] + t_side * d[2]  # [...]
    side_ok = (disc >= 0.0) & (a > 1e-12) & (t_side > T_MIN) & (z_side >= zlo) & (z_side <= zhi)
    z_cap = jnp.where(d[2] > 0.0, zlo, zhi)  # [...] the cap the ray enters through
    t_cap = (z_cap - o[2]) * inv_dz  # [...]
    px = ox + t_cap * d[0]  # [...]
    py = oy + t_cap * d[1]  # [...]
    cap_ok = (t_cap > T_MIN) & (px * px + py * py <= r2)
    return t_side, side_ok, t_cap, cap_ok


def _safe_inv(d: jax.Array) -> jax.Array:
    """1 / d with |d| < _TINY replaced by +_TINY (finite everywhere). d: [...] -> [...]."""
    return 1.0 / jnp.where(jnp.abs(d) < _TINY, _TINY, d)


# ---------------------------------------------------------------------------------------------
# Rooms and patterns
# ---------------------------------------------------------------------------------------------


def room_at(scene: sa.SceneArrays, x: jax.Array, y: jax.Array) -> jax.Array:
    """Index of the first (masked) room whose rect contains (x, y), else -1. x, y: [] -> [] int32."""
    r = scene.room_rect  # [NR, 4]
    nr = r.shape[0]
    inside = (
        scene.room_mask & (x >= r[:, 0]) & (x <= r[:, 2]) & (y >= r[:, 1]) & (y <= r[:, 3])
    )  # [NR]
    first = jnp.min(jnp.where(inside, jnp.arange(nr, dtype=jnp.int32), nr))  # [] one reduction
    return jnp.where(first < nr, first, jnp.int32(-1))


def _frac(x):
    return x - jnp.floor(x)


def pattern_factor(pattern: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Brightness factor of surface pattern ``pattern`` (PATTERN_*) at in-plane coords (a, b) metres.

    ``a`` is the horizontal coordinate along the surface, ``b`` the other one (vertical on walls,
    world y on floors). pattern, a, b: [] -> [] float32.
    """
    # checker: 0.5 m square tiles
    ia = jnp.floor(a / 0.5).astype(jnp.int32)
    ib = jnp.floor(b / 0.5).astype(jnp.int32)
    checker = jnp.where(((ia + ib) & 1) == 0, 1.0, 0.82)
    # planks: 0.18 m wide along a, 1.2 m long, seams staggered row by row, per-plank tone
    row = jnp.floor(b / 0.18)
    s = a / 1.2 + 0.37 * row
    col = jnp.floor(s)
    h = (row.astype(jnp.int32) * 73856093) ^ (col.astype(jnp.int32) * 19349663)
    tone = 0.88 + 0.12 * ((h >> 7) & 255).astype(jnp.float32) / 255.0
    seam = (_frac(b / 0.18) < 0.06) | (_frac(s) < 0.012)
    planks = jnp.where(seam, 0.62, tone)
    # stripes: vertical stripes, 0.2 m period along the horizontal coordinate
    stripes = jnp.where(_frac(a / 0.2) < 0.5, 1.0, 0.86)
    # grid: thin grout lines every 0.3 m
    grid = jnp.where((_frac(a / 0.3) < 0.04) | (_frac(b / 0.3) < 0.04), 0.7, 1.0)
    factors = jnp.stack([jnp.float32(1.0), checker, planks, stripes, grid])  # [N_PATTERNS]
    return jnp.sum(jnp.where(jnp.arange(sa.N_PATTERNS) == pattern, factors, 0.0))


# ---------------------------------------------------------------------------------------------
# One ray
# ---------------------------------------------------------------------------------------------


def cast_ray(
    scene: sa.SceneArrays, origin: jax.Array, direction: jax.Array, max_depth: jax.Array
) -> Hit:
    """Nearest surface along ONE ray ``origin + t * direction``, ``T_MIN < t <= max_depth``.

    scene: one house (unbatched leaves); origin: [3] metres world; direction: [3] unit vector
    (t is in metres only if it is unit); max_depth: [] metres along the ray.
    """
    o = origin.astype(jnp.float32)  # [3]
    d = direction.astype(jnp.float32)  # [3]
    prep = _prepare(scene)
    inv = _safe_inv(d)  # [3]
    a = d[0] * d[0] + d[1] * d[1]  # []
    inv_a = 1.0 / jnp.maximum(a, 1e-12)  # []
    inv_dz = inv[2]  # []

    # --- boxes: [NB] tests -> one (min, argmin) reduction
    t_near, t_far, _ = _box_test(o, inv, prep.lo, prep.hi)  # [NB] each
    box_ok = scene.box_mask & (t_near <= t_far) & (t_near > T_MIN)  # [NB]
    tb, ib = _min_argmin(jnp.where(box_ok, t_near, jnp.inf))  # [], []

    # --- cylinders: [NC] tests -> one (min, argmin) reduction
    ts, side_ok, tc, cap_ok = _cyl_test(
        o, d, inv_a, inv_dz, prep.cx, prep.cy, prep.r2, prep.zlo, prep.zhi
    )
    t_cyl = jnp.minimum(jnp.where(side_ok, ts, jnp.inf), jnp.where(cap_ok, tc, jnp.inf))  # [NC]
    tcy, icy = _min_argmin(jnp.where(scene.cyl_mask, t_cyl, jnp.inf))  # [], []

    # --- planes
    ceil_h = scene.ceiling_height.astype(jnp.float32)  # []
    t_floor = jnp.where((d[2] < 0.0) & (o[2] > 0.0), -o[2] * inv_dz, jnp.inf)  # []
    t_ceil = jnp.where((d[2] > 0.0) & (o[2] < ceil_h), (ceil_h - o[2]) * inv_dz, jnp.inf)  # []

    cand = jnp.stack([tb, tcy, t_floor, t_ceil])  # [4] in KIND order 1..4
    t_best, which = _min_argmin(cand)
    hit = (t_best <= max_depth) & (t_best > T_MIN) & jnp.isfinite(t_best)  # []
    kind = jnp.where(hit, which + 1, KIND_NONE).astype(jnp.int32)  # []
    t = jnp.where(hit, t_best, jnp.inf)  # []
    t_safe = jnp.where(hit, t_best, 0.0)  # [] finite for the shading maths
    p = o + t_safe * d  # [3] hit point

    # --- winning box: normal from the entering axis, attributes by one gather
    ibs = jnp.minimum(ib, scene.box_center.shape[0] - 1)
    ics = jnp.minimum(icy, scene.cyl_center.shape[0] - 1)
    win = _take(prep, ibs, ics)
    _, _, tn = _box_test(o, inv, win.lo, win.hi)  # 3 x []
    axis = jnp.argmax(jnp.stack(tn))  # [] entering axis
    n_box = -jnp.sign(jnp.where(jnp.abs(d) < _TINY, _TINY, d)) * (jnp.arange(3) == axis)  # [3]
    is_wall = scene.box_cat[ibs] == CAT_WALL
    wall_room = room_at(scene, p[0] + WALL_PROBE * n_box[0], p[1] + WALL_PROBE * n_box[1])
    wr = jnp.maximum(wall_room, 0)
    use_room = is_wall & (wall_room >= 0)
    box_rgb = jnp.where(use_room, scene.room_wall_rgb[wr], scene.box_rgb[ibs])  # [3]
    box_pat = jnp.where(use_room, scene.room_wall_pattern[wr], scene.box_pattern[ibs])
    box_region = jnp.where(use_room, wall_room, scene.box_region[ibs])
    ax_x = jnp.abs(n_box[0]) > 0.5
    ax_z = jnp.abs(n_box[2]) > 0.5
    box_a = jnp.where(ax_x, p[1], p[0])  # horizontal in-plane coordinate of the face
    box_b = jnp.where(ax_z, p[1], p[2])

    # --- winning cylinder: side or cap
    ts1, sok1, tc1, cok1 = _cyl_test(o, d, inv_a, inv_dz, win.cx, win.cy, win.r2, win.zlo, win.zhi)
    on_side = sok1 & (~cok1 | (ts1 <= tc1))
    rel = p[:2] - jnp.stack([win.cx, win.cy])  # [2]
    rad = jnp.sqrt(jnp.maximum(win.r2, 1e-12))
    n_side = jnp.concatenate([rel / rad, jnp.zeros((1,))])  # [3]
    n_cap = jnp.array([0.0, 0.0, 1.0]) * jnp.where(d[2] > 0.0, -1.0, 1.0)  # [3]
    n_cyl = jnp.where(on_side, n_side, n_cap)  # [3]
    cyl_a = jnp.where(on_side, jnp.arctan2(rel[1], rel[0]) * rad, p[0])
    cyl_b = jnp.where(on_side, p[2], p[1])

    # --- floor / ceiling: styled by the room under / over the hit point
    room = room_at(scene, p[0], p[1])  # []
    rr = jnp.maximum(room, 0)
    floor_rgb = jnp.where(
        room >= 0, scene.room_floor_rgb[rr], jnp.asarray(OUTSIDE_FLOOR_RGB)
    )  # [3]
    floor_pat = jnp.where(room >= 0, scene.room_floor_pattern[rr], sa.PATTERN_PLAIN)

    # --- select by kind (order: none, box, cyl, floor, ceiling)
    def pick(*vals):
        return jnp.select(
            [kind == KIND_BOX, kind == KIND_CYLINDER, kind == KIND_FLOOR, kind == KIND_CEILING],
            list(vals[1:]),
            vals[0],
        )

    up, down = jnp.array([0.0, 0.0, 1.0]), jnp.array([0.0, 0.0, -1.0])
    normal = jnp.stack([pick(0.0, n_box[k], n_cyl[k], up[k], down[k]) for k in range(3)])  # [3]
    base = jnp.stack(
        [
            pick(0.0, box_rgb[k], scene.cyl_rgb[ics][k], floor_rgb[k], CEILING_RGB[k])
            for k in range(3)
        ]
    )  # [3]
    pat = pick(sa.PATTERN_PLAIN, box_pat, sa.PATTERN_PLAIN, floor_pat, sa.PATTERN_PLAIN)
    ca = pick(0.0, box_a, cyl_a, p[0], p[0])
    cb = pick(0.0, box_b, cyl_b, p[1], p[1])
    obj = pick(-1, scene.box_obj[ibs], scene.cyl_obj[ics], -1, -1).astype(jnp.int32)
    cat = pick(CAT_VOID, scene.box_cat[ibs], scene.cyl_cat[ics], CAT_FLOOR, CAT_CEILING).astype(
        jnp.int32
    )
    region = pick(-1, box_region, scene.cyl_region[ics], room, room).astype(jnp.int32)
    index = pick(-1, ib, icy, -1, -1).astype(jnp.int32)

    lambert = jnp.maximum(jnp.dot(normal, jnp.asarray(SUN_DIR, jnp.float32)), 0.0)
    head = jnp.maximum(-jnp.dot(normal, d), 0.0)
    light = AMBIENT + SUN * lambert + HEADLIGHT * head
    rgb = jnp.clip(base * pattern_factor(pat, ca, cb) * light, 0.0, 1.0)  # [3]
    rgb = jnp.where(hit, rgb, 0.0)
    return Hit(t=t, normal=normal, kind=kind, index=index, rgb=rgb, obj=obj, cat=cat, region=region)


# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------


def render(
    scene: sa.SceneArrays, cam_pos: jax.Array, cam_quat: jax.Array, cfg: CameraConfig
) -> Frame:
    """Render one camera in one house.

    scene: one house; cam_pos: [3] metres world; cam_quat: [4] (w, x, y, z) camera -> world
    (camera frame x forward, y left, z up; see camera.py); cfg: static CameraConfig.
    A non-finite pose gives ``valid = False``, depth all NaN and semantic all -1 (never a silently
    black image); host code should call :func:`render_checked`, which raises instead.
    """
    dirs_cam = jnp.asarray(ray_directions(cfg).reshape(-1, 3))  # [R, 3] R = H * W
    cos_axis = dirs_cam[:, 0]  # [R] cosine to the optical axis
    valid = pose_valid(cam_pos, cam_quat)  # []
    pos = jnp.where(valid, cam_pos, 0.0).astype(jnp.float32)  # [3] keep the maths finite
    quat = jnp.where(valid, cam_quat, jnp.array([1.0, 0.0, 0.0, 0.0])).astype(jnp.float32)  # [4]
    dirs = rotate(quat_to_mat(quat), dirs_cam)  # [R, 3] world frame
    max_t = cfg.max_depth / cos_axis  # [R] ray length at which depth reaches max_depth
    hits = jax.vmap(cast_ray, in_axes=(None, None, 0, 0))(scene, pos, dirs, max_t)
    depth = jnp.where(
        hits.kind != KIND_NONE, jnp.minimum(hits.t * cos_axis, cfg.max_depth), cfg.max_depth
    )
    depth = jnp.where(valid, depth, jnp.nan).astype(jnp.float32)  # [R]
    rgb = jnp.round(hits.rgb * 255.0).astype(jnp.uint8)  # [R, 3]
    sem = jnp.stack([hits.obj, hits.cat, hits.region], axis=-1)  # [R, 3]
    sem = jnp.where(valid, sem, -1).astype(jnp.int32)
    h, w = cfg.height, cfg.width
    return Frame(
        rgb=rgb.reshape(h, w, 3),
        depth=depth.reshape(h, w),
        semantic=sem.reshape(h, w, 3),
        valid=valid,
    )


def render_batch(
    scenes: sa.SceneArrays, cam_pos: jax.Array, cam_quat: jax.Array, cfg: CameraConfig
) -> Frame:
    """Render B cameras, each in its own house. scenes: leaves [B, ...]; cam_pos [B, 3];
    cam_quat [B, 4] -> Frame with a leading B axis."""
    return jax.vmap(functools.partial(render, cfg=cfg))(scenes, cam_pos, cam_quat)


render_jit = jax.jit(render, static_argnames=("cfg",))
render_batch_jit = jax.jit(render_batch, static_argnames=("cfg",))


def render_checked(scene: sa.SceneArrays, cam_pos, cam_quat, cfg: CameraConfig) -> Frame:
    """Host-side render that raises ValueError on a non-finite camera pose.

    Unbatched (cam_pos [3]) renders one camera; batched (cam_pos [B, 3], scene leaves [B, ...])
    renders B. Checks the concrete pose before rendering and ``Frame.valid`` after.
    """
    check_pose(cam_pos, cam_quat)
    batched = np.ndim(cam_pos) == 2
    fn = render_batch_jit if batched else render_jit
    frame = fn(
        scene, jnp.asarray(cam_pos, jnp.float32), jnp.asarray(cam_quat, jnp.float32), cfg=cfg
    )
    ok = np.asarray(frame.valid)
    if not np.all(ok):
        raise ValueError(
            f"camera pose is non-finite at batch index {np.argwhere(~np.atleast_1d(ok)).ravel().tolist()}"
        )
    return frame
