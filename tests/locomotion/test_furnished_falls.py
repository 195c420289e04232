"""Furnished-house start poses leave the Go2 clear of the house at every yaw.

The locomotion env drew its house starts from plain free cells (0.3 m from obstacles) with a
random yaw, while the Go2's rear knees reach 0.41 m from the trunk centre: 6% of the starts put
a knee or the head into a wall or a bed, the first control step threw the robot at 1-2 m/s and
several rad/s, and most of the furnished falls of the locomotion benchmark (1% in every moving
row) were such robots going over within 2.5 s of the reset. ``make_houses`` now keeps
``start_clearance`` metres of free floor around every start. Host-side only (C MuJoCo
kinematics, no MJX compile).
"""

import dataclasses

import mujoco
import numpy as np
import pytest

from vln_jax.config import GeodesicConfig, WorldConfig
from vln_jax.locomotion import env as E
from vln_jax.locomotion.config import LocomotionConfig, preset
from vln_jax.world import physics, robot

MARGIN = 0.03  # metres every robot collision sphere keeps from every house box at a start
N_YAW = 16  # yaws checked per start (a turn in place sweeps the whole circle)


def _home_spheres(cfg: LocomotionConfig) -> tuple[np.ndarray, np.ndarray]:
    """(centres [G, 3] relative to the trunk's xy, radii [G]) of the robot's collision spheres
    in the home pose."""
    m = physics.make_world(cfg.physics).mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = robot.HOME_QPOS
    mujoco.mj_kinematics(m, d)
    ids = [m.geom(n).id for n in robot.BODY_GEOMS + robot.FOOT_GEOMS]
    p = d.geom_xpos[ids].copy()
    p[:, :2] -= robot.HOME_QPOS[:2]
    return p, m.geom_size[ids, 0].copy()


def _clearance(starts, boxes, local, radius, yaws) -> np.ndarray:
    """[P] the smallest signed distance (metres) from any robot sphere, at any of ``yaws`` in
    addition to its start yaw, to any masked-in box of one house."""
    c, h = np.asarray(boxes.center)[boxes.mask], np.asarray(boxes.half)[boxes.mask]  # [NB, 3]
    out = np.full(len(starts), np.inf)
    for i, (x, y, yaw0) in enumerate(starts):
        for yaw in np.concatenate([[yaw0], yaws]):
            co, si = np.cos(yaw), np.sin(yaw)
            p = np.stack(
                [
                    x + co * local[:, 0] - si * local[:, 1],
                    y + si * local[:, 0] + co * local[:, 1],
                    local[:, 2],
                ],
                -1,
            )  # [G, 3]
            q = np.abs(p[:, None] - c[None]) - h[None]  # [G, NB, 3]
            sd = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)
            out[i] = min(out[i], float((sd - radius[:, None]).min()))
    return out


@pytest.fixture(scope="module")
def paper_houses():
    # two paper-preset houses (the benchmark's and the training env's sizes); with plain
    # free-cell starts these two had 31 of 512 starts with the robot inside a wall or a bed
    cfg = dataclasses.replace(preset("paper").env, num_houses=2, starts_per_house=256)
    return cfg, E.make_houses(cfg)


def test_house_starts_clear_the_robot_at_every_yaw(paper_houses):
    cfg, houses = paper_houses
    local, radius = _home_spheres(cfg)
    yaws = np.linspace(-np.pi, np.pi, N_YAW, endpoint=False)
    for h in range(cfg.num_houses):
        boxes = physics.CollisionBoxes(
            houses.boxes.center[h], houses.boxes.half[h], houses.boxes.mask[h]
        )
        clear = _clearance(houses.starts[h], boxes, local, radius, yaws)
        bad = np.flatnonzero(clear < MARGIN)
        assert bad.size == 0, (
            f"house {h}: {bad.size} of {len(clear)} starts put the robot within {MARGIN} m of "
            f"a box (worst {clear.min():.3f} m at start {houses.starts[h][clear.argmin()]})"
        )
    reach = float(np.max(np.hypot(local[:, 0], local[:, 1]) + radius))
    assert 0.40 < reach < cfg.start_clearance, reach  # the rear knees, 0.41 m


def test_start_clearance_to_grid_cells():
    geo = GeodesicConfig()  # clearance 0.3 m, 0.1 m cells
    cells = lambda c: E.start_open_cells(LocomotionConfig(start_clearance=c), geo)  # noqa: E731
    assert cells(0.5) == 2  # the default: 0.3 m + 2 cells
    assert cells(0.3) == 0 and cells(0.0) == 0  # plain free cells (the old starts)
    assert cells(0.41) == 2  # rounded up: never less clearance than asked for


def test_free_poses_without_open_floor_raises():
    from vln_jax.world.export import free_poses
    from vln_jax.world.scene import generate_house

    cfg = preset("smoke").env
    wcfg = WorldConfig(scene=cfg.scene, physics=cfg.physics)
    house = generate_house(cfg.house_seed, wcfg.scene, wcfg.geodesic)
    rng = np.random.default_rng(0)
    assert free_poses(house, wcfg, 4, rng, open_cells=2).shape == (4, 3)
    with pytest.raises(ValueError, match="no reachable cell"):
        free_poses(house, wcfg, 4, rng, open_cells=100)
