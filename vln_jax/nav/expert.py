"""The source work's PD expert along the geodesic path, acting from any state (jittable).

Per decision: the robot's path to the goal is re-planned from its current position by steepest
descent on the goal's geodesic distance field (so the expert works off its reference path, as
DAgger needs); the nearest path point is the robot's own cell and the look-ahead point lies
``lookahead`` waypoints further on, waypoints being ``spacing`` metres apart along the path
(the source work's reference paths had sparse points; on a 0.1 m grid a look-ahead of 2 cells
would be 0.2 m, so the path is read at ``spacing``). The look-ahead point is moved into the body
frame with the trunk's full rotation matrix, yaw = atan2(y, x), rate = (0.5 / pi) * yaw, and
|rate| <= 0.05 -> move forward, rate > 0.05 -> turn left, rate < -0.05 -> turn right.
In long-horizon mode the expert says stop once the geodesic distance is below ``stop_distance``.

One addition to the source work's rule: a robot inside an obstacle's clearance margin (its cell
is not free: it brushed a wall, a door frame or furniture) aims ``recover_lookahead`` metres
along the path from the nearest free cell instead of the full look-ahead, which steers it back
into free space instead of along the obstacle (``recover_lookahead = 0`` turns this off).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from vln_jax.config import GeodesicConfig, _check_float, _check_int
from vln_jax.world import geodesic
from vln_jax.world.camera import quat_to_mat

# Action ids (long-horizon mode adds stop; the 3-action mode uses ids 1..3 only).
STOP, FORWARD, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("stop", "move forward", "turn left", "turn right")
# Velocity commands (vx m/s, vy m/s, yaw rate rad/s) of the source work.
COMMANDS = ((0.0, 0.0, 0.0), (0.6, 0.0, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, -0.5))


@dataclass(frozen=True)
class ExpertConfig:
    SECTION = "expert"
    lookahead: int = 2  # waypoints ahead of the nearest path point
    spacing: float = 0.5  # metres between the path waypoints the expert reads
    gain: float = 0.5 / 3.141592653589793  # rate = gain * yaw
    threshold: float = 0.05  # |rate| <= threshold -> forward
    stop_distance: float = 1.0  # metres (geodesic): stop in long-horizon mode
    # a robot whose cell is inside an obstacle's clearance margin (not free; it brushed a wall or
    # a door frame) steers to a point this many metres along the path from the nearest free
    # cell, i.e. out of the margin, before the look-ahead takes over again (0: always look ahead)
    recover_lookahead: float = 0.3

    def __post_init__(self) -> None:
        _check_int(self, "lookahead", 1, 100)
        _check_float(self, "spacing", 0.05, 5.0)
        _check_float(self, "gain", 0.0, 100.0, lo_open=True)
        _check_float(self, "threshold", 0.0, 10.0)
        _check_float(self, "stop_distance", 0.0, 10.0)
        _check_float(self, "recover_lookahead", 0.0, 5.0)


def _cells(metres: float, geo: GeodesicConfig) -> int:
    """Path points covering ``metres`` of path from the start cell (at least 2)."""
    return max(2, int(round(metres / geo.cell_size)) + 1)


def lookahead_point(field: jax.Array, grid: geodesic.Grid, xy: jax.Array, cfg: ExpertConfig,
                    geo: GeodesicConfig) -> jax.Array:
    """[2] world xy ``lookahead * spacing`` metres along the re-planned path from ``xy`` [2] (the
    goal cell itself when it is nearer); from inside a clearance margin (``xy``'s cell not free),
    ``recover_lookahead`` metres. Both points come from one planned path (steepest descent from
    the same start, so the shorter is a prefix of the longer)."""
    ahead = _cells(cfg.lookahead * cfg.spacing, geo)
    recover = _cells(cfg.recover_lookahead, geo) if cfg.recover_lookahead > 0.0 else ahead
    path = geodesic.shortest_path(field, grid, xy, dataclasses.replace(geo, max_path_len=max(ahead, recover)))
    last = jnp.maximum(jnp.sum(path.valid) - 1, 0)  # the goal cell when the path reaches it
    if recover == ahead:
        return path.waypoints[jnp.minimum(ahead - 1, last)]
    inside = ~jnp.isfinite(geodesic.geodesic_distance(field, grid.origin, xy, geo))
    return path.waypoints[jnp.minimum(jnp.where(inside, recover, ahead) - 1, last)]


def pd_action(target_xy: jax.Array, trunk_pos: jax.Array, trunk_quat: jax.Array, cfg: ExpertConfig) -> jax.Array:
    """The PD rule: int32 FORWARD / LEFT / RIGHT towards ``target_xy`` [2] from the trunk pose
    (pos [3] world, quat [4] wxyz)."""
    rot = quat_to_mat(trunk_quat)  # [3, 3] body -> world
    delta = jnp.concatenate([target_xy - trunk_pos[:2], jnp.zeros(1)])  # [3] world (level target)
    local = rot.T @ delta  # [3] body frame
    yaw = jnp.arctan2(local[1], local[0])
    rate = cfg.gain * yaw
    return jnp.where(rate > cfg.threshold, LEFT, jnp.where(rate < -cfg.threshold, RIGHT, FORWARD)).astype(jnp.int32)


def expert_action(field: jax.Array, grid: geodesic.Grid, trunk_pos: jax.Array, trunk_quat: jax.Array,
                  cfg: ExpertConfig, geo: GeodesicConfig, with_stop: bool) -> jax.Array:
    """int32 action of the expert for one robot. field [G, G]: geodesic distance to the goal set;
    with_stop (static): long-horizon mode (stop within ``stop_distance``)."""
    target = lookahead_point(field, grid, trunk_pos[:2], cfg, geo)
    act = pd_action(target, trunk_pos, trunk_quat, cfg)
    if with_stop:
        d = geodesic.robot_distance(field, grid.origin, trunk_pos[:2], geo)
        act = jnp.where(d < cfg.stop_distance, STOP, act)
    return act


def path_pd_action(waypoints: jax.Array, valid: jax.Array, trunk_pos: jax.Array, trunk_quat: jax.Array,
                   cfg: ExpertConfig) -> jax.Array:
    """The source work's rule on a fixed reference path: waypoints [L, 2], valid [L]; nearest
    valid point, then ``lookahead`` points further (clipped to the last valid point)."""
    d2 = jnp.where(valid, jnp.sum((waypoints - trunk_pos[:2]) ** 2, axis=-1), jnp.inf)  # [L]
    last = jnp.maximum(jnp.sum(valid) - 1, 0)
    i = jnp.minimum(jnp.argmin(d2) + cfg.lookahead, last)
    return pd_action(waypoints[i], trunk_pos, trunk_quat, cfg)


def resample_path(waypoints, valid, spacing: float):  # noqa: ANN001, ANN201
    """Host-side: the valid part of a path re-sampled every ``spacing`` metres (numpy [K, 2])."""
    import numpy as np

    pts = np.asarray(waypoints)[np.asarray(valid)]
    if len(pts) < 2:
        return pts
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return pts[:1]
    q = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], axis=1)

