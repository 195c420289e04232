"""Fused Pallas (Triton) ray caster: RGB, depth and semantics of B cameras in ONE GPU kernel.

Same images as :func:`render.render_bruteforce` (same formulas, same first-index tie-breaks);
what changes is that the whole per-ray pipeline (primitive tests, nearest hit, winner
attributes, room lookup, patterns, shading, depth) runs in one kernel, in registers, instead of
~30 XLA kernels that each write and read [B, H*W, k] intermediates.

Design
------
Grid ``(B, T)``: one program per (env, pixel tile). Tiles are :class:`render.Tiling` tiles
(:func:`render.default_tiling`: 16 x 16 px at 64 and 224 px, T = 16 / 196); a tile's
``th * tw`` pixels are padded to P = the next power of two (256 for 16 x 16 tiles; pad rays are
computed and dropped). ``num_warps`` = 4 by default: 128 threads, 2 rays per thread.

Inputs (all float32 / int32, structure of arrays, built by cheap XLA code per env):
  cam   [B, 16]        pos (3), camera->world rotation row-major (9), valid, ceiling height
  geob  [B, 6, NB]     box lo xyz, hi xyz          geoc [B, 5, NC]  cyl cx, cy, r^2, zlo, zhi
  attrf [B, 3, NB+NC]  base rgb (boxes then cylinders)
  attri [B, 5, NB+NC]  pattern, obj, cat, region, mask
  roomr [B, 4, NR]     room rects; roomf [B, 3, 2 NR] wall rgb | floor rgb;
  roomi [B, 2, 2 NR]   wall pattern | floor pattern, room mask
  tile  [B, T, 2+MB+MC] (tiled variant) kept-box count, kept-cyl count, slot lists: the output of
                       render.py's frustum culling + stable compaction (``render._cull``)
  ray   [T, 4, P]      camera-frame ray direction xyz and max_t (shared by every env: L2 resident)
Outputs: outf [B, T, 4, P] (depth, r, g, b float) and outi [B, T, 3, P] (obj, cat, region); one
XLA fusion per output then reorders tiles to [B, H, W(, 3)] and rounds rgb to uint8 exactly like
render._frame (so rgb is bit-identical whenever the float colour is).

Per program: the camera and ray block are loaded once; ``lax.fori_loop`` over the tile's slot
list (dynamic trip count = kept primitives, mean ~2.5-4 boxes and < 1 cylinder per 16x16 tile)
loading each primitive's constants as scalars (broadcast to the P rays). Loop carry, per ray,
in registers: nearest box (t, index), nearest cylinder (t, index, hit-on-side flag). If a tile
kept more primitives than it has slots (``count > M``) the same program loops over ALL of the
env's primitives instead (in-kernel exact fallback, no batch-level branch). The brute-force
variant (``tiled=False``) always loops over all primitives (padded ones skipped by a uniform
scalar branch). After the loop: planes, 4-way first-argmin, hit point, the winner's few
attributes by in-kernel gathers (O(1) per ray, from the env's tiny L1/L2-resident tables),
ONE room lookup (probe point for walls, hit point for floor / ceiling: only one is ever used),
patterns, shading, depth; each output written once.

Counts (:func:`cost_per_frame`; paper budget NB = 128, NC = 32; per-ray vector ops, a
compare/select/min/add/mul/gather each = 1):
  box test 23, cylinder test 48, fixed per ray ~400 (rotation, 1/d, planes, winner, room lookup
  over 8 rooms, patterns, shading, depth).
  tiled (kernel + render.py's XLA culling/compaction, ~60-110 ops/ray): with the measured mean
  kept counts (224 px: 2.5 boxes + 0.5 cyl; 64 px: 4.2 + 1.0) ~ 520 / 580 ops/ray; worst case
  (all 32 + 8 slots used): 23*32 + 48*8 + 400 + cull = 1556; brute force over the full budget:
  23*128 + 48*32 + 400 = 4880 (padded primitives are skipped, so real houses cost less).
  Bytes per ray (kernel inputs + outputs, HBM): outputs 4 * (4 + 3) = 28 B; inputs ~0.5-3 B
  (scene tables ~9 KB per env, slot lists 168 B per tile, ray table shared by all envs: L2).
  The XLA reorder pass adds 28 B read + 19 B write (uint8 rgb, f32 depth, 3 x int32 semantic)
  and the slot lists are written once by XLA: ~77 B/ray in all.
Roofline on an H100 (3.35 TB/s, 67 TFLOP/s fp32; almost none of these ops are FMAs, so the
issue-rate bound is ~33.5 T ops/s, in brackets), from :func:`cost_per_frame`:
  224 x 224 (50176 rays): memory 29 B/ray (kernel) -> 2.3 M frames/s, 77 B/ray (whole
  pipeline) -> 0.87 M; compute tiled mean -> 2.6 M (1.3 M), tiled worst -> 0.86 M (0.43 M),
  brute force -> 0.27 M (0.14 M) frames/s.
  64 x 64 (4096 rays): memory 31 B/ray -> 26 M, 79 B/ray -> 10 M; compute tiled mean -> 28 M
  (14 M), tiled worst -> 10 M (5 M), brute force -> 3.4 M (1.7 M) frames/s.
  The targets (>= 400 k frames/s at 64 px, >= 60 k at 224 px) are 4-15 % of the tiled bounds:
  what will limit is latency (dependent scalar loads in the loop), occupancy (registers of the
  unrolled shading), launch/tail effects and the XLA culling + top_k stage before the kernel.

Exactness (tests/world/test_render_pallas.py): on CPU (interpret mode, same XLA arithmetic) the
frames are bit-identical to render_bruteforce (tested). On GPU (not measured yet), Triton contracts a*b + c
into FMAs and its fp32 division is ``div.full`` (<= 2 ulp), XLA's is IEEE: expect depth
|diff| <= ~1e-5 m (1-2 ulp of t), rgb |diff| <= 1 level except pixels where a pattern seam or a
tie between two primitives flips (a tiny fraction, see :func:`compare_frames`), semantic ids equal
except at exact edges / ties (same tiny fraction).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl

from vln_jax.config import CameraConfig
from vln_jax.sim_jit import sim_jit
from vln_jax.world import render as R
from vln_jax.world import scene_arrays as sa
from vln_jax.world.camera import ray_directions
from vln_jax.world.catalog import CAT_CEILING, CAT_FLOOR, CAT_VOID, CAT_WALL, CEILING_RGB

FLOPS_PER_BOX = 23  # per ray: 6 mul, 3 min, 3 max, 2 max, 2 min, 2 cmp, and, select, cmp, 2 select
FLOPS_PER_CYLINDER = 48
FLOPS_PER_RAY_FIXED = 400
OUT_BYTES_PER_RAY = 28  # kernel writes: depth, r, g, b (f32) + obj, cat, region (i32)
FRAME_BYTES_PER_RAY = 19  # final Frame: rgb uint8 x 3 + depth f32 + semantic int32 x 3

_INF = float("inf")


def _next_pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


# ---------------------------------------------------------------------------------------------
# Host / XLA side: per-env tables and per-config ray tables
# ---------------------------------------------------------------------------------------------


@functools.cache
def _ray_table(cfg: CameraConfig, th: int, tw: int) -> np.ndarray:
    """[T, 4, P] float32: camera-frame direction xyz and max_t of each tile's rays (padded)."""
    dirs = R._to_tiles(ray_directions(cfg), th, tw)  # [T, th*tw, 3]
    t, n, _ = dirs.shape
    p = _next_pow2(n)
    out = np.zeros((t, 4, p), np.float32)
    out[:, 0, :] = 1.0  # pad rays look along the optical axis (computed, then dropped)
    out[:, 3, :] = np.float32(cfg.max_depth)
    out[:, :3, :n] = dirs.transpose(0, 2, 1)
    # same float32 division as render.py's ``cfg.max_depth / cos_axis``
    out[:, 3, :n] = np.float32(cfg.max_depth) / dirs[..., 0]
    return out


def _tables(scenes: sa.SceneArrays, cam_pos, cam_quat):
    """Per-env kernel inputs (see the module docstring)."""
    f32, i32 = jnp.float32, jnp.int32
    cam = jax.vmap(R._camera)(cam_pos, cam_quat)
    b = cam_pos.shape[0]
    camt = jnp.concatenate(
        [
            cam.pos,
            cam.rot.reshape(b, 9),
            cam.valid.astype(f32)[:, None],
            jnp.asarray(scenes.ceiling_height, f32).reshape(b, 1),
            jnp.zeros((b, 2), f32),
        ],
        axis=1,
    )  # [B, 16]
    c = jnp.asarray(scenes.box_center, f32)
    h = jnp.asarray(scenes.box_half, f32)
    geob = jnp.concatenate([c - h, c + h], axis=2).transpose(0, 2, 1)  # [B, 6, NB]
    cc = jnp.asarray(scenes.cyl_center, f32)
    hh = jnp.asarray(scenes.cyl_half_height, f32)
    r = jnp.asarray(scenes.cyl_radius, f32)
    geoc = jnp.stack([cc[..., 0], cc[..., 1], r * r, cc[..., 2] - hh, cc[..., 2] + hh], 1)
    attrf = jnp.concatenate(
        [jnp.asarray(scenes.box_rgb, f32), jnp.asarray(scenes.cyl_rgb, f32)], axis=1
    ).transpose(0, 2, 1)  # [B, 3, NA]
    zc = jnp.zeros_like(jnp.asarray(scenes.cyl_obj, i32))
    attri = jnp.stack(
        [
            jnp.concatenate([jnp.asarray(scenes.box_pattern, i32), zc], 1),
            jnp.concatenate([scenes.box_obj, scenes.cyl_obj], 1).astype(i32),
            jnp.concatenate([scenes.box_cat, scenes.cyl_cat], 1).astype(i32),
            jnp.concatenate([scenes.box_region, scenes.cyl_region], 1).astype(i32),
            jnp.concatenate([scenes.box_mask, scenes.cyl_mask], 1).astype(i32),
        ],
        axis=1,
    )  # [B, 5, NA]
    roomr = jnp.asarray(scenes.room_rect, f32).transpose(0, 2, 1)  # [B, 4, NR]
    roomf = jnp.concatenate(
        [jnp.asarray(scenes.room_wall_rgb, f32), jnp.asarray(scenes.room_floor_rgb, f32)], 1
    ).transpose(0, 2, 1)  # [B, 3, 2 NR]
    pats = jnp.concatenate([scenes.room_wall_pattern, scenes.room_floor_pattern], 1).astype(i32)
    mask = jnp.asarray(scenes.room_mask, i32)
    roomi = jnp.stack([pats, jnp.concatenate([mask, jnp.zeros_like(mask)], 1)], 1)  # [B, 2, 2NR]
    return cam, (camt, geob, geoc, attrf, attri, roomr, roomf, roomi)


def _tile_lists(scenes, cam_pos, cam_quat, cfg, tiling) -> jax.Array:
    """[B, T, 2 + MB + MC] int32: kept box / cylinder counts and slot lists (render._cull)."""

    def one(scene, p, q):
        cul = R._cull(scene, R._camera(p, q), cfg, tiling)
        return jnp.concatenate(
            [cul.box_count[:, None], cul.cyl_count[:, None], cul.box_idx, cul.cyl_idx], axis=1
        ).astype(jnp.int32)

    return jax.vmap(one)(scenes, cam_pos, cam_quat)


# ---------------------------------------------------------------------------------------------
# The kernel
# ---------------------------------------------------------------------------------------------


def _pattern(pat, a, b):
    """render.pattern_factor on [P] vectors (same ops, same order; the factor is selected)."""
    checker, planks, stripes, grid = R.pattern_terms(a, b)
    out = jnp.where(pat == sa.PATTERN_CHECKER, checker, 1.0)
    out = jnp.where(pat == sa.PATTERN_PLANKS, planks, out)
    out = jnp.where(pat == sa.PATTERN_STRIPES, stripes, out)
    return jnp.where(pat == sa.PATTERN_GRID, grid, out).astype(jnp.float32)


def _kernel(
    cam_ref,
    geob_ref,
    geoc_ref,
    attrf_ref,
    attri_ref,
    roomr_ref,
    roomf_ref,
    roomi_ref,
    tile_ref,
    ray_ref,
    outf_ref,
    outi_ref,
    *,
    nb: int,
    nc: int,
    nr: int,
    mb: int,
    mc: int,
    tiled: bool,
    max_depth: float,
):
    f32, i32 = jnp.float32, jnp.int32
    inf = f32(_INF)
    o = [cam_ref[k] for k in range(3)]  # [] camera centre
    m = [cam_ref[3 + k] for k in range(9)]  # [] rotation, row-major
    valid = cam_ref[12] > 0.5
    ceil_h = cam_ref[13]
    v = [ray_ref[k] for k in range(3)]  # [P] camera-frame direction
    max_t = ray_ref[3]  # [P]
    # world direction: render.rotate (v0 m[:, 0] + v1 m[:, 1] + v2 m[:, 2])
    d = [v[0] * m[3 * k] + v[1] * m[3 * k + 1] + v[2] * m[3 * k + 2] for k in range(3)]
    dd = [jnp.where(jnp.abs(x) < R._TINY, f32(R._TINY), x) for x in d]  # safe d
    inv = [1.0 / x for x in dd]
    a = d[0] * d[0] + d[1] * d[1]
    inv_a = 1.0 / jnp.maximum(a, 1e-12)
    inv_dz = inv[2]
    p_shape = v[0].shape

    # --- primitive tests (one primitive i: scalar loads broadcast over the P rays)
    def box_step(i, carry):
        tb, ib, tc, ic, side = carry
        tn, tf = [], []
        for k in range(3):
            t1 = (geob_ref[k, i] - o[k]) * inv[k]
            t2 = (geob_ref[3 + k, i] - o[k]) * inv[k]
            tn.append(jnp.minimum(t1, t2))
            tf.append(jnp.maximum(t1, t2))
        t_near = jnp.maximum(jnp.maximum(tn[0], tn[1]), tn[2])
        t_far = jnp.minimum(jnp.minimum(tf[0], tf[1]), tf[2])
        t = jnp.where((t_near <= t_far) & (t_near > R.T_MIN), t_near, inf)
        take = t < tb  # strict: the first index wins ties (render._min_argmin)
        return jnp.where(take, t, tb), jnp.where(take, i, ib), tc, ic, side

    def cyl_step(i, carry):
        tb, ib, tc, ic, side = carry
        cx, cy, r2 = geoc_ref[0, i], geoc_ref[1, i], geoc_ref[2, i]
        zlo, zhi = geoc_ref[3, i], geoc_ref[4, i]
        ox = o[0] - cx
        oy = o[1] - cy
        b = ox * d[0] + oy * d[1]
        c = ox * ox + oy * oy - r2
        disc = b * b - a * c
        ts = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) * inv_a
        zs = o[2] + ts * d[2]
        sok = (disc >= 0.0) & (a > 1e-12) & (ts > R.T_MIN) & (zs >= zlo) & (zs <= zhi)
        zcap = jnp.where(d[2] > 0.0, zlo, zhi)
        tcap = (zcap - o[2]) * inv_dz
        px = ox + tcap * d[0]
        py = oy + tcap * d[1]
        cok = (tcap > R.T_MIN) & (px * px + py * py <= r2)
        t = jnp.minimum(jnp.where(sok, ts, inf), jnp.where(cok, tcap, inf))
        on_side = sok & (~cok | (ts <= tcap))
        take = t < tc
        return (
            tb,
            ib,
            jnp.where(take, t, tc),
            jnp.where(take, i, ic),
            jnp.where(take, on_side, side),
        )

    def masked(step, n_off):
        def body(i, carry):
            return lax.cond(attri_ref[4, n_off + i] != 0, lambda c: step(i, c), lambda c: c, carry)

        return body

    zi = jnp.zeros(p_shape, i32)
    carry = (jnp.full(p_shape, inf), zi, jnp.full(p_shape, inf), zi, jnp.zeros(p_shape, jnp.bool_))
    if tiled:
        nkb, nkc = tile_ref[0], tile_ref[1]
        over_b, over_c = nkb > mb, nkc > mc
        carry = lax.fori_loop(
            0, jnp.where(over_b, 0, nkb), lambda s, c: box_step(tile_ref[2 + s], c), carry
        )
        carry = lax.fori_loop(0, jnp.where(over_b, nb, 0), masked(box_step, 0), carry)
        carry = lax.fori_loop(
            0, jnp.where(over_c, 0, nkc), lambda s, c: cyl_step(tile_ref[2 + mb + s], c), carry
        )
        carry = lax.fori_loop(0, jnp.where(over_c, nc, 0), masked(cyl_step, nb), carry)
    else:
        carry = lax.fori_loop(0, nb, masked(box_step, 0), carry)
        carry = lax.fori_loop(0, nc, masked(cyl_step, nb), carry)
    tb, ib, tcy, icy, on_side = carry

    # --- planes and the nearest of (box, cylinder, floor, ceiling), first index on ties
    t_floor = jnp.where((d[2] < 0.0) & (o[2] > 0.0), -o[2] * inv_dz, inf)
    t_ceil = jnp.where((d[2] > 0.0) & (o[2] < ceil_h), (ceil_h - o[2]) * inv_dz, inf)
    t_best, which = tb, zi
    for w, tw in ((1, tcy), (2, t_floor), (3, t_ceil)):
        take = tw < t_best
        t_best, which = jnp.where(take, tw, t_best), jnp.where(take, w, which)
    hit = (t_best <= max_t) & (t_best > R.T_MIN) & ~jnp.isinf(t_best) & ~jnp.isnan(t_best)
    kind = jnp.where(hit, which + 1, R.KIND_NONE)
    t = jnp.where(hit, t_best, inf)
    t_safe = jnp.where(hit, t_best, 0.0)
    p = [o[k] + t_safe * d[k] for k in range(3)]
    is_box, is_cyl = kind == R.KIND_BOX, kind == R.KIND_CYLINDER
    is_floor, is_ceil = kind == R.KIND_FLOOR, kind == R.KIND_CEILING

    # --- winning box: entering axis -> normal (render._shade)
    tn = []
    for k in range(3):
        t1 = (geob_ref[k, ib] - o[k]) * inv[k]
        t2 = (geob_ref[3 + k, ib] - o[k]) * inv[k]
        tn.append(jnp.minimum(t1, t2))
    ax0 = (tn[0] >= tn[1]) & (tn[0] >= tn[2])  # jnp.argmax: first maximum
    ax1 = ~ax0 & (tn[1] >= tn[2])
    ax2 = ~ax0 & ~ax1
    n_box = [
        -jnp.where(dd[k] > 0.0, 1.0, -1.0) * jnp.where(ax, 1.0, 0.0)
        for k, ax in enumerate((ax0, ax1, ax2))
    ]
    # --- winning cylinder: side or cap normal
    cx, cy, r2 = geoc_ref[0, icy], geoc_ref[1, icy], geoc_ref[2, icy]
    rel0, rel1 = p[0] - cx, p[1] - cy
    rad = jnp.sqrt(jnp.maximum(r2, 1e-12))
    cap_s = jnp.where(d[2] > 0.0, -1.0, 1.0)
    n_cyl = [
        jnp.where(on_side, rel0 / rad, 0.0 * cap_s),
        jnp.where(on_side, rel1 / rad, 0.0 * cap_s),
        jnp.where(on_side, 0.0, cap_s),
    ]

    # --- attributes of the winner (boxes then cylinders in one table)
    j = jnp.where(is_cyl, nb + icy, ib)
    a_rgb = [attrf_ref[k, j] for k in range(3)]
    a_pat, a_obj, a_cat, a_reg = (attri_ref[k, j] for k in range(4))

    # --- one room lookup: walls at the probe point, floor / ceiling at the hit point
    qx = jnp.where(is_box, p[0] + R.WALL_PROBE * n_box[0], p[0])
    qy = jnp.where(is_box, p[1] + R.WALL_PROBE * n_box[1], p[1])
    room = jnp.full(p_shape, -1, i32)
    for r in reversed(range(nr)):  # the first room containing q wins
        inside = (
            (roomi_ref[1, r] != 0)
            & (qx >= roomr_ref[0, r])
            & (qx <= roomr_ref[2, r])
            & (qy >= roomr_ref[1, r])
            & (qy <= roomr_ref[3, r])
        )
        room = jnp.where(inside, r, room)
    rj = jnp.maximum(room, 0) + jnp.where(is_floor, nr, 0)  # wall style | floor style
    r_rgb = [roomf_ref[k, rj] for k in range(3)]
    r_pat = roomi_ref[0, rj]
    has_room = room >= 0
    use_room = (a_cat == CAT_WALL) & has_room  # (box rays only)

    # --- select by kind (none, box, cylinder, floor, ceiling)
    def pick(none, box, cyl, floor, ceil):
        out = jnp.where(is_box, box, none)
        out = jnp.where(is_cyl, cyl, out)
        out = jnp.where(is_floor, floor, out)
        return jnp.where(is_ceil, ceil, out)

    normal = [
        pick(0.0, n_box[k], n_cyl[k], (0.0, 0.0, 1.0)[k], (0.0, 0.0, -1.0)[k]) for k in range(3)
    ]
    base = [
        pick(
            0.0,
            jnp.where(use_room, r_rgb[k], a_rgb[k]),
            a_rgb[k],
            jnp.where(has_room, r_rgb[k], R.OUTSIDE_FLOOR_RGB[k]),
            float(CEILING_RGB[k]),
        )
        for k in range(3)
    ]
    plain = sa.PATTERN_PLAIN
    pat = pick(
        plain, jnp.where(use_room, r_pat, a_pat), plain, jnp.where(has_room, r_pat, plain), plain
    )
    ax_x, ax_z = jnp.abs(n_box[0]) > 0.5, jnp.abs(n_box[2]) > 0.5
    # (cylinders are plain: their in-plane coordinates never change the factor)
    ca = pick(0.0, jnp.where(ax_x, p[1], p[0]), p[0], p[0], p[0])
    cb = pick(0.0, jnp.where(ax_z, p[1], p[2]), p[1], p[1], p[1])
    obj = pick(-1, a_obj, a_obj, -1, -1)
    cat = pick(CAT_VOID, a_cat, a_cat, CAT_FLOOR, CAT_CEILING)
    region = pick(-1, jnp.where(use_room, room, a_reg), a_reg, room, room)

    sun = [float(np.float32(x)) for x in R.SUN_DIR]  # as render.py's float32 SUN_DIR
    lam = jnp.maximum(normal[0] * sun[0] + normal[1] * sun[1] + normal[2] * sun[2], 0.0)
    head = jnp.maximum(-(normal[0] * d[0] + normal[1] * d[1] + normal[2] * d[2]), 0.0)
    light = R.AMBIENT + R.SUN * lam + R.HEADLIGHT * head
    fac = _pattern(pat, ca, cb)
    depth = jnp.where(kind != R.KIND_NONE, jnp.minimum(t * v[0], max_depth), max_depth)
    outf_ref[0] = jnp.where(valid, depth, jnp.nan).astype(f32)
    for k in range(3):
        rgb = jnp.clip(base[k] * fac * light, 0.0, 1.0)
        outf_ref[1 + k] = jnp.where(hit, rgb, 0.0).astype(f32)
    for k, x in enumerate((obj, cat, region)):
        outi_ref[k] = jnp.where(valid, x, -1).astype(i32)


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


def render_pallas_batch(
    scenes: sa.SceneArrays,
    cam_pos: jax.Array,
    cam_quat: jax.Array,
    cfg: CameraConfig,
    interpret: bool | None = None,
    *,
    tiled: bool = True,
    tiling: R.Tiling | None = None,
    num_warps: int = 4,
    num_stages: int = 1,
) -> R.Frame:
    """Render B cameras, each in its own house, in one fused Pallas kernel.

    scenes: leaves [B, ...]; cam_pos [B, 3] metres world; cam_quat [B, 4] (w, x, y, z) camera ->
    world; cfg: static CameraConfig. Returns :class:`render.Frame` with a leading B axis, equal to
    :func:`render.render_bruteforce_batch` (see the module docstring for the GPU tolerance).
    interpret: run the kernel in the Pallas interpreter (default: True iff the default backend is
    CPU). tiled: test only each tile's culled slot list (render.py's culling; exact in-kernel
    fallback to all primitives for overflowing tiles); False: every ray tests every primitive.
    tiling: static :class:`render.Tiling` (None: :func:`render.default_tiling`).
    Jittable with cfg / interpret / tiled / tiling / num_warps / num_stages static.
    """
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    tiling = tiling or R.default_tiling(cfg)
    R._check_tiling(cfg, tiling)
    cam_pos = jnp.asarray(cam_pos)
    cam_quat = jnp.asarray(cam_quat)
    if cam_pos.ndim != 2 or cam_pos.shape[-1] != 3 or cam_quat.shape != (cam_pos.shape[0], 4):
        raise ValueError(
            f"cam_pos must be [B, 3] and cam_quat [B, 4]; got {cam_pos.shape}, {cam_quat.shape}"
        )
    bsz = cam_pos.shape[0]
    nb, nc = scenes.box_center.shape[-2], scenes.cyl_center.shape[-2]
    nr = scenes.room_rect.shape[-2]
    if nb < 1 or nc < 1:
        raise ValueError(f"scene budget: need >= 1 box and >= 1 cylinder slot, got {nb}, {nc}")
    th, tw = tiling.tile_h, tiling.tile_w
    h, w = cfg.height, cfg.width
    rays = jnp.asarray(_ray_table(cfg, th, tw))  # [T, 4, P]
    nt, _, p = rays.shape
    mb, mc = min(tiling.box_slots, nb), min(tiling.cyl_slots, nc)

    cam, tabs = _tables(scenes, cam_pos, cam_quat)
    if tiled:
        tile = _tile_lists(scenes, cam_pos, cam_quat, cfg, tiling)  # [B, T, K]
        tile_spec = pl.BlockSpec((None, None, tile.shape[-1]), lambda b, t: (b, t, 0))
    else:
        tile = jnp.zeros((1, 1, 2), jnp.int32)
        tile_spec = pl.BlockSpec((None, None, 2), lambda b, t: (0, 0, 0))

    def env_spec(x):
        return pl.BlockSpec((None, *x.shape[1:]), lambda b, t: (b,) + (0,) * (x.ndim - 1))

    kern = functools.partial(
        _kernel, nb=nb, nc=nc, nr=nr, mb=mb, mc=mc, tiled=tiled, max_depth=float(cfg.max_depth)
    )
    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kwargs["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)
    outf, outi = pl.pallas_call(
        kern,
        out_shape=(
            jax.ShapeDtypeStruct((bsz, nt, 4, p), jnp.float32),
            jax.ShapeDtypeStruct((bsz, nt, 3, p), jnp.int32),
        ),
        grid=(bsz, nt),
        in_specs=[
            *(env_spec(x) for x in tabs),
            tile_spec,
            pl.BlockSpec((None, 4, p), lambda b, t: (t, 0, 0)),
        ],
        out_specs=(
            pl.BlockSpec((None, None, 4, p), lambda b, t: (b, t, 0, 0)),
            pl.BlockSpec((None, None, 3, p), lambda b, t: (b, t, 0, 0)),
        ),
        interpret=interpret,
        name="render_pallas",
        **kwargs,
    )(*tabs, tile, rays)

    # one reorder pass per output: [B, T, C, P] -> [B, H, W, C]
    def image(x):  # [B, T, C, P] -> [B, H, W, C]
        x = x[..., : th * tw].transpose(0, 1, 3, 2)  # [B, T, th*tw, C]
        return jax.vmap(lambda y: R._from_tiles(y, h, w, th, tw))(x)

    f = image(outf)
    rgb = jnp.round(f[..., 1:] * 255.0).astype(jnp.uint8)
    return R.Frame(rgb=rgb, depth=f[..., 0], semantic=image(outi), valid=cam.valid)


render_pallas_batch_jit = sim_jit(
    render_pallas_batch,
    static_argnames=("cfg", "interpret", "tiled", "tiling", "num_warps", "num_stages"),
)


# ---------------------------------------------------------------------------------------------
# Counting and comparison (for the benchmark)
# ---------------------------------------------------------------------------------------------


def cost_per_frame(
    cfg: CameraConfig,
    n_boxes: int,
    n_cylinders: int,
    *,
    tiled: bool = True,
    kept_boxes: float | None = None,
    kept_cylinders: float | None = None,
    tiling: R.Tiling | None = None,
) -> dict:
    """FLOPs and HBM bytes of one frame of :func:`render_pallas_batch`.

    Kernel work per ray: FLOPS_PER_BOX x tested boxes + FLOPS_PER_CYLINDER x tested cylinders +
    FLOPS_PER_RAY_FIXED. tiled: tested = kept_* (the measured mean kept per tile, e.g.
    render.culling_summary) or, when None, all slots (the worst case without overflow); plus the
    XLA culling + compaction (render.py's per-tile counts). Brute force: the whole budget (real
    houses skip their padded primitives, so this is an upper bound).
    Returns dict(flops, kernel_flops, cull_flops, kernel_bytes (kernel inputs + outputs),
    total_bytes (+ the XLA reorder pass and the slot lists' write), rays).
    """
    tiling = tiling or R.default_tiling(cfg)
    rays = cfg.width * cfg.height
    nt = rays // (tiling.tile_h * tiling.tile_w)
    p = _next_pow2(tiling.tile_h * tiling.tile_w)
    if tiled:
        mb = min(tiling.box_slots, n_boxes) if kept_boxes is None else kept_boxes
        mc = min(tiling.cyl_slots, n_cylinders) if kept_cylinders is None else kept_cylinders
        n = n_boxes + n_cylinders
        cull = nt * n * (R.FLOPS_CULL_PER_TILE_PRIM + R.FLOPS_COMPACT_PER_PRIM) + (
            n * R.FLOPS_CULL_PER_PRIM
        )
        slot_bytes = (
            nt * (2 + min(tiling.box_slots, n_boxes) + min(tiling.cyl_slots, n_cylinders)) * 4
        )
    else:
        mb, mc, cull, slot_bytes = n_boxes, n_cylinders, 0, 0
    kernel_flops = nt * p * (FLOPS_PER_BOX * mb + FLOPS_PER_CYLINDER * mc + FLOPS_PER_RAY_FIXED)
    na = n_boxes + n_cylinders
    scene_bytes = 4 * (16 + 6 * n_boxes + 5 * n_cylinders + 8 * na + 4 * 8 + 5 * 16)
    out_bytes = nt * p * OUT_BYTES_PER_RAY
    kernel_bytes = out_bytes + scene_bytes + slot_bytes
    reorder = nt * p * OUT_BYTES_PER_RAY + rays * FRAME_BYTES_PER_RAY
    return {
        "rays": rays,
        "kernel_flops": float(kernel_flops),
        "cull_flops": float(cull),
        "flops": float(kernel_flops + cull),
        "kernel_bytes": float(kernel_bytes),
        "total_bytes": float(kernel_bytes + reorder + slot_bytes),
    }


def roofline_frames_per_s(cost: dict, peak_flops: float = 67e12, peak_bw: float = 3.35e12) -> float:
    """min(compute, memory) frames/s bound of a :func:`cost_per_frame` dict (H100 defaults)."""
    return min(peak_flops / cost["flops"], peak_bw / cost["total_bytes"])


def compare_frames(a: R.Frame, b: R.Frame) -> dict:
    """Host-side differences of two frame batches: max |depth diff| (finite pixels), NaN
    agreement, max rgb level diff and fraction of rgb entries off by > 1 level, fraction of
    pixels whose semantic ids differ, valid flags equal."""
    da, db = np.asarray(a.depth, np.float64), np.asarray(b.depth, np.float64)
    nan_same = bool(np.array_equal(np.isnan(da), np.isnan(db)))
    fin = np.isfinite(da) & np.isfinite(db)
    dd = np.abs(da - db)[fin]
    ra, rb = np.asarray(a.rgb, np.int32), np.asarray(b.rgb, np.int32)
    rd = np.abs(ra - rb)
    sem = np.any(np.asarray(a.semantic) != np.asarray(b.semantic), axis=-1)
    return {
        "depth_max_abs": float(dd.max()) if dd.size else 0.0,
        "depth_frac_gt_1e-5": float(np.mean(dd > 1e-5)) if dd.size else 0.0,
        "depth_nan_same": nan_same,
        "rgb_max_diff": int(rd.max()) if rd.size else 0,
        "rgb_frac_gt_1": float(np.mean(rd > 1)),
        "rgb_frac_ne": float(np.mean(rd > 0)),
        "semantic_frac_ne": float(np.mean(sem)),
        "valid_same": bool(np.array_equal(np.asarray(a.valid), np.asarray(b.valid))),
    }
