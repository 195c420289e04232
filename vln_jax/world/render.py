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
with the FP32 (non-tensor-core) peak. The tiled path's count is :func:`flops_per_frame_tiled`.

Tiles (what :func:`render` does; :func:`render_bruteforce` is the path above)
---------------------------------------------------------------------------
Testing every primitive is wasted work: a 16 x 16 pixel tile of a head camera in a generated
house can be hit by ~3-4 of its ~60 real boxes on average. So per camera the image is cut into
tiles of ``Tiling.tile_h x tile_w`` pixels (:func:`default_tiling`: the divisor of each side
nearest ``TILE_PX`` = 16, e.g. 196 tiles at 224 px, 16 at 64 px) and:
1. Frustum of each tile: 4 side planes through the camera centre and the tile's outer pixel
   *edges* (half a pixel outside its outermost rays), the near plane (depth 0) and the far
   plane (z-buffer depth ``max_depth``: rays stop at t = max_depth / cos exactly there).
2. Conservative p-vertex test of every primitive's AABB (boxes: the box; cylinders: their
   bounding box), grown by ``CULL_MARGIN`` = 2 cm against float32 rounding; masked (padded)
   primitives are always culled. A primitive is culled only if it lies entirely outside one
   plane, so no ray of the tile can hit it within its max_t.
3. Stable compaction (``lax.top_k`` on distinct integer scores) of the kept primitives into
   ``BOX_SLOTS`` = 32 box and ``CYL_SLOTS`` = 8 cylinder slots per tile, in increasing index
   order; their constants are gathered into [tiles, M] arrays and each tile's rays test only
   those (same elementwise + variadic (min, argmin) reduction, the tile's data broadcast along
   its rays). Increasing order keeps the first-index tie-break, so the winner, t, normal and
   every output are bit-identical to the brute-force path (culled primitives could only have
   won with t > max_t, which is a miss either way; the index of a miss is never read).
4. Exactness fallback (:func:`_render_many`, decided once per batch, outside any vmap; the
   custom vmap rule of :func:`render` flattens vmapped calls into one batch so it stays a real
   branch): if no camera has a tile with more kept primitives than slots, the tiled frames are
   returned; if 1..K cameras overflow (K = ceil(B / ``FALLBACK_FRACTION_INV``), 1/32 of the
   batch), those K are gathered and re-rendered by brute force and scattered back; if more than K
   overflow, the whole batch is rendered by brute force. Always exact; only the speed changes.
Slots and tile size come from measured statistics (200 free-floor head-camera poses in 10
generated houses, budget 128 + 32): kept boxes per 16 x 16 tile mean 2.5 (224 px) / 4.2 (64 px),
max 24 / 36; cameras with a tile over 32 boxes or 8 cylinders: 0% (224 px) / 0.5% (64 px).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from vln_jax.config import CameraConfig
from vln_jax.sim_jit import sim_jit
from vln_jax.world import scene_arrays as sa
from vln_jax.world.camera import (
    check_pose,
    intrinsics,
    pose_valid,
    quat_to_mat,
    ray_directions,
    rotate,
)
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
FLOPS_CULL_PER_TILE_PRIM = 53  # 4 side planes x (3 mul + 2 add + 3 mul + 3 add + compare + and) + 1
FLOPS_CULL_PER_PRIM = 20  # per camera: c - o (3), depth of centre and extent (10), near/far (7)
FLOPS_COMPACT_PER_PRIM = (
    4  # per tile and primitive: score (select, 2 add) + count add; top_k not counted
)

# Tiling (see "Tiles" in the module docstring).
TILE_PX = 16  # target tile side, pixels (the divisor of each image side nearest to it)
BOX_SLOTS = 32  # M_B: boxes tested per tile
CYL_SLOTS = 8  # M_C: cylinders tested per tile
CULL_MARGIN = 0.02  # metres added to every AABB half extent before the frustum test
FALLBACK_FRACTION_INV = 32  # up to ceil(B / 32) overflowing cameras are re-rendered alone


def flops_per_ray(n_boxes: int, n_cylinders: int) -> int:
    """FLOPs of one ray against a house of this budget (see the module docstring)."""
    return FLOPS_PER_BOX * n_boxes + FLOPS_PER_CYLINDER * n_cylinders + FLOPS_PER_RAY_FIXED


def flops_per_frame(cfg: CameraConfig, n_boxes: int, n_cylinders: int) -> int:
    """FLOPs of one brute-force frame (:func:`render_bruteforce`): every ray tests every primitive."""
    return cfg.width * cfg.height * flops_per_ray(n_boxes, n_cylinders)


def flops_per_frame_tiled(
    cfg: CameraConfig,
    n_boxes: int,
    n_cylinders: int,
    kept_boxes: float | None = None,
    kept_cylinders: float | None = None,
    tiling: Tiling | None = None,
) -> float:
    """FLOPs of one tiled frame (:func:`render` without fallback) in a house of budget
    (n_boxes, n_cylinders): per tile, culling + compaction of every primitive; per ray, the tests
    of ``kept_boxes`` / ``kept_cylinders`` primitives + the fixed work; per camera, the per-
    primitive near/far terms. Leave kept_* None for the work executed (every ray tests all the
    tile's slots, used or not); pass the measured mean kept counts (:func:`culling_summary`) for
    the useful work.
    """
    tiling = tiling or default_tiling(cfg)
    mb = min(tiling.box_slots, n_boxes) if kept_boxes is None else kept_boxes
    mc = min(tiling.cyl_slots, n_cylinders) if kept_cylinders is None else kept_cylinders
    rays = cfg.width * cfg.height
    tiles = rays // (tiling.tile_h * tiling.tile_w)
    n = n_boxes + n_cylinders
    per_tile = n * (FLOPS_CULL_PER_TILE_PRIM + FLOPS_COMPACT_PER_PRIM)
    return rays * (FLOPS_PER_BOX * mb + FLOPS_PER_CYLINDER * mc + FLOPS_PER_RAY_FIXED) + (
        tiles * per_tile + n * FLOPS_CULL_PER_PRIM
    )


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


def pattern_terms(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Brightness factors (checker, planks, stripes, grid) at surface coordinates a, b (any
    shape, elementwise). Shared by :func:`pattern_factor` and the Pallas kernel."""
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
    return checker, planks, stripes, grid


def pattern_factor(pattern: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Brightness factor of surface pattern ``pattern`` (PATTERN_*) at in-plane coords (a, b) metres.

    ``a`` is the horizontal coordinate along the surface, ``b`` the other one (vertical on walls,
    world y on floors). pattern, a, b: [] -> [] float32.
    """
    checker, planks, stripes, grid = pattern_terms(a, b)
    factors = jnp.stack([jnp.float32(1.0), checker, planks, stripes, grid])  # [N_PATTERNS]
    return jnp.sum(jnp.where(jnp.arange(sa.N_PATTERNS) == pattern, factors, 0.0))


# ---------------------------------------------------------------------------------------------
# One ray
# ---------------------------------------------------------------------------------------------


class _Ray(NamedTuple):
    """Per-ray constants of the primitive tests."""

    o: jax.Array  # [3] origin, metres world
    d: jax.Array  # [3] direction (unit)
    inv: jax.Array  # [3] safe 1 / d
    inv_a: jax.Array  # [] 1 / (dx^2 + dy^2) (cylinder sides)
    inv_dz: jax.Array  # [] safe 1 / dz


def _ray(origin: jax.Array, direction: jax.Array) -> _Ray:
    o = origin.astype(jnp.float32)  # [3]
    d = direction.astype(jnp.float32)  # [3]
    inv = _safe_inv(d)  # [3]
    a = d[0] * d[0] + d[1] * d[1]  # []
    inv_a = 1.0 / jnp.maximum(a, 1e-12)  # []
    return _Ray(o=o, d=d, inv=inv, inv_a=inv_a, inv_dz=inv[2])


def _nearest_box(ray: _Ray, lo, hi, mask) -> tuple[jax.Array, jax.Array]:
    """(t, first index) of the nearest entering box hit over boxes lo, hi: 3 x [N], mask [N]."""
    t_near, t_far, _ = _box_test(ray.o, ray.inv, lo, hi)  # [N] each
    box_ok = mask & (t_near <= t_far) & (t_near > T_MIN)  # [N]
    return _min_argmin(jnp.where(box_ok, t_near, jnp.inf))  # [], []


def _nearest_cyl(ray: _Ray, cx, cy, r2, zlo, zhi, mask) -> tuple[jax.Array, jax.Array]:
    """(t, first index) of the nearest entering cylinder hit over cylinders [N] (mask [N])."""
    ts, side_ok, tc, cap_ok = _cyl_test(ray.o, ray.d, ray.inv_a, ray.inv_dz, cx, cy, r2, zlo, zhi)
    t_cyl = jnp.minimum(jnp.where(side_ok, ts, jnp.inf), jnp.where(cap_ok, tc, jnp.inf))  # [N]
    return _min_argmin(jnp.where(mask, t_cyl, jnp.inf))  # [], []


def cast_ray(
    scene: sa.SceneArrays, origin: jax.Array, direction: jax.Array, max_depth: jax.Array
) -> Hit:
    """Nearest surface along ONE ray ``origin + t * direction``, ``T_MIN < t <= max_depth``.

    scene: one house (unbatched leaves); origin: [3] metres world; direction: [3] unit vector
    (t is in metres only if it is unit); max_depth: [] metres along the ray.
    Tests every primitive of the house (the brute-force path; :func:`render` culls per tile).
    """
    ray = _ray(origin, direction)
    prep = _prepare(scene)
    tb, ib = _nearest_box(ray, prep.lo, prep.hi, scene.box_mask)  # [NB] tests -> one reduction
    tcy, icy = _nearest_cyl(
        ray, prep.cx, prep.cy, prep.r2, prep.zlo, prep.zhi, scene.cyl_mask
    )  # [NC] tests -> one reduction
    return _shade(scene, prep, ray, max_depth, tb, ib, tcy, icy)


def _shade(
    scene: sa.SceneArrays,
    prep: _Prep,
    ray: _Ray,
    max_depth: jax.Array,
    tb: jax.Array,
    ib: jax.Array,
    tcy: jax.Array,
    icy: jax.Array,
) -> Hit:
    """The Hit of one ray given its nearest box (tb [], ib [] index into the house's boxes) and
    nearest cylinder (tcy, icy): planes, the winner's normal, style, semantics and shading.

    When tb (tcy) is inf the index is never read into the result (any in-range value works).
    """
    o, d, inv, inv_a, inv_dz = ray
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
# Tiles: frusta, culling, compaction
# ---------------------------------------------------------------------------------------------


class Tiling(NamedTuple):
    """Static tiling of a camera (hashable: pass it as a static argument)."""

    tile_h: int  # pixels per tile, vertically (divides cfg.height)
    tile_w: int  # pixels per tile, horizontally (divides cfg.width)
    box_slots: int  # M_B: boxes a tile's rays test (static bound on the kept boxes of a tile)
    cyl_slots: int  # M_C: cylinders a tile's rays test


def _divisor_near(n: int, target: int) -> int:
    """The divisor of n nearest to target (the smaller one on a tie)."""
    divs = [k for k in range(1, n + 1) if n % k == 0]
    return min(divs, key=lambda k: (abs(k - target), k))


def default_tiling(cfg: CameraConfig) -> Tiling:
    """Tiles of about TILE_PX x TILE_PX pixels (a divisor of each image side), BOX_SLOTS /
    CYL_SLOTS slots per tile (capped at the scene budget at trace time)."""
    return Tiling(
        tile_h=_divisor_near(cfg.height, TILE_PX),
        tile_w=_divisor_near(cfg.width, TILE_PX),
        box_slots=BOX_SLOTS,
        cyl_slots=CYL_SLOTS,
    )


def _check_tiling(cfg: CameraConfig, tiling: Tiling) -> None:
    if cfg.height % tiling.tile_h or cfg.width % tiling.tile_w:
        raise ValueError(
            f"tiling tile_h={tiling.tile_h}, tile_w={tiling.tile_w} must divide the image "
            f"height={cfg.height} and width={cfg.width}"
        )
    if tiling.box_slots < 1 or tiling.cyl_slots < 1:
        raise ValueError(
            f"tiling box_slots={tiling.box_slots}, cyl_slots={tiling.cyl_slots} must be >= 1"
        )


def _to_tiles(x: np.ndarray | jax.Array, th: int, tw: int):
    """[H, W, ...] -> [T, P, ...], T = (H / th) (W / tw) tiles (row-major) of P = th tw pixels."""
    h, w = x.shape[:2]
    rest = x.shape[2:]
    x = x.reshape(h // th, th, w // tw, tw, *rest)
    x = x.transpose(0, 2, 1, 3, *range(4, 4 + len(rest)))
    return x.reshape((h // th) * (w // tw), th * tw, *rest)


def _from_tiles(x: jax.Array, h: int, w: int, th: int, tw: int) -> jax.Array:
    """Inverse of :func:`_to_tiles`: [T, P, ...] -> [H, W, ...]."""
    rest = x.shape[2:]
    x = x.reshape(h // th, w // tw, th, tw, *rest)
    x = x.transpose(0, 2, 1, 3, *range(4, 4 + len(rest)))
    return x.reshape(h, w, *rest)


def _tile_planes(cfg: CameraConfig, tiling: Tiling) -> np.ndarray:
    """Inward normals of the 4 side planes (through the camera centre) of every tile's frustum,
    camera frame: [T, 4, 3] float32. A point x (camera frame, x[0] > 0) is inside iff n . x >= 0.

    The planes pass through the tile's outer pixel *edges*, half a pixel outside the outermost
    ray (pixel centre) of the tile: an angular margin far above float32 rounding.
    """
    k = intrinsics(cfg)
    th, tw = tiling.tile_h, tiling.tile_w
    out = []
    for i0 in range(0, cfg.height, th):
        for j0 in range(0, cfg.width, tw):
            yl = -(j0 - k["cx"]) / k["fx"]  # y / x on the left edge (u = j0); rays have y/x <= yl
            yr = -(j0 + tw - k["cx"]) / k["fx"]  # right edge; rays have y/x >= yr
            zt = -(i0 - k["cy"]) / k["fy"]  # top edge (v = i0); rays have z/x <= zt
            zb = -(i0 + th - k["cy"]) / k["fy"]  # bottom edge; rays have z/x >= zb
            out.append([[yl, -1.0, 0.0], [-yr, 1.0, 0.0], [zt, 0.0, -1.0], [-zb, 0.0, 1.0]])
    n = np.asarray(out, np.float64)  # [T, 4, 3]
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def _keep(planes_w, fwd, pos, max_depth, c, h, mask):
    """Conservative frustum test of AABBs (p-vertex test): may the tile's rays hit them?

    planes_w: [T, 4, 3] inward side normals, world; fwd: [3] optical axis, world; pos: [3]
    camera centre; c, h: 3 x [N] AABB centre and half extents (margin included); mask: [N].
    Returns [T, N] bool: False only when the box is entirely outside one side plane, behind the
    camera, or beyond the far plane (z-buffer depth max_depth, where the rays stop).
    """
    rel = [c[k] - pos[k] for k in range(3)]  # 3 x [N]
    dc = fwd[0] * rel[0] + fwd[1] * rel[1] + fwd[2] * rel[2]  # [N] depth of the centre
    de = jnp.abs(fwd[0]) * h[0] + jnp.abs(fwd[1]) * h[1] + jnp.abs(fwd[2]) * h[2]  # [N]
    ok = (mask & (dc + de >= 0.0) & (dc - de <= max_depth))[None, :]  # [1, N]
    for q in range(4):  # the 4 side planes (unrolled)
        n = [planes_w[:, q, k][:, None] for k in range(3)]  # 3 x [T, 1]
        s = n[0] * rel[0] + n[1] * rel[1] + n[2] * rel[2]  # [T, N]
        s = s + jnp.abs(n[0]) * h[0] + jnp.abs(n[1]) * h[1] + jnp.abs(n[2]) * h[2]  # p-vertex
        ok = ok & (s >= 0.0)  # [T, N]
    return ok


def _compact(keep: jax.Array, m: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Stable compaction of keep [T, N] into m slots per row (one ``lax.top_k`` per row).

    Returns (idx [T, m] int32: the kept primitives in increasing index order first, then unkept
    ones (unused slots); ok [T, m] bool: slot holds a kept primitive; count [T] int32: kept
    primitives, may exceed m = overflow). The scores are distinct integers (exact in float32):
    kept i -> N - i, unkept i -> -1 - i, so the top m are the kept ones in index order.
    """
    n = keep.shape[-1]
    i = lax.iota(jnp.int32, n)  # [N]
    score = jnp.where(keep, n - i, -1 - i).astype(jnp.float32)  # [T, N]
    _, idx = lax.top_k(score, m)  # [T, m]
    count = jnp.sum(keep.astype(jnp.int32), axis=-1)  # [T]
    ok = lax.iota(jnp.int32, m)[None, :] < count[:, None]  # [T, m]
    return idx.astype(jnp.int32), ok, count.astype(jnp.int32)


class _Camera(NamedTuple):
    valid: jax.Array  # [] bool pose finite
    pos: jax.Array  # [3] float32 (0 when not valid)
    rot: jax.Array  # [3, 3] camera -> world (identity when not valid)


def _camera(cam_pos: jax.Array, cam_quat: jax.Array) -> _Camera:
    valid = pose_valid(cam_pos, cam_quat)  # []
    pos = jnp.where(valid, cam_pos, 0.0).astype(jnp.float32)  # [3] keep the maths finite
    quat = jnp.where(valid, cam_quat, jnp.array([1.0, 0.0, 0.0, 0.0])).astype(jnp.float32)  # [4]
    return _Camera(valid=valid, pos=pos, rot=quat_to_mat(quat))


class _Culled(NamedTuple):
    """Per-tile candidate lists of one camera."""

    box_idx: jax.Array  # [T, MB] int32 box indices (increasing), 0 in unused slots
    box_ok: jax.Array  # [T, MB] bool slot used
    box_count: jax.Array  # [T] int32 boxes kept (> MB: overflow)
    cyl_idx: jax.Array  # [T, MC] int32
    cyl_ok: jax.Array  # [T, MC] bool
    cyl_count: jax.Array  # [T] int32


def _cull(scene: sa.SceneArrays, cam: _Camera, cfg: CameraConfig, tiling: Tiling) -> _Culled:
    nb, nc = scene.box_center.shape[0], scene.cyl_center.shape[0]
    planes_w = rotate(cam.rot, jnp.asarray(_tile_planes(cfg, tiling)))  # [T, 4, 3] world
    fwd = cam.rot[:, 0]  # [3] optical axis, world
    md = jnp.float32(cfg.max_depth)
    bc = scene.box_center.astype(jnp.float32)  # [NB, 3]
    bh = scene.box_half.astype(jnp.float32) + CULL_MARGIN  # [NB, 3]
    keep_b = _keep(
        planes_w,
        fwd,
        cam.pos,
        md,
        [bc[:, k] for k in range(3)],
        [bh[:, k] for k in range(3)],
        scene.box_mask,
    )  # [T, NB]
    cc = scene.cyl_center.astype(jnp.float32)  # [NC, 3]
    r = scene.cyl_radius.astype(jnp.float32) + CULL_MARGIN  # [NC]
    hz = scene.cyl_half_height.astype(jnp.float32) + CULL_MARGIN  # [NC]
    keep_c = _keep(
        planes_w, fwd, cam.pos, md, [cc[:, 0], cc[:, 1], cc[:, 2]], [r, r, hz], scene.cyl_mask
    )  # [T, NC]
    bi, bo, bn = _compact(keep_b, min(tiling.box_slots, nb))
    ci, co, cn = _compact(keep_c, min(tiling.cyl_slots, nc))
    return _Culled(box_idx=bi, box_ok=bo, box_count=bn, cyl_idx=ci, cyl_ok=co, cyl_count=cn)


def _overflow(cul: _Culled) -> jax.Array:
    """[] bool: some tile kept more primitives than it has slots (its tiled render is not exact)."""
    mb, mc = cul.box_idx.shape[-1], cul.cyl_idx.shape[-1]
    return jnp.any(cul.box_count > mb) | jnp.any(cul.cyl_count > mc)


# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------


def _frame(hits: Hit, cos_axis: jax.Array, valid: jax.Array, cfg: CameraConfig) -> Frame:
    """Frame of one camera from its hits ([H, W] leading axes) and cos_axis [H, W]."""
    depth = jnp.where(
        hits.kind != KIND_NONE, jnp.minimum(hits.t * cos_axis, cfg.max_depth), cfg.max_depth
    )
    depth = jnp.where(valid, depth, jnp.nan).astype(jnp.float32)  # [H, W]
    rgb = jnp.round(hits.rgb * 255.0).astype(jnp.uint8)  # [H, W, 3]
    sem = jnp.stack([hits.obj, hits.cat, hits.region], axis=-1)  # [H, W, 3]
    sem = jnp.where(valid, sem, -1).astype(jnp.int32)
    return Frame(rgb=rgb, depth=depth, semantic=sem, valid=valid)


def render_bruteforce(
    scene: sa.SceneArrays, cam_pos: jax.Array, cam_quat: jax.Array, cfg: CameraConfig
) -> Frame:
    """Render one camera testing every ray against every primitive (the reference path and the
    fallback of :func:`render`). Same arguments and result as :func:`render`."""
    h, w = cfg.height, cfg.width
    dirs_cam = jnp.asarray(ray_directions(cfg).reshape(-1, 3))  # [R, 3] R = H * W
    cos_axis = dirs_cam[:, 0]  # [R] cosine to the optical axis
    cam = _camera(cam_pos, cam_quat)
    dirs = rotate(cam.rot, dirs_cam)  # [R, 3] world frame
    max_t = cfg.max_depth / cos_axis  # [R] ray length at which depth reaches max_depth
    hits = jax.vmap(cast_ray, in_axes=(None, None, 0, 0))(scene, cam.pos, dirs, max_t)
    hits = jax.tree.map(lambda x: x.reshape(h, w, *x.shape[1:]), hits)
    return _frame(hits, cos_axis.reshape(h, w), cam.valid, cfg)


def render_bruteforce_batch(
    scenes: sa.SceneArrays, cam_pos: jax.Array, cam_quat: jax.Array, cfg: CameraConfig
) -> Frame:
    """:func:`render_bruteforce` vmapped over B cameras, each in its own house."""
    return jax.vmap(functools.partial(render_bruteforce, cfg=cfg))(scenes, cam_pos, cam_quat)


def _render_tiled_one(
    scene: sa.SceneArrays,
    cam_pos: jax.Array,
    cam_quat: jax.Array,
    cfg: CameraConfig,
    tiling: Tiling,
) -> tuple[Frame, jax.Array]:
    """Tiled render of one camera -> (Frame, overflow [] bool). Exact when not overflow."""
    h, w, th, tw = cfg.height, cfg.width, tiling.tile_h, tiling.tile_w
    dirs_cam = _to_tiles(ray_directions(cfg), th, tw)  # [T, P, 3] numpy
    cos_axis = jnp.asarray(dirs_cam[..., 0])  # [T, P]
    cam = _camera(cam_pos, cam_quat)
    dirs = rotate(cam.rot, jnp.asarray(dirs_cam))  # [T, P, 3] world frame
    max_t = cfg.max_depth / cos_axis  # [T, P]
    prep = _prepare(scene)
    cul = _cull(scene, cam, cfg, tiling)
    bi, ci = cul.box_idx, cul.cyl_idx  # [T, MB], [T, MC]
    cand_b = (tuple(x[bi] for x in prep.lo), tuple(x[bi] for x in prep.hi), cul.box_ok)
    cand_c = (prep.cx[ci], prep.cy[ci], prep.r2[ci], prep.zlo[ci], prep.zhi[ci], cul.cyl_ok)

    def tile(cb, cc, bids, cids, d_t, mt_t):  # one tile: [MB] / [MC] candidates, [P] rays
        def one(d, mt):  # one ray
            ray = _ray(cam.pos, d)
            tb, sb = _nearest_box(ray, *cb)  # [MB] tests -> one reduction
            tcy, sc = _nearest_cyl(ray, *cc)  # [MC] tests -> one reduction
            return _shade(scene, prep, ray, mt, tb, bids[sb], tcy, cids[sc])

        return jax.vmap(one)(d_t, mt_t)

    hits = jax.vmap(tile)(cand_b, cand_c, bi, ci, dirs, max_t)  # leaves [T, P, ...]
    hits = jax.tree.map(lambda x: _from_tiles(x, h, w, th, tw), hits)  # [H, W, ...]
    cos_hw = _from_tiles(cos_axis, h, w, th, tw)  # [H, W]
    return _frame(hits, cos_hw, cam.valid, cfg), _overflow(cul)


def _render_many(
    scenes: sa.SceneArrays,
    cam_pos: jax.Array,
    cam_quat: jax.Array,
    cfg: CameraConfig,
    tiling: Tiling,
) -> Frame:
    """B cameras (leading axis B on every leaf): tiled render, exact fallback for overflow.

    Fallback (decided for the whole batch, outside any vmap, so it is a real branch): no camera
    overflows -> tiled frames as they are; 1..K overflow (K = ceil(B / FALLBACK_FRACTION_INV))
    -> those cameras (gathered into a batch of K) are re-rendered by brute force and scattered
    back; more than K -> every camera is rendered by brute force.
    """
    b = cam_pos.shape[0]
    frames, over = jax.vmap(functools.partial(_render_tiled_one, cfg=cfg, tiling=tiling))(
        scenes, cam_pos, cam_quat
    )  # leaves [B, ...], over [B]
    brute = jax.vmap(functools.partial(render_bruteforce, cfg=cfg))
    k = min(b, -(-b // FALLBACK_FRACTION_INV))
    n_over = jnp.sum(over.astype(jnp.int32))

    def keep(fr):
        return fr

    def fix_some(fr):  # re-render the (at most k) overflowing cameras; fill slots redo camera 0
        ids = jnp.nonzero(over, size=k, fill_value=0)[0]  # [k]
        sub = jax.tree.map(lambda x: x[ids], (scenes, cam_pos, cam_quat))
        fb = brute(*sub)
        return jax.tree.map(lambda a, v: a.at[ids].set(v), fr, fb)

    def fix_all(fr):
        return brute(scenes, cam_pos, cam_quat)

    if k == b:  # one camera (K = B): more than K can never overflow, so fix_all is not compiled
        return lax.switch(jnp.where(n_over == 0, 0, 1), (keep, fix_some), frames)
    branch = jnp.where(n_over == 0, 0, jnp.where(n_over <= k, 1, 2))
    return lax.switch(branch, (keep, fix_some, fix_all), frames)


@functools.cache
def _many_fn(cfg: CameraConfig, tiling: Tiling):
    """:func:`_render_many` with a vmap rule: ``vmap`` (also nested, or ``lax.map`` with
    batch_size) of it flattens the new batch axis into B, so the fallback branch stays a branch
    (a plain vmap would turn ``lax.switch`` into a select that always runs the brute force)."""

    @jax.custom_batching.custom_vmap
    def many(scenes, cam_pos, cam_quat):
        return _render_many(scenes, cam_pos, cam_quat, cfg, tiling)

    @many.def_vmap
    def _rule(axis_size, in_batched, scenes, cam_pos, cam_quat):
        args = (scenes, cam_pos, cam_quat)
        args = jax.tree.map(
            lambda x, bt: x if bt else jnp.broadcast_to(x, (axis_size, *x.shape)),
            args,
            tuple(in_batched),
        )
        flat = jax.tree.map(lambda x: x.reshape(x.shape[0] * x.shape[1], *x.shape[2:]), args)
        out = many(*flat)
        out = jax.tree.map(lambda x: x.reshape(axis_size, -1, *x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return many


def render(
    scene: sa.SceneArrays,
    cam_pos: jax.Array,
    cam_quat: jax.Array,
    cfg: CameraConfig,
    tiling: Tiling | None = None,
) -> Frame:
    """Render one camera in one house (tiled, culled; exactly equal to :func:`render_bruteforce`).

    scene: one house; cam_pos: [3] metres world; cam_quat: [4] (w, x, y, z) camera -> world
    (camera frame x forward, y left, z up; see camera.py); cfg: static CameraConfig; tiling:
    static :class:`Tiling` (None: :func:`default_tiling`).
    A non-finite pose gives ``valid = False``, depth all NaN and semantic all -1 (never a silently
    black image); host code should call :func:`render_checked`, which raises instead.
    ``jax.vmap`` of this function is fine: its vmap rule renders the batch with
    :func:`render_batch` (the fallback decision is taken once per batch).
    """
    tiling = tiling or default_tiling(cfg)
    _check_tiling(cfg, tiling)
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], (scene, cam_pos, cam_quat))
    out = _many_fn(cfg, tiling)(*one)
    return jax.tree.map(lambda x: x[0], out)


def render_batch(
    scenes: sa.SceneArrays,
    cam_pos: jax.Array,
    cam_quat: jax.Array,
    cfg: CameraConfig,
    tiling: Tiling | None = None,
) -> Frame:
    """Render B cameras, each in its own house. scenes: leaves [B, ...]; cam_pos [B, 3];
    cam_quat [B, 4] -> Frame with a leading B axis. Tiled with the exact fallback of
    :func:`_render_many`; equal to :func:`render_bruteforce_batch`."""
    tiling = tiling or default_tiling(cfg)
    _check_tiling(cfg, tiling)
    return _many_fn(cfg, tiling)(scenes, jnp.asarray(cam_pos), jnp.asarray(cam_quat))


render_jit = sim_jit(render, static_argnames=("cfg", "tiling"))
render_batch_jit = sim_jit(render_batch, static_argnames=("cfg", "tiling"))
render_bruteforce_jit = sim_jit(render_bruteforce, static_argnames=("cfg",))
render_bruteforce_batch_jit = sim_jit(render_bruteforce_batch, static_argnames=("cfg",))


class CullStats(NamedTuple):
    """Culling statistics of B cameras."""

    boxes: jax.Array  # [B, T] int32 boxes kept per tile
    cylinders: jax.Array  # [B, T] int32 cylinders kept per tile
    overflow: jax.Array  # [B] bool: some tile of the camera has more than its slots


def culling_stats(
    scenes: sa.SceneArrays,
    cam_pos: jax.Array,
    cam_quat: jax.Array,
    cfg: CameraConfig,
    tiling: Tiling | None = None,
) -> CullStats:
    """Kept primitives per tile of B cameras (scenes leaves [B, ...], cam_pos [B, 3], cam_quat
    [B, 4]); jittable (cfg, tiling static). See :func:`culling_summary` for host-side numbers."""
    tiling = tiling or default_tiling(cfg)
    _check_tiling(cfg, tiling)

    def one(scene, p, q):
        cul = _cull(scene, _camera(p, q), cfg, tiling)
        return CullStats(boxes=cul.box_count, cylinders=cul.cyl_count, overflow=_overflow(cul))

    return jax.vmap(one)(scenes, cam_pos, cam_quat)


culling_stats_jit = sim_jit(culling_stats, static_argnames=("cfg", "tiling"))


def culling_summary(stats: CullStats) -> dict:
    """Host-side summary: mean / p99 / max kept boxes and cylinders per tile, overflow fraction."""
    b, c = np.asarray(stats.boxes), np.asarray(stats.cylinders)
    return {
        "tiles_per_frame": int(b.shape[-1]),
        "boxes_per_tile_mean": float(b.mean()),
        "boxes_per_tile_p99": float(np.percentile(b, 99)),
        "boxes_per_tile_max": int(b.max()),
        "cylinders_per_tile_mean": float(c.mean()),
        "cylinders_per_tile_p99": float(np.percentile(c, 99)),
        "cylinders_per_tile_max": int(c.max()),
        "overflow_frac": float(np.mean(np.asarray(stats.overflow))),
    }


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
