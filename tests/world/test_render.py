"""Ray caster tests: depth/semantic parity with mujoco.mj_ray, batching, bad poses, semantics.

The house (hand-made, 2 rooms, metres; walls 0.12 thick on the centre lines, ceiling 2.5):

    y=4  +-----------------+-----------+
         |   bed (obj 0)   |  wardrobe |      room 0: x 0..4, planks floor, striped walls
         |                 |  (obj 2)  |      room 1: x 4..7, checker floor, grid walls
         |      lamp       door (y 1.5..2.5,  interior wall x = 4 with a lintel above z 2.1)
         |     (obj 5)     |  table(1) |
         |  plant (obj 3)  |  bin (4)  |
    y=0  +-----------------+-----------+
        x=0               x=4         x=7
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vln_jax.config import CameraConfig
from vln_jax.sim_jit import sim_jit
from vln_jax.world import camera, mjcf, render
from vln_jax.world import scene_arrays as sa
from vln_jax.world.catalog import CAT_CEILING, CAT_FLOOR, CAT_WALL, CATEGORY_ID

CFG = CameraConfig(width=32, height=24, fov_deg=90.0, max_depth=10.0, mount="head")
WALL_RGB = (0.7, 0.7, 0.7)
T = 0.06  # half wall thickness


def _wall(cx, cy, hx, hy, z0=0.0, z1=2.5):
    return dict(
        center=(cx, cy, (z0 + z1) / 2),
        half=(hx, hy, (z1 - z0) / 2),
        rgb=WALL_RGB,
        pattern=0,
        obj=-1,
        cat=CAT_WALL,
        region=-1,
    )


def _box(center, half, obj, cat, region, rgb=(0.6, 0.4, 0.2), pattern=0):
    return dict(
        center=center,
        half=half,
        rgb=rgb,
        pattern=pattern,
        obj=obj,
        cat=CATEGORY_ID[cat],
        region=region,
    )


def _cyl(center, r, hh, obj, cat, region, rgb=(0.2, 0.6, 0.3)):
    return dict(
        center=center,
        radius=r,
        half_height=hh,
        rgb=rgb,
        obj=obj,
        cat=CATEGORY_ID[cat],
        region=region,
    )


def make_house(variant: int = 0) -> sa.SceneArrays:
    """variant 0: the house above; 1: furniture moved, lower ceiling; 2: fewer objects, new colours."""
    ceil = (2.5, 2.4, 2.6)[variant]
    walls = [
        _wall(3.5, 0.0, 3.5 + T, T, z1=ceil),  # south
        _wall(3.5, 4.0, 3.5 + T, T, z1=ceil),  # north
        _wall(0.0, 2.0, T, 2.0 + T, z1=ceil),  # west
        _wall(7.0, 2.0, T, 2.0 + T, z1=ceil),  # east
        _wall(4.0, 0.75, T, 0.75, z1=ceil),  # interior, below the door
        _wall(4.0, 3.25, T, 0.75, z1=ceil),  # interior, above the door
        _wall(4.0, 2.0, T, 0.5, z0=2.1, z1=ceil),  # lintel
    ]
    dx = 0.3 * variant
    boxes = [
        _box((1.0 + dx, 3.2, 0.25), (0.9, 0.6, 0.25), 0, "bed", 0, pattern=2),  # bed frame
        _box((1.0 + dx, 3.75, 0.5), (0.9, 0.05, 0.5), 0, "bed", 0),  # headboard
        _box((5.5, 2.0, 0.74), (0.6, 0.4, 0.02), 1, "dining_table", 1, pattern=1),  # table top
        *[
            _box(
                (5.5 + sx * 0.55, 2.0 + sy * 0.35, 0.36), (0.025, 0.025, 0.36), 1, "dining_table", 1
            )
            for sx in (-1, 1)
            for sy in (-1, 1)
        ],
        _box(
            (6.5, 3.5 - 0.2 * variant, 0.45),
            (0.3, 0.25, 0.45),
            2,
            "wardrobe",
            1,
            rgb=(0.9, 0.9, 0.85),
        ),
    ]
    cyls = [
        _cyl((3.0, 0.8, 0.3), 0.2, 0.3, 3, "plant", 0),
        _cyl((6.3 - dx, 0.6, 0.3), 0.18, 0.3, 4, "trash_bin", 1, rgb=(0.5, 0.5, 0.55)),
        _cyl((2.5, 2.5, 0.75), 0.02, 0.75, 5, "floor_lamp", 0, rgb=(0.2, 0.2, 0.2)),
        _cyl(
            (2.5, 2.5, 1.55), 0.25, 0.15, 5, "floor_lamp", 0, rgb=(0.95, 0.9, 0.75)
        ),  # shade (see its bottom cap)
    ]
    objects = [
        dict(
            center=(1.0 + dx, 3.2, 0.5),
            half=(0.9, 0.6, 0.5),
            cat=CATEGORY_ID["bed"],
            room=0,
            portable=False,
        ),
        dict(
            center=(5.5, 2.0, 0.38),
            half=(0.6, 0.4, 0.38),
            cat=CATEGORY_ID["dining_table"],
            room=1,
            portable=False,
        ),
        dict(
            center=(6.5, 3.5, 0.45),
            half=(0.3, 0.25, 0.45),
            cat=CATEGORY_ID["wardrobe"],
            room=1,
            portable=False,
        ),
        dict(
            center=(3.0, 0.8, 0.3),
            half=(0.2, 0.2, 0.3),
            cat=CATEGORY_ID["plant"],
            room=0,
            portable=False,
        ),
        dict(
            center=(6.3, 0.6, 0.3),
            half=(0.18, 0.18, 0.3),
            cat=CATEGORY_ID["trash_bin"],
            room=1,
            portable=False,
        ),
        dict(
            center=(2.5, 2.5, 0.85),
            half=(0.25, 0.25, 0.85),
            cat=CATEGORY_ID["floor_lamp"],
            room=0,
            portable=False,
        ),
    ]
    if variant == 2:
        boxes, cyls, objects = boxes[:2], cyls[:1], objects[:1] + objects[3:4]
    rooms = [
        dict(
            rect=(0.0, 0.0, 4.0, 4.0),
            type=0,
            floor_rgb=(0.62, 0.45, 0.30),
            floor_pattern=2,
            wall_rgb=(0.8, 0.74, 0.86),
            wall_pattern=3,
        ),
        dict(
            rect=(4.0, 0.0, 7.0, 4.0),
            type=2,
            floor_rgb=(0.8, 0.78, 0.72) if variant != 2 else (0.4, 0.5, 0.6),
            floor_pattern=1,
            wall_rgb=(0.96, 0.92, 0.8),
            wall_pattern=4,
        ),
    ]
    return sa.from_primitives(
        boxes=walls + boxes,
        cylinders=cyls,
        rooms=rooms,
        objects=objects,
        bounds=(0.0, 0.0, 7.0, 4.0),
        ceiling_height=ceil,
        max_boxes=32,
        max_cylinders=8,
        max_objects=8,
    )


def quat_ypr(yaw, pitch=0.0, roll=0.0) -> np.ndarray:
    """(w, x, y, z) of Rz(yaw) Ry(pitch) Rx(roll), degrees; positive pitch looks down."""

    def q(axis, deg):
        a = math.radians(deg) / 2
        v = np.zeros(4)
        v[0], v[1 + axis] = math.cos(a), math.sin(a)
        return v

    out = np.zeros(4)
    tmp = np.zeros(4)
    mujoco.mju_mulQuat(tmp, q(2, yaw), q(1, pitch))
    mujoco.mju_mulQuat(out, tmp, q(0, roll))
    return out


# Camera poses (pos, quat) for the parity test: level, pitched, rolled, through the door, from high up.
POSES = [
    ((1.0, 1.0, 0.40), quat_ypr(35.0)),
    ((2.0, 1.8, 0.45), quat_ypr(80.0, pitch=25.0)),  # looking down at the bed and the floor
    ((3.0, 2.0, 0.35), quat_ypr(0.0, pitch=-10.0, roll=20.0)),  # through the door, rolled
    ((6.0, 1.2, 1.20), quat_ypr(150.0, pitch=-30.0)),  # looking up: lintel, ceiling
    (
        (2.3, 2.2, 0.30),
        quat_ypr(45.0, pitch=-60.0, roll=-15.0),
    ),  # under the lamp shade (bottom cap)
    ((5.0, 3.0, 0.50), quat_ypr(-100.0, pitch=15.0, roll=10.0)),  # table, legs, bin
]


@pytest.fixture(scope="module")
def house() -> sa.SceneArrays:
    return make_house(0)


@pytest.fixture(scope="module")
def mj_house(house):
    model = mujoco.MjModel.from_xml_string(mjcf.house_only_mjcf(house))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def test_depth_and_category_match_mj_ray(house, mj_house):
    model, data = mj_house
    dirs_cam = camera.ray_directions(CFG).reshape(-1, 3).astype(np.float64)  # [R, 3]
    group0 = np.array([1, 0, 0, 0, 0, 0], np.uint8)
    geomid = np.zeros(1, np.int32)
    n_checked, kinds_seen, cats_seen = 0, set(), set()
    for pos, quat in POSES:
        f = render.render_checked(
            house, np.asarray(pos, np.float32), np.asarray(quat, np.float32), CFG
        )
        depth = np.asarray(f.depth).reshape(-1)
        cat = np.asarray(f.semantic)[..., 1].reshape(-1)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))  # independent rotation
        world = dirs_cam @ mat.reshape(3, 3).T  # [R, 3]
        for k in range(world.shape[0]):
            dist = mujoco.mj_ray(
                model, data, np.asarray(pos, np.float64), world[k], group0, 1, -1, geomid
            )
            want = CFG.max_depth if dist < 0 else min(dist * dirs_cam[k, 0], CFG.max_depth)
            assert abs(depth[k] - want) <= 1e-3, (
                f"depth mismatch at pose {pos} pixel {divmod(k, CFG.width)}: jax {depth[k]:.5f} m vs mj_ray {want:.5f} m "
                f"(geom {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(geomid[0]))})"
            )
            if dist >= 0:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(geomid[0]))
                assert cat[k] == mjcf.geom_category(name), (
                    f"category mismatch at pose {pos} pixel {divmod(k, CFG.width)}: jax cat {cat[k]} vs mj_ray geom {name}"
                )
                cats_seen.add(int(cat[k]))
                kinds_seen.add(name.split("_")[0][:3])
            n_checked += 1
    assert n_checked >= 200
    # the poses really exercise every primitive class
    assert {CAT_FLOOR, CAT_WALL, CAT_CEILING} <= cats_seen, cats_seen
    assert {"box", "cyl", "flo", "cei"} <= kinds_seen, kinds_seen


def test_batched_equals_one_by_one():
    houses = [make_house(v) for v in range(3)]
    scenes = sa.stack(houses)
    pos = np.asarray([p for p, _ in POSES[:3]], np.float32)  # [3, 3]
    quat = np.asarray([q for _, q in POSES[:3]], np.float32)  # [3, 4]
    fb = render.render_batch_jit(scenes, pos, quat, cfg=CFG)
    assert fb.rgb.shape == (3, CFG.height, CFG.width, 3) and fb.rgb.dtype == jnp.uint8
    assert fb.semantic.shape == (3, CFG.height, CFG.width, 3) and fb.semantic.dtype == jnp.int32
    for i in range(3):
        f1 = render.render_jit(houses[i], pos[i], quat[i], cfg=CFG)
        for name in ("rgb", "depth", "semantic", "valid"):
            np.testing.assert_array_equal(
                np.asarray(getattr(fb, name))[i],
                np.asarray(getattr(f1, name)),
                err_msg=f"env {i} {name}",
            )
    # the three houses really differ
    assert not np.array_equal(
        np.asarray(fb.depth[0]),
        np.asarray(render.render_jit(houses[1], pos[0], quat[0], cfg=CFG).depth),
    )


def test_non_finite_pose_is_an_error(house):
    good_q = np.asarray(quat_ypr(0.0), np.float32)
    with pytest.raises(ValueError, match="camera pose.*non-finite"):
        render.render_checked(house, np.array([1.0, np.nan, 0.4], np.float32), good_q, CFG)
    with pytest.raises(ValueError, match="camera pose.*non-finite"):
        render.render_checked(
            house,
            np.array([1.0, 1.0, 0.4], np.float32),
            np.array([np.inf, 0, 0, 0], np.float32),
            CFG,
        )
    with pytest.raises(ValueError, match="camera pose.*zero norm"):
        render.render_checked(
            house, np.array([1.0, 1.0, 0.4], np.float32), np.zeros(4, np.float32), CFG
        )
    scenes = sa.stack([house, house])
    pos = np.array([[1.0, 1.0, 0.4], [1.0, 1.0, np.nan]], np.float32)
    with pytest.raises(ValueError, match=r"camera pose.*non-finite.*\[1\]"):
        render.render_checked(scenes, pos, np.stack([good_q, good_q]), CFG)
    # inside jit nothing can raise: the frame says valid=False and its depth is NaN, never a black image
    f = render.render_jit(house, jnp.array([1.0, jnp.nan, 0.4]), jnp.asarray(good_q), cfg=CFG)
    assert not bool(f.valid)
    assert np.all(np.isnan(np.asarray(f.depth)))
    assert np.all(np.asarray(f.semantic) == -1)
    ok = render.render_jit(house, jnp.array([1.0, 1.0, 0.4]), jnp.asarray(good_q), cfg=CFG)
    assert bool(ok.valid) and np.all(np.isfinite(np.asarray(ok.depth)))


def _centre(frame) -> tuple[float, np.ndarray]:
    """Depth and semantic of the pixel just below-right of the image centre."""
    i, j = CFG.height // 2, CFG.width // 2
    return float(frame.depth[i, j]), np.asarray(frame.semantic[i, j])


def test_semantic_ids(house):
    # Camera in room 1 at (6.5, 1.5, 0.45) looking +y: the wardrobe (obj 2, room 1) front face is at
    # y = 3.5 - 0.25 = 3.25, so depth = 3.25 - 1.5 = 1.75 m (a face perpendicular to the optical axis).
    f = render.render_checked(
        house, np.array([6.5, 1.5, 0.45], np.float32), quat_ypr(90.0).astype(np.float32), CFG
    )
    d, sem = _centre(f)
    assert abs(d - 1.75) < 1e-4, d
    assert sem.tolist() == [2, CATEGORY_ID["wardrobe"], 1]
    # bottom row of a level camera at z = 0.4 in room 0 looking +x hits the floor of room 0:
    # v = 23.5, (v - cy) / fy = 11.5 / 16, so depth = 0.4 * 16 / 11.5 = 0.5565 m; the top row meets
    # the ceiling 2.1 * 16 / 11.5 = 2.92 m ahead, at x = 3.42 (still room 0).
    f = render.render_checked(
        house, np.array([0.5, 2.0, 0.4], np.float32), quat_ypr(0.0).astype(np.float32), CFG
    )
    assert np.asarray(f.semantic[-1, CFG.width // 2]).tolist() == [-1, CAT_FLOOR, 0]
    assert abs(float(f.depth[-1, CFG.width // 2]) - 0.4 * 16 / 11.5) < 1e-4
    # top row sees the ceiling over room 0
    assert np.asarray(f.semantic[0, CFG.width // 2]).tolist() == [-1, CAT_CEILING, 0]
    # the interior wall (x = 4) takes the region of the room it faces: from room 1 looking -x ...
    f = render.render_checked(
        house, np.array([5.5, 3.2, 1.2], np.float32), quat_ypr(180.0).astype(np.float32), CFG
    )
    d, sem = _centre(f)
    assert sem.tolist() == [-1, CAT_WALL, 1] and abs(d - (5.5 - 4.0 - T)) < 1e-4
    wall_rgb_room1 = np.asarray(f.rgb[CFG.height // 2, CFG.width // 2])
    # ... and from room 0 looking +x
    f = render.render_checked(
        house, np.array([2.5, 3.2, 1.2], np.float32), quat_ypr(0.0).astype(np.float32), CFG
    )
    d, sem = _centre(f)
    assert sem.tolist() == [-1, CAT_WALL, 0] and abs(d - (4.0 - T - 2.5)) < 1e-4
    assert not np.array_equal(np.asarray(f.rgb[CFG.height // 2, CFG.width // 2]), wall_rgb_room1), (
        "wall colour ignores the room"
    )
    # a cylinder: the plant (obj 3, room 0) at (3.0, 0.8), r = 0.2, seen from (1.5, 0.8, 0.3) along +x: depth 1.3 m
    f = render.render_checked(
        house, np.array([1.5, 0.8, 0.3], np.float32), quat_ypr(0.0).astype(np.float32), CFG
    )
    d, sem = _centre(f)
    assert sem.tolist() == [3, CATEGORY_ID["plant"], 0]
    # the pixel ray is 1/32 rad off the axis, so it meets the curved side ~4 mm later: 1.3042 m
    assert abs(d - 1.3042) < 1e-3, d


def test_depth_clipped_float32(house):
    cfg = CameraConfig(width=8, height=6, fov_deg=90.0, max_depth=2.0)
    # from the west end of the house looking east along y = 2 (through the door): the east wall is 6.9 m away
    f = render.render_checked(
        house, np.array([0.2, 2.0, 1.0], np.float32), quat_ypr(0.0).astype(np.float32), cfg
    )
    depth = np.asarray(f.depth)
    assert depth.dtype == np.float32 and depth.shape == (6, 8)
    assert depth.max() <= 2.0 and depth.min() >= 0.0
    assert np.any(depth == np.float32(2.0)), "far pixels must read max_depth"
    ray = sim_jit(render.cast_ray)(
        house, jnp.array([0.2, 2.0, 1.0]), jnp.array([1.0, 0.0, 0.0]), jnp.float32(2.0)
    )
    assert int(ray.kind) == render.KIND_NONE and int(ray.cat) == 0 and not np.isfinite(float(ray.t))
    ray = sim_jit(render.cast_ray)(
        house, jnp.array([0.2, 2.0, 1.0]), jnp.array([1.0, 0.0, 0.0]), jnp.float32(10.0)
    )
    assert int(ray.kind) == render.KIND_BOX and abs(float(ray.t) - (7.0 - T - 0.2)) < 1e-5
    np.testing.assert_allclose(np.asarray(ray.normal), [-1.0, 0.0, 0.0])


def test_camera_pose_mounts():
    ident = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    zero = np.zeros(3, np.float32)
    for mount in ("head", "mast"):
        pos, quat = camera.camera_pose(zero, ident, mount)
        np.testing.assert_allclose(np.asarray(pos), camera.MOUNTS[mount], atol=1e-7)
        np.testing.assert_allclose(np.asarray(quat), ident)
    head, _ = camera.camera_pose(zero, ident, "head")
    mast, _ = camera.camera_pose(zero, ident, "mast")
    assert not np.allclose(np.asarray(head), np.asarray(mast))
    np.testing.assert_allclose(np.asarray(head), [0.33, 0.0, 0.04], atol=1e-7)
    np.testing.assert_allclose(np.asarray(mast), [0.0, 0.0, 0.5], atol=1e-7)
    # trunk yawed +90 degrees at (1, 2, 0.3): the head camera sits 0.33 m along world +y, 4 cm up
    pos, _ = camera.camera_pose(
        np.array([1.0, 2.0, 0.3], np.float32), quat_ypr(90.0).astype(np.float32), "head"
    )
    np.testing.assert_allclose(np.asarray(pos), [1.0, 2.33, 0.34], atol=1e-6)
    with pytest.raises(ValueError, match="camera.mount"):
        camera.camera_pose(zero, ident, "belly")
    k = camera.intrinsics(CFG)
    assert k["fx"] == pytest.approx(16.0) and k["fy"] == pytest.approx(16.0)
    assert k["cx"] == 16.0 and k["cy"] == 12.0
    assert k["fov_y_deg"] == pytest.approx(math.degrees(2 * math.atan(12 / 16)))
    dirs = camera.ray_directions(CFG)
    assert dirs.shape == (24, 32, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    assert dirs[0, 0, 1] > 0 and dirs[0, 0, 2] > 0  # top-left pixel looks left (+y) and up (+z)


def test_house_mjcf_geoms(house):
    geoms = mjcf.house_geoms_xml(house)
    n_box, n_cyl = int(np.sum(house.box_mask)), int(np.sum(house.cyl_mask))
    assert len(geoms) == n_box + n_cyl + 2 + 1  # + one floor slab per room + the ceiling
    assert all('contype="0" conaffinity="0"' in g for g in geoms)
    solid = mjcf.house_geoms_xml(house, collide=True)
    assert sum('conaffinity="2"' in g for g in solid) == n_box + n_cyl
    model = mujoco.MjModel.from_xml_string(mjcf.house_only_mjcf(house))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for r in range(2):
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"floor_room{r}")
        assert data.geom_xpos[gid][2] + model.geom_size[gid][2] == 0.0, (
            "floor slab top must be exactly z = 0"
        )
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ceiling")
    assert data.geom_xpos[gid][2] - model.geom_size[gid][2] == float(house.ceiling_height)


def test_cpu_render_time_smoke():
    """64x64, batch 8 compiles and renders (the time is printed; the benchmark measures it on GPU)."""
    import time

    cfg = CameraConfig(width=64, height=64)
    scenes = sa.stack([make_house(v % 3) for v in range(8)])
    pos = np.tile(np.array([[1.0, 1.0, 0.4]], np.float32), (8, 1))
    quat = np.tile(quat_ypr(30.0).astype(np.float32)[None], (8, 1))
    f = render.render_batch_jit(scenes, pos, quat, cfg=cfg)
    jax.block_until_ready(f)
    t0 = time.perf_counter()
    f = jax.block_until_ready(render.render_batch_jit(scenes, pos, quat, cfg=cfg))
    dt = time.perf_counter() - t0
    print(f"render 64x64 x 8 on CPU: {dt * 1e3:.1f} ms")
    assert f.rgb.shape == (8, 64, 64, 3) and bool(np.all(np.asarray(f.valid)))


# ---------------------------------------------------------------------------------------------
# Tiled (culled) render == brute force, bit for bit
# ---------------------------------------------------------------------------------------------

CFG_T = CameraConfig(width=32, height=24, fov_deg=90.0, max_depth=10.0, mount="head")


def _euler_quat(yaw, pitch, roll) -> np.ndarray:
    return quat_ypr(yaw, pitch, roll).astype(np.float32)


@pytest.fixture(scope="module")
def generated():
    """3 generated houses (budget 128 + 32) and 24 camera poses each: free-floor head cameras
    (level, pitched, rolled), cameras 3 cm off wall faces, inside furniture footprints, high up."""
    from vln_jax.config import WorldConfig
    from vln_jax.world import robot
    from vln_jax.world.export import free_poses
    from vln_jax.world.scene import generate_house

    cfg = WorldConfig()
    rng = np.random.default_rng(7)
    scenes, pos, quat = [], [], []
    for seed in (3, 11, 42):
        h = generate_house(seed, cfg.scene, cfg.geodesic)
        s = h.to_arrays()
        fp = free_poses(h, cfg, 10, rng)
        ps, qs = [], []
        for k, (x, y, yaw) in enumerate(fp):
            tilt = (0.0, 0.0) if k < 3 else (rng.uniform(-60, 60), rng.uniform(-35, 35))
            q = _euler_quat(math.degrees(yaw), *tilt)
            p, q = camera.camera_pose(
                np.array([x, y, robot.STANDING_HEIGHT], np.float32), q, "head"
            )
            ps.append(np.asarray(p)), qs.append(np.asarray(q))
        walls = np.flatnonzero(np.asarray(s.box_mask) & (np.asarray(s.box_cat) == CAT_WALL))
        for w in rng.choice(walls, 7, replace=False):  # 3 cm off a face, looking along / into it
            c, hh = np.asarray(s.box_center[w]), np.asarray(s.box_half[w])
            ax = int(np.argmin(hh[:2]))
            p = c.copy()
            p[ax] += hh[ax] + 0.03
            p[2] = rng.uniform(0.1, 2.0)
            yaw = 180.0 if ax == 0 else -90.0
            ps.append(p.astype(np.float32))
            qs.append(
                _euler_quat(yaw + rng.choice([0.0, 85.0, -80.0, 30.0]), rng.uniform(-40, 40), 0.0)
            )
        objs = np.flatnonzero(np.asarray(s.obj_mask))
        for o in rng.choice(objs, 5, replace=len(objs) < 5):  # inside a furniture footprint
            p = np.asarray(s.obj_center[o]).copy()
            p[2] = rng.uniform(0.05, 0.6)
            ps.append(p.astype(np.float32))
            qs.append(
                _euler_quat(rng.uniform(-180, 180), rng.uniform(-30, 60), rng.uniform(-20, 20))
            )
        ps.append(
            np.array([*np.asarray(s.bounds[:2]) + 1.0, 2.0], np.float32)
        )  # high, looking down
        qs.append(_euler_quat(45.0, 80.0, 0.0))
        ps.append(np.array([*np.asarray(s.bounds[:2]) + 1.0, 0.4], np.float32))  # straight down
        qs.append(_euler_quat(0.0, 90.0, 0.0))
        scenes += [s] * len(ps)
        pos += ps
        quat += qs
    return sa.stack(scenes), np.stack(pos).astype(np.float32), np.stack(quat).astype(np.float32)


def _assert_frames_equal(a, b, what):
    for name in ("rgb", "depth", "semantic", "valid"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        bad = np.argwhere(
            ~((x == y) | (np.isnan(x) & np.isnan(y))) if x.dtype.kind == "f" else x != y
        )
        assert bad.size == 0, f"{what}: {name} differs at {bad[:5].tolist()} ({len(bad)} entries)"


def test_tiled_equals_bruteforce_generated(generated):
    scenes, pos, quat = generated
    ref = render.render_bruteforce_batch_jit(scenes, pos, quat, cfg=CFG_T)
    # all slots (never overflows): the culling and compaction alone must be exact
    full = render.Tiling(tile_h=4, tile_w=4, box_slots=128, cyl_slots=32)
    st = render.culling_stats_jit(scenes, pos, quat, cfg=CFG_T, tiling=full)
    assert not np.any(np.asarray(st.overflow))
    assert np.asarray(st.boxes).mean() < 20, "culling keeps too much"
    _assert_frames_equal(
        render.render_batch_jit(scenes, pos, quat, cfg=CFG_T, tiling=full),
        ref,
        "4x4 tiles, all slots",
    )
    # the default tiling (slots BOX_SLOTS / CYL_SLOTS, fallback when needed)
    _assert_frames_equal(
        render.render_batch_jit(scenes, pos, quat, cfg=CFG_T), ref, "default tiling"
    )
    # the rendered images are not trivial: every primitive class appears
    kinds = set(np.unique(np.asarray(ref.semantic)[..., 1]).tolist())
    assert {CAT_FLOOR, CAT_WALL, CAT_CEILING} <= kinds and len(kinds) >= 6, kinds


def test_tiled_overflow_fallback_is_exact(generated):
    scenes, pos, quat = generated
    tiny = render.Tiling(tile_h=12, tile_w=16, box_slots=1, cyl_slots=1)
    # cameras 0-2 in the house; 3 more outside the bounds, looking away (nothing to cull in)
    out_pos = np.array([[-30.0, -30.0, 1.0]] * 3, np.float32)
    out_q = np.stack([_euler_quat(-135.0, 0.0, 0.0)] * 3)
    over = np.asarray(render.culling_stats_jit(scenes, pos, quat, cfg=CFG_T, tiling=tiny).overflow)
    for n_in in (1, 2, 6):  # B = 4 -> K = 1: one overflowing camera redone alone; two -> all
        sel = np.flatnonzero(over)[:n_in]
        p = np.concatenate([pos[sel], out_pos])[: max(4, n_in)]
        q = np.concatenate([quat[sel], out_q])[: max(4, n_in)]
        take = sel[np.minimum(np.arange(len(p)), n_in - 1)]  # house of each camera
        sc = jax.tree.map(lambda x, t=take: np.asarray(x)[t], scenes)
        st = render.culling_stats_jit(sc, p, q, cfg=CFG_T, tiling=tiny)
        assert int(np.sum(np.asarray(st.overflow))) == n_in
        ref = render.render_bruteforce_batch_jit(sc, p, q, cfg=CFG_T)
        got = render.render_batch_jit(sc, p, q, cfg=CFG_T, tiling=tiny)
        _assert_frames_equal(got, ref, f"tiny slots, {n_in} overflowing of {len(p)}")
    # one camera (K = B = 1: its program has no fix-all branch): an overflowing camera is redone
    i = int(np.flatnonzero(over)[0])
    one = jax.tree.map(lambda x: np.asarray(x)[i], scenes)
    _assert_frames_equal(
        render.render_jit(one, pos[i], quat[i], cfg=CFG_T, tiling=tiny),
        render.render_bruteforce_jit(one, pos[i], quat[i], cfg=CFG_T),
        "tiny slots, one overflowing camera alone",
    )


def test_vmap_of_render_uses_batch_rule(generated):
    scenes, pos, quat = generated
    sl = slice(0, 6)
    sc = jax.tree.map(lambda x: np.asarray(x)[sl], scenes)
    ref = render.render_bruteforce_batch_jit(sc, pos[sl], quat[sl], cfg=CFG_T)
    f = sim_jit(jax.vmap(lambda s, p, q: render.render(s, p, q, CFG_T)))
    _assert_frames_equal(f(sc, pos[sl], quat[sl]), ref, "vmap(render)")
    # lax.map with batch_size (vmap inside a scan), and one house shared by the batch (in_axes None)
    g = sim_jit(
        lambda s, p, q: jax.lax.map(
            lambda a: render.render(a[0], a[1], a[2], CFG_T), (s, p, q), batch_size=3
        )
    )
    _assert_frames_equal(g(sc, pos[sl], quat[sl]), ref, "lax.map(render, batch_size=3)")
    one = jax.tree.map(lambda x: x[0], sc)
    h = sim_jit(jax.vmap(lambda p, q: render.render(one, p, q, CFG_T)))
    # 4 poses: the reference is the B = 4 brute-force program of test_tiled_overflow_fallback_is_exact
    ref1 = render.render_bruteforce_batch_jit(
        jax.tree.map(lambda x: np.broadcast_to(x, (4, *x.shape)), one), pos[:4], quat[:4], cfg=CFG_T
    )
    _assert_frames_equal(h(pos[:4], quat[:4]), ref1, "vmap(render) over poses, one house")


def test_tiling_validation_and_flops():
    with pytest.raises(ValueError, match="tile_h"):
        render.render_batch(
            None, np.zeros((1, 3)), np.zeros((1, 4)), CFG_T, render.Tiling(5, 16, 8, 2)
        )
    t = render.default_tiling(CameraConfig(width=224, height=224))
    assert (t.tile_h, t.tile_w) == (16, 16)
    assert render.default_tiling(CFG_T)[:2] == (12, 16)
    cfg = CameraConfig(width=64, height=64)
    # executed work: 16 tiles x 160 primitives of culling + 4096 rays x (32 boxes, 8 cylinders)
    want = 4096 * (28 * 32 + 45 * 8 + 450) + 16 * 160 * (53 + 4) + 160 * 20
    assert render.flops_per_frame_tiled(cfg, 128, 32) == want
    assert (
        render.flops_per_frame_tiled(cfg, 128, 32, 4.0, 0.5)
        < want
        < render.flops_per_frame(cfg, 128, 32)
    )
