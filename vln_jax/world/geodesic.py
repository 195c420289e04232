"""Occupancy grid of a house and geodesic (shortest walkable path) distances on it.

Grid convention: ``free[i, j]`` is the cell with x index ``i`` and y index ``j``; its centre is
``origin + (i + 0.5, j + 0.5) * cell_size``. The grid is centred on the house bounds and has a
fixed size (``GeodesicConfig.grid_size``), so every house gives the same shapes.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vln_jax.config import GeodesicConfig
from vln_jax.world.scene_arrays import SceneArrays


class Grid(NamedTuple):
    free: jax.Array  # [G, G] bool, True where the robot's centre may stand
    origin: jax.Array  # [2] float32 world xy of the lower-left corner of cell (0, 0)


def cell_centers(origin: jax.Array, cfg: GeodesicConfig) -> jax.Array:
    """[G, G, 2] world xy of every cell centre."""
    idx = (jnp.arange(cfg.grid_size, dtype=jnp.float32) + 0.5) * cfg.cell_size
    gx, gy = jnp.meshgrid(origin[0] + idx, origin[1] + idx, indexing="ij")
    return jnp.stack([gx, gy], axis=-1)


def grid_origin(scene: SceneArrays, cfg: GeodesicConfig) -> jax.Array:
    """[2] origin such that the grid is centred on the house bounds."""
    centre = 0.5 * (scene.bounds[:2] + scene.bounds[2:])
    return centre - 0.5 * cfg.grid_size * cfg.cell_size


def occupancy_grid(scene: SceneArrays, cfg: GeodesicConfig) -> Grid:
    """Free cells: inside the house bounds and at least ``clearance`` (xy) from every obstacle.

    An obstacle is any real box or cylinder whose bottom is below ``robot_height`` and whose
    top is above 2 cm (so a table top at 0.75 m is passable, its legs are not).
    """
    origin = grid_origin(scene, cfg)
    xy = cell_centers(origin, cfg)  # [G, G, 2]
    c2 = cfg.clearance * cfg.clearance

    def blocks(lo: jax.Array, hi: jax.Array, mask: jax.Array) -> jax.Array:
        return mask & (lo < cfg.robot_height) & (hi > 0.02)

    def box_step(blocked: jax.Array, box: tuple) -> tuple[jax.Array, None]:
        center, half, ok = box
        d = jnp.maximum(jnp.abs(xy - center[:2]) - half[:2], 0.0)  # [G, G, 2]
        hit = jnp.sum(d * d, axis=-1) < c2
        ok = blocks(center[2] - half[2], center[2] + half[2], ok)
        return blocked | (hit & ok), None

    def cyl_step(blocked: jax.Array, cyl: tuple) -> tuple[jax.Array, None]:
        center, radius, half_h, ok = cyl
        r = jnp.maximum(jnp.linalg.norm(xy - center[:2], axis=-1) - radius, 0.0)
        hit = r * r < c2
        ok = blocks(center[2] - half_h, center[2] + half_h, ok)
        return blocked | (hit & ok), None

    x0, y0, x1, y1 = scene.bounds
    inside = (xy[..., 0] > x0) & (xy[..., 0] < x1) & (xy[..., 1] > y0) & (xy[..., 1] < y1)
    blocked = ~inside
    blocked, _ = jax.lax.scan(box_step, blocked, (scene.box_center, scene.box_half, scene.box_mask))
    blocked, _ = jax.lax.scan(
        cyl_step, blocked, (scene.cyl_center, scene.cyl_radius, scene.cyl_half_height, scene.cyl_mask)
    )
    return Grid(free=~blocked, origin=origin)
