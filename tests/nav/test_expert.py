"""The PD expert: the rule on hand-made poses, re-planning from off-path states, batching."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import ConfigError, GeodesicConfig
from vln_jax.nav.expert import (
    FORWARD,
    LEFT,
    RIGHT,
    STOP,
    ExpertConfig,
    expert_action,
    lookahead_point,
    path_pd_action,
    pd_action,
    resample_path,
)
from vln_jax.world import geodesic
from vln_jax.world.scene_arrays import from_primitives

CFG = ExpertConfig()
GEO = GeodesicConfig(grid_size=64, cell_size=0.1)


def yaw_q(yaw, pitch=0.0):
    # z-yaw then y-pitch, as w x y z
    cy, sy, cp, sp = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    return jnp.array([cy * cp, -sy * sp, cy * sp, sy * cp], jnp.float32)


@pytest.mark.parametrize(
    "target, yaw, want",
    [
        ((2.0, 0.0), 0.0, FORWARD),  # straight ahead: yaw 0, rate 0
        ((2.0, 0.5), 0.0, FORWARD),  # atan2(0.5, 2) = 0.245 rad -> rate 0.039 <= 0.05
        ((2.0, 1.0), 0.0, LEFT),  # atan2(1, 2) = 0.464 -> rate 0.074 > 0.05
        ((2.0, -1.0), 0.0, RIGHT),
        ((0.0, 2.0), math.pi / 2, FORWARD),  # facing +y, target on +y
        ((-2.0, 0.0), math.pi / 2, LEFT),  # facing +y, target on -x: 90 deg to the left
        ((0.0, -2.0), 0.0, RIGHT),  # behind-right
    ],
)
def test_pd_rule(target, yaw, want):
    a = pd_action(jnp.array(target, jnp.float32), jnp.array([0.0, 0.0, 0.3]), yaw_q(yaw), CFG)
    assert int(a) == want


def test_pd_uses_the_full_rotation_a_pitched_trunk_still_sees_ahead():
    a = pd_action(jnp.array([2.0, 0.0]), jnp.array([0.0, 0.0, 0.3]), yaw_q(0.0, pitch=0.3), CFG)
    assert int(a) == FORWARD


def _corridor():
    # an L-shaped free space: walls make the robot go +x then turn to +y
    wall = lambda c, h: dict(center=c, half=h, rgb=(1, 1, 1), pattern=0, obj=-1, cat=2, region=-1)
    # a block over x in [-1.5, 1.5], y in [0.5, 2.5]; with 0.3 m clearance the free space runs
    # below it (y < 0.2) and up its right side (x > 1.8) to the goal at (2.5, 2.5)
    boxes = [wall((0.0, 1.5, 1.0), (1.5, 1.0, 1.0))]
    room = dict(rect=(-3, -3, 3, 3), type=0, floor_rgb=(0, 0, 0), floor_pattern=0, wall_rgb=(0, 0, 0), wall_pattern=0)
    scene = from_primitives(boxes=boxes, cylinders=[], rooms=[room], objects=[], bounds=(-3, -3, 3, 3),
                            ceiling_height=2.5, max_boxes=4, max_cylinders=2, max_objects=2)
    grid = geodesic.occupancy_grid(scene, GEO)
    goal = geodesic.goal_mask_point(grid, jnp.array([2.5, 2.5]), GEO)
    return grid, geodesic.distance_field(grid, goal, GEO)


def test_expert_replans_from_off_path_states_and_stops():
    grid, field = _corridor()
    pos = jnp.array([-2.0, 0.0, 0.3])
    # facing +x along the corridor below the block: forward
    assert int(expert_action(field, grid, pos, yaw_q(0.0), CFG, GEO, with_stop=False)) == FORWARD
    # facing -x (pushed off course): the re-planned route is behind it, so it turns
    assert int(expert_action(field, grid, pos, yaw_q(math.pi), CFG, GEO, with_stop=False)) in (LEFT, RIGHT)
    # past the block's corner, facing +x: the route turns to +y -> left
    corner = jnp.array([2.3, 0.0, 0.3])
    assert int(expert_action(field, grid, corner, yaw_q(0.0), CFG, GEO, with_stop=False)) == LEFT
    near = jnp.array([2.5, 2.0, 0.3])
    assert int(expert_action(field, grid, near, yaw_q(math.pi / 2), CFG, GEO, with_stop=True)) == STOP
    assert int(expert_action(field, grid, near, yaw_q(math.pi / 2), CFG, GEO, with_stop=False)) == FORWARD


def test_expert_steers_out_of_a_clearance_margin():
    """Brushing the block's underside (y = 0.35: inside its 0.3 m margin, cell not free) while
    facing +x: 1 m ahead along the path is (1.0, 0.15), 11 deg to the right (rate 0.031 <= 0.05:
    forward, along the block); the recovery point 0.3 m along is ~34 deg right: turn right."""
    grid, field = _corridor()
    pos = jnp.array([0.0, 0.35, 0.3])
    assert not np.isfinite(float(geodesic.geodesic_distance(field, grid.origin, pos[:2], GEO)))
    out = lookahead_point(field, grid, pos[:2], CFG, GEO)
    assert float(out[1]) < 0.2 and 0.15 < float(jnp.linalg.norm(out - pos[:2])) < 0.5, out
    assert int(expert_action(field, grid, pos, yaw_q(0.0), CFG, GEO, with_stop=False)) == RIGHT
    plain = ExpertConfig(recover_lookahead=0.0)
    assert int(expert_action(field, grid, pos, yaw_q(0.0), plain, GEO, with_stop=False)) == FORWARD
    free_pos = jnp.array([0.0, 0.0, 0.3])  # on a free cell nothing changes
    np.testing.assert_array_equal(lookahead_point(field, grid, free_pos[:2], CFG, GEO),
                                  lookahead_point(field, grid, free_pos[:2], plain, GEO))


def test_expert_batched_equals_single():
    grid, field = _corridor()
    rng = np.random.default_rng(0)
    pos = jnp.asarray(np.c_[rng.uniform(-2.5, 2.5, (6, 2)), np.full(6, 0.3)], jnp.float32)
    quats = jnp.stack([yaw_q(y) for y in rng.uniform(-3, 3, 6)])
    batched = jax.jit(jax.vmap(lambda p, q: expert_action(field, grid, p, q, CFG, GEO, True)))(pos, quats)
    single = [int(expert_action(field, grid, p, q, CFG, GEO, True)) for p, q in zip(pos, quats)]
    assert list(np.asarray(batched)) == single


def test_path_rule_and_resampling():
    wp = jnp.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [2, 2]], jnp.float32)
    valid = jnp.array([1, 1, 1, 1, 1, 0], bool)
    # at (1, 0) facing +x: nearest point 1, look-ahead 2 -> (2, 1): atan2(1, 1) = 45 deg -> left
    assert int(path_pd_action(wp, valid, jnp.array([1.0, 0.0, 0.3]), yaw_q(0.0), CFG)) == LEFT
    pts = resample_path(np.asarray(wp), np.asarray(valid), 0.5)
    assert np.allclose(pts[0], [0, 0]) and np.allclose(pts[-1], [2, 2]) and len(pts) == 9
    with pytest.raises(ConfigError, match="expert.lookahead"):
        ExpertConfig(lookahead=0)
