"""The left/right mirror augmentation (``vln_jax.train.mirror``) checked against the renderer.

``mirror.py`` flips a training episode's preprocessed frames along the width and swaps the turn
labels, claiming (1) the flipped frame is what the camera would see in the mirror-image world,
the Go2's cameras being on the robot's centre line, and (2) flipping after preprocessing is
flipping the rendered frame. Checked here:

- the Go2's camera sites lie on the trunk's centre plane (lateral offset 0.0 m, head and mast), so
  the camera of a mirrored trunk pose is the mirrored camera (an off-centre mount is not);
- a procedural house mirrored about the vertical plane through the camera centre (world y -> -y,
  the house first shifted so the camera sits at y = 0), rendered from the mirrored camera pose,
  gives the original frame flipped left-right: depth and semantic ids (object, category, room)
  bit for bit. The renderer's boxes are axis-aligned, so the plane is the world x-z plane; it
  holds the optical axis for headings 0 / 180 deg, where the mirrored pose is the pose itself with
  its roll negated; for other headings the mirrored pose has its yaw negated too;
- RGB is NOT mirror-symmetric: the fixed sun (``render.SUN_DIR``) has a lateral component, so
  surfaces facing +y and -y are lit differently (20-24 levels of 255 on 8-44% of the pixels: walls,
  furniture sides and cylinders, never the floor or ceiling), and the floor / wall patterns are anchored
  to world coordinates (a flipped frame shows a mirrored pattern the renderer does not draw in
  the mirrored house). With plain patterns and the sun mirrored too, RGB is bit for bit equal;
- the navigator's preprocessing (``train.data._preprocess_frames``, bilinear resize) commutes
  with the flip to float32 rounding for the small preset's 64 x 64 inputs; for 224 x 224 (paper
  preset) the torch-exact bilinear weights are not flip-symmetric (the scale n / 224 is rounded
  to float32), so from 240 x 320 frames it commutes only to 1e-4 (normalised RGB, 0.6% of one
  8-bit level) and 2.3e-4 (normalised depth, 0.2 mm at std 0.9 m).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import CameraConfig
from vln_jax.model import navigator
from vln_jax.sim_jit import sim_jit
from vln_jax.train import data, mirror
from vln_jax.world import camera, render, robot, scene
from vln_jax.world import scene_arrays as sa
from vln_jax.world.catalog import CAT_CEILING, CAT_FLOOR, CAT_WALL

CFG = CameraConfig(width=32, height=24, fov_deg=90.0, max_depth=10.0, mount="head")
HOUSE_SEED = 3  # 6 rooms, 17 objects (55 boxes, 14 cylinders)

# Camera poses in the house of HOUSE_SEED: (x, y, z) metres, yaw / pitch / roll degrees (positive
# pitch looks down). Each sees several objects and an asymmetric view (checked below).
POSES = [
    ((2.9, 1.3, 0.37), 0.0, 0.0, 0.0),  # bedroom, level, heading +x (the plane holds the optical axis)
    ((10.0, 2.0, 0.37), 180.0, 10.0, 0.0),  # living room looking -x through two doors, pitched down
    ((1.3, 2.0, 0.37), 0.0, 5.0, 8.0),  # kitchen, pitched and rolled (the mirror negates the roll)
    ((6.0, 5.2, 0.40), 35.0, -5.0, -4.0),  # dining room, oblique heading (the mirror negates the yaw)
    ((7.5, 3.0, 0.37), -110.0, 0.0, 3.0),  # living room looking back at the sofa
]


def _quat(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """[4] float32 (w, x, y, z) of Rz(yaw) Ry(pitch) Rx(roll), degrees."""

    def mul(a, b):
        (w1, x1, y1, z1), (w2, x2, y2, z2) = a, b
        return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])

    def axis(k, deg):
        v = np.zeros(4)
        v[0], v[1 + k] = np.cos(np.radians(deg) / 2), np.sin(np.radians(deg) / 2)
        return v

    return mul(mul(axis(2, yaw), axis(1, pitch)), axis(0, roll)).astype(np.float32)


def _mirror_quat(q: np.ndarray) -> np.ndarray:
    """[..., 4] (w, x, y, z) -> the rotation M R M, M = diag(1, -1, 1): (w, -x, y, -z). Exact in
    float32: quat_to_mat of it is M R M bit for bit (every entry is the same expression or its
    negation), and it maps the camera's rays to the mirrored rays of the flipped pixels."""
    return np.asarray(q) * np.array([1, -1, 1, -1], np.float32)


def _shift_y(s: sa.SceneArrays, dy: float) -> sa.SceneArrays:
    """House ``s`` translated by -dy along world y (in float64, then float32)."""

    def sub(a, cols):
        a = np.array(a, np.float64)
        a[..., cols] -= dy
        return a.astype(np.float32)

    return s._replace(box_center=sub(s.box_center, [1]), cyl_center=sub(s.cyl_center, [1]),
                      obj_center=sub(s.obj_center, [1]), room_rect=sub(s.room_rect, [1, 3]),
                      bounds=sub(s.bounds, [1, 3]))


def _mirror_y(s: sa.SceneArrays) -> sa.SceneArrays:
    """House ``s`` reflected about the plane y = 0 (exact: float32 negation). Boxes are axis-
    aligned and cylinders vertical, so negating the centres' y reflects them (half extents and
    radii unchanged); room rects (x0, y0, x1, y1) -> (x0, -y1, x1, -y0)."""

    def neg_y(a):
        a = np.array(a, np.float32)
        a[..., 1] = -a[..., 1]
        return a

    r, b = np.asarray(s.room_rect, np.float32), np.asarray(s.bounds, np.float32)
    return s._replace(box_center=neg_y(s.box_center), cyl_center=neg_y(s.cyl_center),
                      obj_center=neg_y(s.obj_center),
                      room_rect=np.stack([r[:, 0], -r[:, 3], r[:, 2], -r[:, 1]], -1),
                      bounds=np.array([b[0], -b[3], b[2], -b[1]], np.float32))


def _plain(s: sa.SceneArrays) -> sa.SceneArrays:
    """House ``s`` with every surface pattern plain (PATTERN_PLAIN)."""
    return s._replace(box_pattern=np.zeros_like(s.box_pattern),
                      room_floor_pattern=np.zeros_like(s.room_floor_pattern),
                      room_wall_pattern=np.zeros_like(s.room_wall_pattern))


def _clear(s: sa.SceneArrays, p: np.ndarray, margin: float = 0.1) -> bool:
    """Point p [3] is at least ``margin`` metres outside every box and cylinder of ``s`` (a
    camera inside a primitive does not see it, so such a pose would test little)."""
    lo = np.asarray(s.box_center) - np.asarray(s.box_half) - margin  # [NB, 3]
    hi = np.asarray(s.box_center) + np.asarray(s.box_half) + margin
    in_box = np.asarray(s.box_mask) & np.all((p > lo) & (p < hi), -1)  # [NB]
    c, hz = np.asarray(s.cyl_center), np.asarray(s.cyl_half_height) + margin  # [NC, 3], [NC]
    near_axis = np.hypot(c[:, 0] - p[0], c[:, 1] - p[1]) < np.asarray(s.cyl_radius) + margin  # [NC]
    in_cyl = np.asarray(s.cyl_mask) & near_axis & (np.abs(c[:, 2] - p[2]) < hz)  # [NC]
    return not (in_box.any() or in_cyl.any())


def _flip(x: np.ndarray) -> np.ndarray:
    """[H, W, ...] image flipped left-right."""
    return np.asarray(x)[:, ::-1]


@pytest.fixture(scope="module")
def house() -> sa.SceneArrays:
    return scene.house_arrays(scene.generate_house(HOUSE_SEED))


def _pairs(s: sa.SceneArrays):
    """Per pose: (original Frame, Frame of the mirrored house from the mirrored camera), the house
    shifted so the camera centre is on the mirror plane y = 0 (the camera position is unchanged)."""
    out = []
    for (x, y, z), yaw, pitch, roll in POSES:
        a = _shift_y(s, y)
        pos, q = np.array([x, 0.0, z], np.float32), _quat(yaw, pitch, roll)
        assert _clear(a, pos), f"pose {(x, y, z)} is inside a primitive"
        f = render.render_jit(a, pos, q, cfg=CFG)
        g = render.render_jit(_mirror_y(a), pos, _mirror_quat(q), cfg=CFG)
        out.append((f, g))
    return out


def test_go2_cameras_are_on_the_centre_line_and_mirror_with_the_trunk():
    model = robot.load_model()
    trunk = model.body(robot.TRUNK_BODY).id
    for mount, site in (("head", robot.HEAD_CAMERA_SITE), ("mast", robot.MAST_CAMERA_SITE)):
        s = model.site(site)
        assert int(s.bodyid[0]) == trunk, f"{site} is not on the trunk"
        np.testing.assert_allclose(s.pos, camera.MOUNTS[mount], atol=1e-9, err_msg=site)
        np.testing.assert_allclose(model.cam(site).pos, camera.MOUNTS[mount], atol=1e-9)
        assert s.pos[1] == 0.0 and camera.MOUNTS[mount][1] == 0.0, f"{site}: lateral offset {s.pos[1]} m"
    # The camera of the mirrored trunk pose (about world y = 0: pos y -> -y, quat -> M R M) is the
    # mirror image of the camera, for rolled / pitched / yawed trunks anywhere.
    rng = np.random.default_rng(0)
    tpos = rng.uniform(-3, 3, (16, 3)).astype(np.float32)  # [16, 3] trunk positions
    tq = rng.normal(size=(16, 4)).astype(np.float32)  # [16, 4] random trunk orientations
    tq /= np.linalg.norm(tq, axis=-1, keepdims=True)
    m = np.array([1, -1, 1], np.float32)
    pose = jax.jit(jax.vmap(camera.camera_pose, in_axes=(0, 0, None)))
    for mount in ("head", "mast"):
        off = camera.mount_offset(mount)
        cp, cq = map(np.asarray, pose(tpos, tq, off))  # [16, 3], [16, 4]
        mp, mq = map(np.asarray, pose(tpos * m, _mirror_quat(tq), off))
        np.testing.assert_allclose(mp, cp * m, atol=1e-6, err_msg=mount)
        np.testing.assert_allclose(mq, _mirror_quat(cq), atol=1e-7, err_msg=mount)
    # ... which fails for a camera off the centre line: 5 cm to the left, the mirrored trunk's
    # camera is up to 10 cm from the mirrored camera.
    cp, _ = map(np.asarray, pose(tpos, tq, jnp.array([0.33, 0.05, 0.04])))
    mp, _ = map(np.asarray, pose(tpos * m, _mirror_quat(tq), jnp.array([0.33, 0.05, 0.04])))
    assert np.abs(mp - cp * m).max() > 0.05


def test_mirrored_house_renders_the_flipped_depth_and_semantics(house):
    cats_seen = set()
    for i, (f, g) in enumerate(_pairs(house)):
        d, gd = np.asarray(f.depth), np.asarray(g.depth)  # [H, W] metres
        sem, gsem = np.asarray(f.semantic), np.asarray(g.semantic)  # [H, W, 3] obj, cat, room
        assert bool(f.valid) and bool(g.valid)
        # the view is not symmetric itself, so a render that ignored the mirror would fail here
        assert np.abs(gd - d).max() > 0.5, f"pose {i}: the mirrored render equals the unflipped frame"
        assert len(set(np.unique(sem[..., 0]).tolist()) - {-1}) >= 1, f"pose {i}: no object in view"
        # bit for bit in practice (float32 ray maths is sign-symmetric); 1e-5 m leaves XLA room
        np.testing.assert_allclose(gd, _flip(d), rtol=0, atol=1e-5, err_msg=f"pose {i} depth")
        np.testing.assert_array_equal(gsem, _flip(sem), err_msg=f"pose {i} semantic (obj, cat, room)")
        cats_seen |= set(np.unique(sem[..., 1]).tolist())
    assert {CAT_FLOOR, CAT_WALL, CAT_CEILING} < cats_seen and len(cats_seen) >= 8, cats_seen


def test_rgb_is_mirror_symmetric_only_with_a_mirrored_sun_and_plain_patterns(house, monkeypatch):
    sx, sy, sz = (float(np.float32(v)) for v in render.SUN_DIR)
    assert abs(sy) > 0.2  # the sun has a lateral component (0.2506): +y and -y faces differ
    # 1) plain patterns, the renderer's sun: RGB differs, never on the floor / ceiling (vertical
    # normals), by at most what the sun's horizontal part can change (+1 for the uint8 rounding).
    worst = 0
    for i, (f, g) in enumerate(_pairs(_plain(house))):
        diff = np.abs(np.asarray(g.rgb, np.int32) - _flip(np.asarray(f.rgb, np.int32)))  # [H, W, 3]
        diff = diff.max(-1)  # [H, W]
        cat = _flip(np.asarray(f.semantic)[..., 1])  # [H, W]
        assert not np.any(diff[(cat == CAT_FLOOR) | (cat == CAT_CEILING)]), f"pose {i}"
        assert diff.max() <= 255 * render.SUN * np.hypot(sx, sy) + 1, f"pose {i}: {diff.max()}"
        worst = max(worst, int(diff.max()))
    # measured: 20-24 levels (walls facing +-y, furniture sides, cylinders) on 8-44% of the pixels
    assert worst >= 10, f"RGB became mirror-symmetric ({worst}): update this test and mirror.py's docstring"
    # 2) the flipped frame is the mirrored house lit by the mirrored sun: RGB bit for bit (plain
    # patterns); with the house's floor / wall patterns only floor and wall pixels differ.
    # a new function (jit caches traces per function, and render_jit's trace has the real sun);
    # brute force (bit-identical to the tiled render, 1 s to compile instead of 4 s)
    fresh = sim_jit(lambda s, p, q, cfg: render.render_bruteforce(s, p, q, cfg), static_argnames=("cfg",))
    monkeypatch.setattr(render, "SUN_DIR", (sx, -sy, sz))
    try:
        for (x, y, z), yaw, pitch, roll in POSES:
            pos, q = np.array([x, 0.0, z], np.float32), _quat(yaw, pitch, roll)
            for s, patterned in ((_plain(house), False), (house, True)):
                f = render.render_jit(_shift_y(s, y), pos, q, cfg=CFG)  # traced earlier: the real sun
                g = fresh(_mirror_y(_shift_y(s, y)), pos, _mirror_quat(q), cfg=CFG)
                rgb, grgb = _flip(np.asarray(f.rgb)), np.asarray(g.rgb)  # [H, W, 3] uint8
                if not patterned:
                    np.testing.assert_array_equal(grgb, rgb, err_msg=f"pose {(x, y, z)}")
                else:
                    cat = _flip(np.asarray(f.semantic)[..., 1])
                    off = np.any(grgb != rgb, -1) & (cat != CAT_FLOOR) & (cat != CAT_WALL)
                    assert not np.any(off), f"pose {(x, y, z)}: RGB differs off the patterned surfaces"
    finally:
        monkeypatch.undo()
        jax.clear_caches()  # no trace of the patched sun outlives this test


@pytest.mark.parametrize("preset, raw_hw, tol", [
    # up- and down-sampling, an odd width: float32 rounding only (measured 2.4e-7 / 9.5e-7)
    ("small", ((24, 32), (48, 80), (100, 90)), 1e-6),
    # 224 px: flip-asymmetric bilinear weights; measured 1e-4 (rgb) / 2.3e-4 (depth), normalised
    ("paper", ((240, 320),), 1e-3),
])
def test_preprocessing_commutes_with_the_flip(preset, raw_hw, tol):
    vc = dataclasses.replace(navigator.preset(preset).vision, depth_mean=1.7, depth_std=0.9,
                             depth_fill=10.0)
    prep = data.preprocess_fn(vc)
    rng = np.random.default_rng(1)
    b, t = 2, 2
    for h, w in raw_hw:
        rgb = rng.integers(0, 256, (b * t, h, w, 3), dtype=np.uint8)  # [N, H, W, 3] raw frames
        depth = rng.uniform(0.1, 10.0, (b * t, h, w)).astype(np.float32)  # [N, H, W] metres
        depth[0, 3, 5], depth[1, 2, w - 1], depth[2, h - 1, 0] = np.nan, np.inf, -np.inf  # filled
        r, d = prep(rgb, depth)  # [N, 64, 64, 3], [N, 64, 64, 1] (small)
        rf, df = prep(rgb[:, :, ::-1], depth[:, :, ::-1])  # preprocess(flip(frame))
        assert r.shape[1:3] != (h, w) and d.shape[1:3] != (h, w), "the resize must run"
        every = jnp.ones((b,), bool)
        r5, d5 = (x.reshape((b, t) + x.shape[1:]) for x in (r, d))  # [B, T, h, w, C] batch layout
        # flip(preprocess(frame)), as the augmentation does it
        r_then_flip = np.asarray(mirror.flip_width(r5, every)).reshape(r.shape)
        d_then_flip = np.asarray(mirror.flip_width(d5, every)).reshape(d.shape)
        np.testing.assert_allclose(np.asarray(rf), r_then_flip, rtol=0, atol=tol, err_msg=f"rgb {h}x{w}")
        np.testing.assert_allclose(np.asarray(df), d_then_flip, rtol=0, atol=tol,
                                   err_msg=f"depth {h}x{w}")
        # an un-flipped frame does not match (the comparison has teeth)
        assert np.abs(np.asarray(rf) - np.asarray(r)).max() > 1.0
