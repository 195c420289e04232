"""Fused Pallas renderer (render_pallas) == render.render_bruteforce, in interpret mode on CPU.

On CPU the kernel body is evaluated by XLA with the same float32 operations in the same order as
render.py, so the frames must be bit-identical (rgb, depth, semantic, valid). On GPU (Triton:
FMA contraction, div.full) the tolerance of render_pallas.compare_frames applies instead; that
is measured by the benchmark, not here.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import CameraConfig
from vln_jax.sim_jit import sim_jit
from vln_jax.world import camera, render
from vln_jax.world import render_pallas as rp
from vln_jax.world import scene_arrays as sa
from vln_jax.world.catalog import CAT_CEILING, CAT_FLOOR, CAT_WALL

CFG_SQ = CameraConfig(width=16, height=16, fov_deg=90.0, max_depth=10.0)  # 1 tile of 16 x 16
CFG_WIDE = CameraConfig(
    width=24, height=16, fov_deg=90.0, max_depth=10.0
)  # tiles 16 x 12 (pad 256)


def _quat(yaw, pitch=0.0, roll=0.0) -> np.ndarray:
    """(w, x, y, z) of Rz(yaw) Ry(pitch) Rx(roll), degrees (positive pitch looks down)."""

    def q(axis, deg):
        a = math.radians(deg) / 2
        v = np.zeros(4)
        v[0], v[1 + axis] = math.cos(a), math.sin(a)
        return v

    def mul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array(
            [
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            ]
        )

    return mul(mul(q(2, yaw), q(1, pitch)), q(0, roll)).astype(np.float32)


@pytest.fixture(scope="module")
def houses():
    """3 generated houses (budget 128 + 32) with 4 head-camera poses each: level, pitched and
    rolled, 3 cm off a wall face, high up looking down. Returns (houses, scenes, pos, quat)."""
    from vln_jax.config import WorldConfig
    from vln_jax.world import robot
    from vln_jax.world.export import free_poses
    from vln_jax.world.scene import generate_house

    cfg = WorldConfig()
    rng = np.random.default_rng(5)
    hs, scenes, pos, quat = [], [], [], []
    for seed in (3, 11, 42):
        h = generate_house(seed, cfg.scene, cfg.geodesic)
        s = h.to_arrays()
        hs.append(s)
        fp = free_poses(h, cfg, 2, rng)
        tilts = [(0.0, 0.0), (rng.uniform(20, 50), rng.uniform(-35, 35))]
        for (x, y, yaw), (pitch, roll) in zip(fp, tilts):
            p, q = camera.camera_pose(
                np.array([x, y, robot.STANDING_HEIGHT], np.float32),
                _quat(math.degrees(yaw), pitch, roll),
                "head",
            )
            pos.append(np.asarray(p)), quat.append(np.asarray(q))
        walls = np.flatnonzero(np.asarray(s.box_mask) & (np.asarray(s.box_cat) == CAT_WALL))
        w = rng.choice(walls)
        c, hh = np.asarray(s.box_center[w]), np.asarray(s.box_half[w])
        ax = int(np.argmin(hh[:2]))
        p = c.copy()
        p[ax] += hh[ax] + 0.03
        p[2] = 1.0
        pos.append(p.astype(np.float32))
        quat.append(_quat((180.0 if ax == 0 else -90.0) + 60.0, -20.0, 10.0))
        pos.append(np.array([*np.asarray(s.bounds[:2]) + 1.5, 2.0], np.float32))
        quat.append(_quat(45.0, 70.0, 0.0))
        scenes += [s] * 4
    return hs, sa.stack(scenes), np.stack(pos), np.stack(quat)


def _assert_equal(a, b, what):
    for name in ("rgb", "depth", "semantic", "valid"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and x.dtype == y.dtype, (
            f"{what}: {name} {x.shape} {x.dtype} vs {y.shape} {y.dtype}"
        )
        bad = np.argwhere(
            ~((x == y) | (np.isnan(x) & np.isnan(y))) if x.dtype.kind == "f" else x != y
        )
        assert bad.size == 0, f"{what}: {name} differs at {bad[:5].tolist()} ({len(bad)} entries)"


@pytest.mark.parametrize("cfg", [CFG_SQ, CFG_WIDE], ids=["16x16", "24x16"])
def test_pallas_equals_bruteforce(houses, cfg):
    _, scenes, pos, quat = houses
    ref = render.render_bruteforce_batch_jit(scenes, pos, quat, cfg=cfg)
    for tiled in (True, False):
        got = rp.render_pallas_batch_jit(scenes, pos, quat, cfg=cfg, tiled=tiled)
        _assert_equal(got, ref, f"{cfg.width}x{cfg.height} tiled={tiled}")
        diff = rp.compare_frames(got, ref)
        assert diff["semantic_frac_ne"] == 0.0 and diff["rgb_max_diff"] == 0, diff
    # the images are not trivial: walls, floor, ceiling and furniture are all seen
    cats = set(np.unique(np.asarray(ref.semantic)[..., 1]).tolist())
    assert {CAT_FLOOR, CAT_WALL, CAT_CEILING} <= cats and len(cats) >= 5, cats


def test_pallas_tilings_and_overflow_fallback(houses):
    """Several tiles per camera (8 x 8 -> 6 tiles of 64 rays) and 1-slot tiles (almost every tile
    overflows: the in-kernel fallback loops over all primitives) stay exact."""
    _, scenes, pos, quat = houses
    sl = slice(0, 8)
    sc = jax.tree.map(lambda x: np.asarray(x)[sl], scenes)
    ref = render.render_bruteforce_batch_jit(sc, pos[sl], quat[sl], cfg=CFG_WIDE)
    st = render.culling_stats_jit(
        sc, pos[sl], quat[sl], cfg=CFG_WIDE, tiling=render.Tiling(8, 8, 1, 1)
    )
    assert np.mean(np.asarray(st.boxes) > 1) > 0.5, "the 1-slot tiling should overflow often"
    for tiling in (
        render.Tiling(8, 8, 32, 8),
        render.Tiling(8, 8, 1, 1),
        render.Tiling(16, 24, 4, 2),
    ):
        got = rp.render_pallas_batch_jit(sc, pos[sl], quat[sl], cfg=CFG_WIDE, tiling=tiling)
        _assert_equal(got, ref, f"tiling {tiling}")


def test_pallas_three_houses_one_batch(houses):
    """B = 3, every env in a different house: each frame equals that house's own unbatched
    render_bruteforce (no mixing of per-env tables)."""
    hs, _, pos, quat = houses
    sel = [1, 5, 10]  # a camera of house 0, 1, 2
    scenes = sa.stack(hs)
    got = rp.render_pallas_batch_jit(scenes, pos[sel], quat[sel], cfg=CFG_WIDE)
    for b, k in enumerate(sel):
        one = render.render_bruteforce_jit(hs[b], pos[k], quat[k], cfg=CFG_WIDE)
        _assert_equal(jax.tree.map(lambda x, b=b: x[b], got), one, f"env {b} (house {b})")
    # different houses and poses give different images
    assert not np.array_equal(np.asarray(got.depth[0]), np.asarray(got.depth[1]))


def test_pallas_non_finite_pose(houses):
    """A NaN / inf / zero-quaternion pose gives valid=False, depth all NaN, semantic all -1 (and
    the same rgb as render.py, which renders such a camera at the origin); good envs in the same
    batch are unaffected."""
    _, sc, pos, quat = houses
    # all 12 cameras (the batch of test_pallas_equals_bruteforce[16x16]: its two programs), the
    # poses of cameras 1-3 made bad
    p, q = pos.copy(), quat.copy()
    p[1, 1] = np.nan
    q[2, 0] = np.inf
    q[3] = 0.0
    got = rp.render_pallas_batch_jit(sc, p, q, cfg=CFG_SQ, tiled=True)
    ref = render.render_bruteforce_batch_jit(sc, p, q, cfg=CFG_SQ)
    _assert_equal(got, ref, "non-finite poses")
    assert np.asarray(got.valid).tolist() == [True, False, False, False] + [True] * (len(p) - 4)
    assert np.all(np.isnan(np.asarray(got.depth[1:4])))
    assert np.all(np.asarray(got.semantic[1:4]) == -1)
    assert np.all(np.isfinite(np.asarray(got.depth[0]))) and np.all(np.isfinite(np.asarray(got.depth[4:])))
    with pytest.raises(ValueError, match="cam_pos must be"):
        rp.render_pallas_batch(sc, p[0], q[0], CFG_SQ)


def test_pallas_lowers_to_triton():
    """The kernel lowers to Triton IR for a CUDA target (no GPU needed: only the Pallas -> TTIR
    lowering runs here; PTX compilation happens on the GPU)."""
    from tests.world.test_render import make_house

    scenes = sa.stack([make_house(0), make_house(1)])
    pos = jnp.array([[1.0, 1.0, 0.4], [5.0, 2.0, 1.0]], jnp.float32)
    quat = jnp.asarray(np.stack([_quat(30.0), _quat(-100.0, 20.0, 5.0)]))
    cfg = CameraConfig(width=32, height=32)
    for tiled in (True, False):
        fn = sim_jit(lambda s, p, q, t=tiled: rp.render_pallas_batch(s, p, q, cfg, False, tiled=t))
        text = fn.trace(scenes, pos, quat).lower(lowering_platforms=("cuda",)).as_text()
        assert text.count("xla.gpu.triton") == 1, "expected exactly one fused Triton kernel"


def test_cost_counts():
    cfg = CameraConfig(width=64, height=64)
    brute = rp.cost_per_frame(cfg, 128, 32, tiled=False)
    # 16 tiles x 256 rays x (23 x 128 + 48 x 32 + 400)
    assert brute["kernel_flops"] == 4096 * (23 * 128 + 48 * 32 + 400)
    worst = rp.cost_per_frame(cfg, 128, 32)
    mean = rp.cost_per_frame(cfg, 128, 32, kept_boxes=4.2, kept_cylinders=1.0)
    assert worst["kernel_flops"] == 4096 * (23 * 32 + 48 * 8 + 400)
    assert mean["flops"] < worst["flops"] < brute["flops"]
    assert brute["kernel_bytes"] > 4096 * rp.OUT_BYTES_PER_RAY
    # roofline (H100) way above the targets: 400 k frames/s at 64 px, 60 k at 224 px
    assert rp.roofline_frames_per_s(worst) > 4e5
    big = CameraConfig(width=224, height=224)
    assert rp.roofline_frames_per_s(rp.cost_per_frame(big, 128, 32)) > 6e4
