"""Occupancy grid, distance fields and paths (``vln_jax.world.geodesic``).

Distance fields are checked against ``scipy.sparse.csgraph.dijkstra`` on the same 8-connected
graph, built here independently with numpy from ``grid.free``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from vln_jax.config import GeodesicConfig
from vln_jax.world import geodesic as geo
from vln_jax.world import scene_arrays

CFG = GeodesicConfig(grid_size=64, cell_size=0.1)  # 6.4 m square
G = CFG.grid_size


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def _box(center, half, obj=-1):
    return dict(center=center, half=half, rgb=(0.5, 0.5, 0.5), pattern=0, obj=obj, cat=0, region=-1)


def _scene():
    """A 6 m x 4 m house (bounds (0, 0, 6, 4)), no outer wall boxes, with:

    - a floor slab (top at z = 0, must not block),
    - an inner wall at x = 3 (half thickness 0.06) with a door gap y in [1.5, 2.5] and a lintel
      above it (bottom at 2.1 m > robot_height, passable),
    - a table: top centred (1.5, 2.0) at z 0.72..0.76 (passable), four legs 0.06 m square at
      (0.95 / 2.05, 1.65 / 2.35), z 0..0.72 (blocking),
    - a plant pot: cylinder at (4.5, 1.0), radius 0.2, z 0..0.4 (blocking).
    """
    boxes = [
        _box((3.0, 2.0, -0.05), (3.0, 2.0, 0.05)),  # floor slab
        _box((3.0, 0.75, 1.25), (0.06, 0.75, 1.25)),  # wall below the door
        _box((3.0, 3.25, 1.25), (0.06, 0.75, 1.25)),  # wall above the door
        _box((3.0, 2.0, 2.3), (0.06, 0.5, 0.2)),  # lintel
        _box((1.5, 2.0, 0.74), (0.6, 0.4, 0.02), obj=0),  # table top
    ]
    for lx in (0.95, 2.05):
        for ly in (1.65, 2.35):
            boxes.append(_box((lx, ly, 0.36), (0.03, 0.03, 0.36), obj=0))
    cyl = dict(
        center=(4.5, 1.0, 0.2),
        radius=0.2,
        half_height=0.2,
        rgb=(0.2, 0.6, 0.2),
        obj=1,
        cat=0,
        region=0,
    )
    objects = [
        dict(center=(1.5, 2.0, 0.38), half=(0.6, 0.4, 0.38), cat=0, room=0, portable=False),
        dict(center=(4.5, 1.0, 0.2), half=(0.2, 0.2, 0.2), cat=0, room=0, portable=False),
    ]
    return scene_arrays.from_primitives(
        boxes=boxes,
        cylinders=[cyl],
        rooms=[],
        objects=objects,
        bounds=(0.0, 0.0, 6.0, 4.0),
        ceiling_height=2.5,
        max_boxes=16,
        max_cylinders=4,
        max_objects=4,
    )


def _edges_numpy(free: np.ndarray, cell: float):
    """Independent 8-connected graph: (rows, cols, weights) of allowed moves, no corner cutting."""
    g0, g1 = free.shape
    rows, cols, ws = [], [], []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            for i in range(g0):
                ni = i + di
                if not 0 <= ni < g0:
                    continue
                for j in range(g1):
                    nj = j + dj
                    if not 0 <= nj < g1 or not (free[i, j] and free[ni, nj]):
                        continue
                    if di != 0 and dj != 0 and not (free[ni, j] and free[i, nj]):
                        continue  # corner cutting
                    rows.append(i * g1 + j)
                    cols.append(ni * g1 + nj)
                    ws.append(cell * (math.sqrt(2.0) if di and dj else 1.0))
    return np.array(rows), np.array(cols), np.array(ws)


def _dijkstra_field(free: np.ndarray, goal: np.ndarray, cell: float) -> np.ndarray:
    r, c, w = _edges_numpy(free, cell)
    n = free.size
    graph = coo_matrix((w, (r, c)), shape=(n, n)).tocsr()
    src = np.flatnonzero((goal & free).ravel())
    if src.size == 0:
        return np.full(free.shape, np.inf)
    d = dijkstra(graph, directed=True, indices=src, min_only=True)
    d = d.reshape(free.shape)
    d[~free] = np.inf
    return d


def _random_case(seed: int, density: float):
    """Random obstacle grid with a sealed-off pocket (unreachable) and a random goal set."""
    rng = np.random.default_rng(seed)
    free = rng.random((G, G)) > density
    # A sealed room: walls at rows/cols 40 and 55 around a free interior -> unreachable region.
    free[40:56, 40:56] = False
    free[41:55, 41:55] = True
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    goal = np.zeros((G, G), bool)
    for _ in range(rng.integers(1, 5)):
        i, j = rng.integers(1, 40, 2)
        goal[i, j] = True  # may land on a blocked cell: ignored by both
    goal[int(np.argwhere(free[:40, :40])[0][0]), int(np.argwhere(free[:40, :40])[0][1])] = True
    return free, goal


def _grid(free: np.ndarray) -> geo.Grid:
    return geo.Grid(free=jnp.asarray(free), origin=jnp.asarray([-1.0, -2.0], jnp.float32))


# ---------------------------------------------------------------------------------------------
# Occupancy
# ---------------------------------------------------------------------------------------------


def test_occupancy_grid_hand_built_scene():
    grid = geo.occupancy_grid(_scene(), CFG)
    free = np.asarray(grid.free)
    # Grid centred on the bounds centre (3, 2): origin = (3, 2) - 3.2 = (-0.2, -1.2), so cell
    # (i, j) has its centre at x = 0.1 i - 0.15, y = 0.1 j - 1.15.
    np.testing.assert_allclose(np.asarray(grid.origin), [-0.2, -1.2], atol=1e-6)

    def cell(x, y):
        ij = np.asarray(geo.world_to_cell(jnp.asarray([x, y]), grid.origin, CFG))
        return free[ij[0], ij[1]]

    # Outside the bounds: x = -0.05 (i = 1), y = 4.05 (j = 52) -> blocked; grid corners blocked.
    assert not cell(-0.05, 1.05) and not cell(1.05, 4.05) and not cell(6.05, 2.05)
    assert not free[0, 0] and not free[-1, -1]
    # Just inside the bounds and far from everything (no outer wall boxes here): free.
    assert cell(0.05, 0.55) and cell(5.95, 3.95)
    # The floor slab (top at z = 0) blocks nothing: open floor far from obstacles is free.
    assert cell(0.45, 0.45) and cell(5.05, 3.05)
    # Wall at x = 3 (half thickness 0.06, clearance 0.3): blocked iff |x - 3| < 0.36 away from
    # the door. Column x = 2.65 (|dx| = 0.35) blocked, x = 2.55 (0.45) free, at y = 0.55.
    assert not cell(2.65, 0.55) and not cell(3.35, 0.55) and not cell(3.05, 0.55)
    assert cell(2.55, 0.55) and cell(3.45, 0.55)
    # Door gap y in [1.5, 2.5]: on the wall line x = 3.05, a cell is free iff its y is >= 0.3
    # from both wall ends: y in {1.85, 1.95, 2.05, 2.15} free; 1.75 and 2.25 (0.25 away) blocked.
    # The lintel (bottom 2.1 m > robot_height 0.5) does not block.
    door = [cell(3.05, y) for y in (1.65, 1.75, 1.85, 1.95, 2.05, 2.15, 2.25, 2.35)]
    assert door == [False, False, True, True, True, True, False, False], door
    # Table: top (bottom 0.72 m > 0.5) passable; under its middle (1.55, 2.05) the nearest leg
    # is 0.5 m away in x -> free. At a leg (0.95, 1.65) and 0.25 m from it -> blocked.
    assert cell(1.55, 2.05) and cell(1.45, 1.95)
    assert not cell(0.95, 1.65) and not cell(1.25, 1.65) and not cell(2.05, 2.35)
    # Leg half 0.03 + clearance 0.3: a cell 0.45 m from the leg centre in x (1.45 - 0.95 - 0.03
    # = 0.47 > 0.3 from its footprint) is free even at the leg's y.
    assert cell(1.45, 1.65)
    # Plant pot at (4.5, 1.0), r 0.2: blocked within 0.5 m of its centre.
    # (4.85, 1.05): 0.354 -> blocked; (5.05, 1.05): 0.552 -> free; (4.55, 0.55): 0.453 -> blocked.
    assert not cell(4.85, 1.05) and cell(5.05, 1.05) and not cell(4.55, 0.55) and cell(4.55, 0.45)


def test_occupancy_zero_clearance_blocks_footprints():
    # With clearance 0 a cell is blocked iff its centre lies in an obstacle's footprint
    # (before the fix, ``d^2 < 0`` never held and nothing blocked at all).
    cfg = GeodesicConfig(grid_size=64, cell_size=0.1, clearance=0.0)
    grid = geo.occupancy_grid(_scene(), cfg)
    free = np.asarray(grid.free)

    def cell(x, y):
        ij = np.asarray(geo.world_to_cell(jnp.asarray([x, y]), grid.origin, cfg))
        return free[ij[0], ij[1]]

    # Wall x in [2.94, 3.06]: centres 2.95 and 3.05 inside -> blocked; 2.85 / 3.15 free.
    assert not cell(2.95, 0.55) and not cell(3.05, 0.55) and cell(2.85, 0.55) and cell(3.15, 0.55)
    # Door y in [1.5, 2.5] on x = 3.05: 1.45 and 2.55 inside the wall, 1.55..2.45 free.
    assert not cell(3.05, 1.45) and cell(3.05, 1.55) and cell(3.05, 2.45) and not cell(3.05, 2.55)
    # Leg footprint [0.92, 0.98] x [1.62, 1.68]: centre (0.95, 1.65) blocked, (1.05, 1.65) free.
    assert not cell(0.95, 1.65) and cell(1.05, 1.65)
    # Pot r = 0.2 at (4.5, 1.0): (4.65, 1.05) at 0.158 blocked, (4.75, 1.05) at 0.255 free.
    assert not cell(4.65, 1.05) and cell(4.75, 1.05)


def test_occupancy_padded_primitives_do_not_block():
    empty = scene_arrays.from_primitives(
        boxes=[], cylinders=[], rooms=[], objects=[], bounds=(0.0, 0.0, 6.0, 4.0),
        ceiling_height=2.5, max_boxes=4, max_cylinders=2, max_objects=2,
    )  # fmt: skip
    free = np.asarray(geo.occupancy_grid(empty, CFG).free)
    # Inside the bounds: x in (0, 6) -> i = 2..61 (60 cells), y in (0, 4) -> j = 12..51 (40).
    assert free.sum() == 60 * 40
    assert free[2:62, 12:52].all()


# ---------------------------------------------------------------------------------------------
# Cells, goal sets
# ---------------------------------------------------------------------------------------------


def test_world_cell_roundtrip_and_goal_masks():
    free = np.zeros((G, G), bool)
    free[10:20, 10:20] = True
    grid = _grid(free)
    ij = jnp.asarray([[3, 4], [10, 63], [0, 0]], jnp.int32)
    xy = geo.cell_to_world(ij, grid.origin, CFG)
    np.testing.assert_array_equal(
        np.asarray(geo.world_to_cell(xy, grid.origin, CFG)), np.asarray(ij)
    )
    # Cell (3, 4) centre = (-1, -2) + (3.5, 4.5) * 0.1.
    np.testing.assert_allclose(np.asarray(xy[0]), [-0.65, -1.55], atol=1e-6)
    # A point in a free cell -> that cell; in a blocked cell -> nearest free cell.
    m = np.asarray(
        geo.goal_mask_point(grid, geo.cell_to_world(jnp.asarray([12, 15]), grid.origin, CFG), CFG)
    )
    assert m.sum() == 1 and m[12, 15]
    m = np.asarray(
        geo.goal_mask_point(grid, geo.cell_to_world(jnp.asarray([5, 15]), grid.origin, CFG), CFG)
    )
    assert m.sum() == 1 and m[10, 15]
    # Object footprint [14, 16) x [14, 16) in cell units (cells 14 and 15 on each axis),
    # radius 0.2 m = 2 cells. Cell i has its centre at i + 0.5, so along one axis the distance
    # to the footprint is 0 for 14..15, 0.5 cells for 13/16, 1.5 for 12/17, 2.5 for 11/18:
    # indices 12..17 qualify. Corner cells (12 or 17 on both axes) are sqrt(2) * 0.15 = 0.212 m
    # away -> excluded; (12, 13) is sqrt(0.15^2 + 0.05^2) = 0.158 m -> included.
    c = geo.cell_to_world(jnp.asarray([14, 14]), grid.origin, CFG) + 0.05  # corner between 14, 15
    mask = np.asarray(
        geo.goal_mask_object(
            grid, jnp.asarray([c[0], c[1], 0.3]), jnp.asarray([0.1, 0.1, 0.3]), 0.2, CFG
        )
    )
    want = np.zeros((G, G), bool)
    want[12:18, 12:18] = True
    for i in (12, 17):
        for j in (12, 17):
            want[i, j] = False
    assert (mask == want).all(), np.argwhere(mask)
    # Points outside the grid give an infinite distance, not the edge cell's value.
    field = jnp.zeros((G, G))
    assert np.isinf(float(geo.geodesic_distance(field, grid.origin, jnp.asarray([-5.0, 0.0]), CFG)))
    assert float(geo.geodesic_distance(field, grid.origin, jnp.asarray([0.0, 0.0]), CFG)) == 0.0


# ---------------------------------------------------------------------------------------------
# Distance field parity with Dijkstra
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", geo.METHODS)
@pytest.mark.parametrize("seed,density", [(0, 0.2), (1, 0.35), (2, 0.1), (3, 0.0)])
def test_distance_field_matches_dijkstra(method, seed, density):
    free, goal = _random_case(seed, density)
    got = np.asarray(geo.distance_field(_grid(free), jnp.asarray(goal), CFG, method=method))
    want = _dijkstra_field(free, goal, CFG.cell_size)
    assert got.dtype == np.float32
    fin = np.isfinite(want)
    np.testing.assert_array_equal(np.isfinite(got), fin, err_msg=f"{method}: reachable sets differ")
    assert (~fin[41:55, 41:55]).all(), "sealed pocket must be unreachable"
    assert fin.sum() > 100, "test grid too blocked to be meaningful"
    np.testing.assert_allclose(
        got[fin], want[fin], rtol=1e-4, atol=1e-6, err_msg=f"{method} vs dijkstra"
    )


def test_distance_field_no_goal_and_house_scene():
    free, _ = _random_case(0, 0.2)
    assert np.isinf(np.asarray(geo.distance_field(_grid(free), jnp.zeros((G, G), bool), CFG))).all()
    # The hand-built house, goal behind the door: parity with Dijkstra too.
    grid = geo.occupancy_grid(_scene(), CFG)
    goal = geo.goal_mask_point(grid, jnp.asarray([5.0, 3.0]), CFG)
    got = np.asarray(geo.distance_field(grid, goal, CFG))
    want = _dijkstra_field(np.asarray(grid.free), np.asarray(goal), CFG.cell_size)
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert np.isfinite(float(geo.geodesic_distance(got, grid.origin, jnp.asarray([0.5, 0.5]), CFG)))


def test_distance_field_rejects_bad_method():
    with pytest.raises(ValueError, match="method"):
        geo.distance_field(_grid(np.ones((G, G), bool)), jnp.ones((G, G), bool), CFG, method="bfs")


# ---------------------------------------------------------------------------------------------
# Paths
# ---------------------------------------------------------------------------------------------


def test_shortest_path_descends_to_goal():
    free, goal = _random_case(1, 0.25)
    grid = _grid(free)
    field = geo.distance_field(grid, jnp.asarray(goal), CFG)
    f = np.asarray(field)
    rng = np.random.default_rng(7)
    starts = np.argwhere(np.isfinite(f) & (f > 0))
    starts = starts[rng.choice(len(starts), 6, replace=False)]
    xy = geo.cell_to_world(jnp.asarray(starts), grid.origin, CFG)  # [6, 2]
    paths = jax.vmap(lambda s: geo.shortest_path(field, grid, s, CFG))(xy)
    for n, start in enumerate(starts):
        pts, valid, length = (np.asarray(x[n]) for x in paths)
        assert pts.shape == (CFG.max_path_len, 2) and valid.shape == (CFG.max_path_len,)
        k = int(valid.sum())
        assert valid[:k].all() and not valid[k:].any(), "valid must be a prefix"
        cells = np.asarray(geo.world_to_cell(jnp.asarray(pts), grid.origin, CFG))
        np.testing.assert_array_equal(cells[0], start)
        for a, b in zip(cells[: k - 1], cells[1:k]):
            d = b - a
            assert np.abs(d).max() == 1, f"path {n}: non-neighbour step {a}->{b}"
            assert free[tuple(a)] and free[tuple(b)], f"path {n}: blocked cell"
            if d[0] and d[1]:
                assert free[a[0] + d[0], a[1]] and free[a[0], a[1] + d[1]], (
                    f"path {n}: corner cut at {a}"
                )
        assert goal[tuple(cells[k - 1])], f"path {n} does not end in the goal set"
        np.testing.assert_array_equal(pts[k:], np.broadcast_to(pts[k - 1], pts[k:].shape))
        np.testing.assert_allclose(length, f[tuple(start)], rtol=1e-4, err_msg=f"path {n} length")


def test_shortest_path_edge_cases():
    free, goal = _random_case(2, 0.1)
    grid = _grid(free)
    field = geo.distance_field(grid, jnp.asarray(goal), CFG)
    g = np.argwhere(goal & free)[0]
    # Start on the goal: one valid point, length 0.
    p = geo.shortest_path(field, grid, geo.cell_to_world(jnp.asarray(g), grid.origin, CFG), CFG)
    assert int(p.valid.sum()) == 1 and float(p.length) == 0.0
    # Start inside the sealed pocket: snapped to the nearest finite cell, path still valid.
    p = geo.shortest_path(
        field, grid, geo.cell_to_world(jnp.asarray([47, 47]), grid.origin, CFG), CFG
    )
    assert bool(p.valid[0])
    # No goal at all: nothing valid.
    empty = geo.distance_field(grid, jnp.zeros((G, G), bool), CFG)
    p = geo.shortest_path(empty, grid, jnp.asarray([0.0, 0.0]), CFG)
    assert not np.asarray(p.valid).any() and float(p.length) == 0.0


def test_geodesic_between_symmetric_and_reachable():
    grid = geo.occupancy_grid(_scene(), CFG)
    pts = jnp.asarray(
        [[0.5, 0.5], [5.0, 3.0], [1.55, 2.05], [3.0, 0.5], [4.5, 1.0]]
    )  # last two blocked
    fwd = jax.vmap(lambda a, b: geo.geodesic_between(grid, a, b, CFG))
    a, b = jnp.repeat(pts, len(pts), 0), jnp.tile(pts, (len(pts), 1))
    dab, dba = np.asarray(fwd(a, b)), np.asarray(fwd(b, a))
    np.testing.assert_allclose(dab, dba, rtol=1e-6)
    assert np.isfinite(dab).all()
    # Through the door: at least the straight-line distance, and 0 to itself.
    d = float(geo.geodesic_between(grid, pts[0], pts[1], CFG))
    assert d >= float(jnp.linalg.norm(pts[0] - pts[1])) - 0.15
    assert float(geo.geodesic_between(grid, pts[2], pts[2], CFG)) == 0.0
    # Reachable from one seed: every free cell (the house is one connected component).
    r = np.asarray(geo.reachable(grid, pts[0], CFG))
    np.testing.assert_array_equal(r, np.asarray(grid.free))
    free, _ = _random_case(3, 0.0)
    r = np.asarray(geo.reachable(_grid(free), jnp.asarray([0.0, 0.0]), CFG))
    assert r.sum() == free.sum() - 14 * 14 and not r[41:55, 41:55].any()


# ---------------------------------------------------------------------------------------------
# jit / vmap consistency
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", geo.METHODS)
def test_vmapped_distance_field_matches_single(method):
    cases = [_random_case(10 + s, d) for s, d in enumerate((0.1, 0.3, 0.0))]
    frees = jnp.asarray(np.stack([c[0] for c in cases]))  # [3, G, G]
    goals = jnp.asarray(np.stack([c[1] for c in cases]))  # [3, G, G]
    grids = geo.Grid(free=frees, origin=jnp.zeros((3, 2), jnp.float32))
    batched = jax.jit(jax.vmap(lambda g, m: geo.distance_field(g, m, CFG, method=method)))(
        grids, goals
    )
    for b in range(3):
        one = geo.distance_field(geo.Grid(frees[b], grids.origin[b]), goals[b], CFG, method=method)
        np.testing.assert_array_equal(np.asarray(batched[b]), np.asarray(one), err_msg=f"grid {b}")


def test_robot_distance_inside_a_clearance_margin():
    """A robot whose cell is not free (inside an obstacle's clearance margin) gets the nearest way
    out: min over the finite cells within clearance + 2 cells of field + straight-line metres
    (numpy over that window); on a free cell it is the field there; deeper than that window,
    the same minimum over the whole grid; off the grid, inf."""
    free = np.ones((G, G), bool)
    free[30:45, :50] = False  # a band 1.5 m thick, with a way round it at y >= 5 m
    grid = geo.Grid(jnp.asarray(free), jnp.zeros(2, jnp.float32))
    goal = np.zeros((G, G), bool)
    goal[5, 32] = True
    field = np.asarray(geo.distance_field(grid, jnp.asarray(goal), CFG))
    centers = (np.stack(np.meshgrid(np.arange(G), np.arange(G), indexing="ij"), -1) + 0.5) * CFG.cell_size
    fin = np.isfinite(field)

    r = 5  # ceil(0.3 m clearance / 0.1 m) + 2

    def brute(xy):
        own = np.floor(xy / CFG.cell_size).astype(int)
        near = fin & np.all(np.abs(np.stack(np.meshgrid(np.arange(G), np.arange(G), indexing="ij"), -1) - own) <= r, -1)
        return float(np.min(field[near] + np.linalg.norm(centers[near] - xy, axis=-1)))

    dist = jax.jit(lambda xy: geo.robot_distance(jnp.asarray(field), grid.origin, xy, CFG))
    for xy in ([3.12, 1.37], [3.27, 4.05], [4.42, 2.2]):  # 0.1-0.3 m into the band from either side
        got = float(dist(jnp.asarray(xy, jnp.float32)))
        assert got == pytest.approx(brute(np.asarray(xy)), rel=1e-5), xy
    xy = np.array([1.23, 2.71])  # a free cell: the field there
    assert float(dist(jnp.asarray(xy, jnp.float32))) == pytest.approx(float(field[12, 27]))
    deep = np.array([3.75, 2.0])  # 0.75 m deep: no finite cell in the window, the whole grid's way out
    whole = float(np.min(field[fin] + np.linalg.norm(centers[fin] - deep, axis=-1)))
    assert math.isfinite(whole) and float(dist(jnp.asarray(deep, jnp.float32))) == pytest.approx(whole, rel=1e-5)
    assert float(dist(jnp.asarray([-1.0, 2.0], jnp.float32))) == math.inf  # off the grid
