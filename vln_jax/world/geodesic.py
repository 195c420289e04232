"""Occupancy grid of a house and geodesic (shortest walkable path) distances on it.

Grid convention: ``free[i, j]`` is the cell with x index ``i`` and y index ``j``; its centre is
``origin + (i + 0.5, j + 0.5) * cell_size``. The grid is centred on the house bounds and has a
fixed size (``GeodesicConfig.grid_size``), so every house gives the same shapes.
"""

from __future__ import annotations

import functools
import math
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
        d2 = jnp.sum(d * d, axis=-1)  # [G, G] squared xy distance to the footprint
        hit = (d2 < c2) | (d2 <= 0.0)  # inside the footprint blocks even with clearance 0
        ok = blocks(center[2] - half[2], center[2] + half[2], ok)
        return blocked | (hit & ok), None

    def cyl_step(blocked: jax.Array, cyl: tuple) -> tuple[jax.Array, None]:
        center, radius, half_h, ok = cyl
        r = jnp.maximum(jnp.linalg.norm(xy - center[:2], axis=-1) - radius, 0.0)
        hit = (r * r < c2) | (r <= 0.0)  # inside the footprint blocks even with clearance 0
        ok = blocks(center[2] - half_h, center[2] + half_h, ok)
        return blocked | (hit & ok), None

    x0, y0, x1, y1 = scene.bounds
    inside = (xy[..., 0] > x0) & (xy[..., 0] < x1) & (xy[..., 1] > y0) & (xy[..., 1] < y1)
    blocked = ~inside
    blocked, _ = jax.lax.scan(box_step, blocked, (scene.box_center, scene.box_half, scene.box_mask))
    blocked, _ = jax.lax.scan(
        cyl_step,
        blocked,
        (scene.cyl_center, scene.cyl_radius, scene.cyl_half_height, scene.cyl_mask),
    )
    return Grid(free=~blocked, origin=origin)


# ---------------------------------------------------------------------------------------------
# Cells <-> world
# ---------------------------------------------------------------------------------------------

# The 8 moves (di, dj) of the grid graph; index k is used by ``edge_mask``.
OFFSETS: tuple[tuple[int, int], ...] = (
    (-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)
)  # fmt: skip
SQRT2 = 1.4142135623730951


def world_to_cell(xy: jax.Array, origin: jax.Array, cfg: GeodesicConfig) -> jax.Array:
    """[..., 2] int32 (i, j) of the cell containing world ``xy`` [..., 2], clipped to the grid.

    Use :func:`in_grid` to tell a clipped point from one really inside.
    """
    ij = jnp.floor((xy - origin) / cfg.cell_size).astype(jnp.int32)  # [..., 2]
    return jnp.clip(ij, 0, cfg.grid_size - 1)


def in_grid(xy: jax.Array, origin: jax.Array, cfg: GeodesicConfig) -> jax.Array:
    """[...] bool: world ``xy`` [..., 2] lies inside the grid's square."""
    u = (xy - origin) / cfg.cell_size  # [..., 2] in cells
    return jnp.all((u >= 0.0) & (u < cfg.grid_size), axis=-1)


def cell_to_world(ij: jax.Array, origin: jax.Array, cfg: GeodesicConfig) -> jax.Array:
    """[..., 2] float32 world xy of the centre of cell ``ij`` [..., 2] (int)."""
    return origin + (ij.astype(jnp.float32) + 0.5) * cfg.cell_size


# ---------------------------------------------------------------------------------------------
# Goal sets
# ---------------------------------------------------------------------------------------------


def nearest_free_cell(
    grid: Grid, xy: jax.Array, cfg: GeodesicConfig
) -> tuple[jax.Array, jax.Array]:
    """(ij [2] int32, found [] bool): the cell containing ``xy`` [2] if it is free, else the free
    cell whose centre is nearest to ``xy``. ``found`` is False when the grid has no free cell."""
    own = world_to_cell(xy, grid.origin, cfg)  # [2]
    own_ok = grid.free[own[0], own[1]] & in_grid(xy, grid.origin, cfg)
    d2 = jnp.sum((cell_centers(grid.origin, cfg) - xy) ** 2, axis=-1)  # [G, G]
    flat = jnp.argmin(jnp.where(grid.free, d2, jnp.inf))
    near = jnp.stack(jnp.unravel_index(flat, grid.free.shape)).astype(jnp.int32)  # [2]
    ij = jnp.where(own_ok, own, near)
    return ij, jnp.any(grid.free)


def goal_mask_point(grid: Grid, xy: jax.Array, cfg: GeodesicConfig) -> jax.Array:
    """[G, G] bool with one True cell: see :func:`nearest_free_cell` (all False if none is free)."""
    ij, found = nearest_free_cell(grid, xy, cfg)
    g = cfg.grid_size
    hot = (jnp.arange(g)[:, None] == ij[0]) & (jnp.arange(g)[None, :] == ij[1])  # [G, G]
    return hot & found


def goal_mask_object(
    grid: Grid,
    center: jax.Array,  # [3] metres, centre of the object's bounding box
    half: jax.Array,  # [3] half extents (only xy is used)
    radius: float | jax.Array,  # [] metres (xy) from the box footprint
    cfg: GeodesicConfig,
) -> jax.Array:
    """[G, G] bool: free cells whose centre is within ``radius`` (xy) of the object's footprint.

    May be all False (e.g. ``radius`` below the clearance around the object itself); callers
    check ``mask.any()``.
    """
    xy = cell_centers(grid.origin, cfg)  # [G, G, 2]
    d = jnp.maximum(jnp.abs(xy - center[:2]) - half[:2], 0.0)  # [G, G, 2]
    return grid.free & (jnp.sum(d * d, axis=-1) <= jnp.square(radius))


# ---------------------------------------------------------------------------------------------
# Distance fields
# ---------------------------------------------------------------------------------------------


def _shift(x: jax.Array, di: int, dj: int, fill) -> jax.Array:
    """[G, G] ``y[i, j] = x[i + di, j + dj]`` (``fill`` outside)."""
    g0, g1 = x.shape
    p = jnp.pad(x, 1, constant_values=fill)
    return p[1 + di : 1 + di + g0, 1 + dj : 1 + dj + g1]


def open_floor(free, radius_cells: int = 5):  # noqa: ANN001, ANN201
    """Host-side: [G, G] bool numpy, the free cells whose (2r+1)^2 neighbourhood is all free
    (np.roll wraps at the border; the grid's border is never free). The Go2 is ~0.7 m long and
    its knees reach 0.36 m behind the trunk, beyond the clearance of a single free cell, so
    start poses that must not touch anything use r = 5 (0.5 m at 0.1 m cells)."""
    import numpy as np

    free = np.asarray(free)
    clear = free.copy()
    for di in range(-radius_cells, radius_cells + 1):
        for dj in range(-radius_cells, radius_cells + 1):
            clear &= np.roll(np.roll(free, di, 0), dj, 1)
    return clear


def edge_mask(free: jax.Array) -> jax.Array:
    """[8, G, G] bool: ``ok[k, i, j]`` = the move ``OFFSETS[k]`` from cell (i, j) is allowed.

    Both cells must be free; a diagonal move also needs both orthogonal neighbours free (no
    corner cutting). The relation is symmetric: a move is allowed iff its reverse is.
    """
    oks = []
    for di, dj in OFFSETS:
        ok = free & _shift(free, di, dj, False)
        if di != 0 and dj != 0:
            ok = ok & _shift(free, di, 0, False) & _shift(free, 0, dj, False)
        oks.append(ok)
    return jnp.stack(oks)


def _step_costs(cfg: GeodesicConfig) -> jax.Array:
    """[8] float32 metres per move of ``OFFSETS``."""
    return jnp.asarray(
        [cfg.cell_size * (SQRT2 if di != 0 and dj != 0 else 1.0) for di, dj in OFFSETS], jnp.float32
    )


def _init_field(grid: Grid, goal_mask: jax.Array) -> jax.Array:
    return jnp.where(grid.free & goal_mask, 0.0, jnp.inf).astype(jnp.float32)  # [G, G]


def _jacobi(grid: Grid, goal_mask: jax.Array, cfg: GeodesicConfig) -> tuple[jax.Array, jax.Array]:
    """Bellman relaxation of all 8 moves at once, repeated until nothing changes.

    Returns (field [G, G], iterations [] int32)."""
    ok = edge_mask(grid.free)  # [8, G, G]
    w = _step_costs(cfg)  # [8]

    def relax(d: jax.Array) -> jax.Array:
        cand = [
            jnp.where(ok[k], _shift(d, di, dj, jnp.inf) + w[k], jnp.inf)
            for k, (di, dj) in enumerate(OFFSETS)
        ]
        return jnp.minimum(d, jnp.min(jnp.stack(cand), axis=0))

    def cond(c):
        _, changed, it = c
        return changed & (it < cfg.grid_size**2)

    def body(c):
        d, _, it = c
        new = relax(d)
        return new, jnp.any(new < d), it + 1

    d, _, iters = jax.lax.while_loop(
        cond, body, (_init_field(grid, goal_mask), jnp.array(True), jnp.array(0))
    )
    return d, iters


def _line_sweep(d: jax.Array, cost3: jax.Array, reverse: bool) -> jax.Array:
    """One Gauss-Seidel pass over the rows of ``d`` [G, G] in order (or reversed).

    ``cost3`` [G, 3, G]: ``cost3[i, m, j]`` = metres of the move from (i, j) to the previous
    row's cell ``j + m - 1`` ("previous" in sweep order), ``inf`` where the move is not allowed.
    Each row takes the best of its value and the just-updated previous row's three neighbours
    plus the move cost.
    """
    g = d.shape[1]

    def step(prev: jax.Array, row: tuple) -> tuple[jax.Array, jax.Array]:
        d_row, c_row = row  # [G], [3, G]
        pp = jnp.pad(prev, 1, constant_values=jnp.inf)  # [G + 2]
        new = jnp.minimum(d_row, pp[1 : g + 1] + c_row[1])
        new = jnp.minimum(new, jnp.minimum(pp[:g] + c_row[0], pp[2:] + c_row[2]))
        return new, new

    init = jnp.full((g,), jnp.inf, d.dtype)
    _, out = jax.lax.scan(step, init, (d, cost3), reverse=reverse)
    return out


def _sweeps(grid: Grid, goal_mask: jax.Array, cfg: GeodesicConfig) -> tuple[jax.Array, jax.Array]:
    """Alternating directional sweeps (+x, -x, +y, -y) until a whole round changes nothing.

    Returns (field [G, G], rounds [] int32; the last round is the one that changed nothing)."""
    ok = edge_mask(grid.free)  # [8, G, G]
    cost = jnp.where(ok, _step_costs(cfg)[:, None, None], jnp.inf)  # [8, G, G] metres or inf
    k = {o: n for n, o in enumerate(OFFSETS)}
    # Moves to the previous row of each sweep, ordered by the shift along the other axis,
    # laid out [G (scanned), 3, G]; the y sweeps run on the transposed field.
    c_px = jnp.stack([cost[k[(-1, s)]] for s in (-1, 0, 1)], axis=1)  # i upwards
    c_mx = jnp.stack([cost[k[(1, s)]] for s in (-1, 0, 1)], axis=1)  # i downwards
    c_py = jnp.stack([cost[k[(s, -1)]].T for s in (-1, 0, 1)], axis=1)  # j upwards
    c_my = jnp.stack([cost[k[(s, 1)]].T for s in (-1, 0, 1)], axis=1)  # j downwards

    def round_(d: jax.Array) -> jax.Array:
        d = _line_sweep(d, c_px, reverse=False)
        d = _line_sweep(d, c_mx, reverse=True)
        t = _line_sweep(d.T, c_py, reverse=False)
        t = _line_sweep(t, c_my, reverse=True)
        return t.T

    def cond(c):
        _, changed, it = c
        return changed & (it < cfg.grid_size**2)

    def body(c):
        d, _, it = c
        new = round_(d)
        return new, jnp.any(new < d), it + 1

    d, _, rounds = jax.lax.while_loop(
        cond, body, (_init_field(grid, goal_mask), jnp.array(True), jnp.array(0))
    )
    return d, rounds


_METHOD_FNS = {"sweep": _sweeps, "jacobi": _jacobi}
METHODS = tuple(_METHOD_FNS)


@functools.partial(jax.jit, static_argnames=("cfg", "method"))
def distance_field(
    grid: Grid, goal_mask: jax.Array, cfg: GeodesicConfig, method: str = "sweep"
) -> jax.Array:
    """[G, G] float32 metres: geodesic distance from every free cell to the nearest goal cell.

    8-connected grid of free cells, orthogonal move = ``cell_size``, diagonal = sqrt(2) x
    ``cell_size``, diagonal only if both orthogonal neighbours are free. ``inf`` on blocked and
    unreachable cells (and everywhere if ``goal_mask & free`` is empty). ``goal_mask`` [G, G]
    bool; goal cells that are blocked are ignored. Both methods reach the same exact fixpoint
    (all edges relaxed); ``"sweep"`` (alternating directional Gauss-Seidel sweeps) needs a few
    rounds for house-like maps and is the faster one on CPU; ``"jacobi"`` relaxes all cells
    at once per iteration (one iteration per cell of path length).
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r}: must be one of {list(METHODS)}")
    goal_mask = jnp.asarray(goal_mask, bool)
    return _METHOD_FNS[method](grid, goal_mask, cfg)[0]


def geodesic_distance(
    field: jax.Array, origin: jax.Array, xy: jax.Array, cfg: GeodesicConfig
) -> jax.Array:
    """[] float32: ``field`` [G, G] at the cell containing ``xy`` [2] (``inf`` outside the grid)."""
    ij = world_to_cell(xy, origin, cfg)
    return jnp.where(in_grid(xy, origin, cfg), field[ij[0], ij[1]], jnp.inf)


def robot_distance(field: jax.Array, origin: jax.Array, xy: jax.Array, cfg: GeodesicConfig) -> jax.Array:
    """[] float32 geodesic metres from a robot at ``xy`` [2] to the goal set of ``field`` [G, G].

    The field at the robot's cell when it is finite. A robot inside an obstacle's clearance
    margin (cells that are not free, field ``inf``; a body brushing a wall or rounding a door
    frame gets there) is given the nearest way out: the minimum over the cells within
    ``clearance`` + 2 cells of ``field[c]`` + the straight-line metres from ``xy`` to c's centre.
    When no finite cell is that near (a robot pushed deep into furniture, or standing in free
    space cut off from the goal), the same minimum over every cell of the grid, so a closed-loop
    episode always ends with a finite NE (a lower bound there: the straight line may cross
    walls). ``inf`` only when ``xy`` is off the grid or the field has no finite cell."""
    own = geodesic_distance(field, origin, xy, cfg)
    r = math.ceil(cfg.clearance / cfg.cell_size - 1e-6) + 2  # window half-width, cells
    w = 2 * r + 1
    ij = world_to_cell(xy, origin, cfg)  # [2]
    padded = jnp.pad(field, r, constant_values=jnp.inf)  # [G + 2r, G + 2r]
    patch = jax.lax.dynamic_slice(padded, (ij[0], ij[1]), (w, w))  # [w, w] cells ij - r .. ij + r
    offs = jnp.arange(-r, r + 1, dtype=jnp.int32)
    cells = jnp.stack(jnp.meshgrid(ij[0] + offs, ij[1] + offs, indexing="ij"), -1)  # [w, w, 2]
    gap = jnp.linalg.norm(cell_to_world(cells, origin, cfg) - xy, axis=-1)  # [w, w] metres
    near = jnp.min(patch + gap)
    g = jnp.arange(cfg.grid_size, dtype=jnp.int32)
    every = jnp.stack(jnp.meshgrid(g, g, indexing="ij"), -1)  # [G, G, 2]
    far = jnp.min(field + jnp.linalg.norm(cell_to_world(every, origin, cfg) - xy, axis=-1))  # [] whole grid
    out = jnp.where(jnp.isfinite(own), own, jnp.where(jnp.isfinite(near), near, far))
    return jnp.where(in_grid(xy, origin, cfg), out, jnp.inf)


@functools.partial(jax.jit, static_argnames=("cfg",))
def geodesic_between(
    grid: Grid, a_xy: jax.Array, b_xy: jax.Array, cfg: GeodesicConfig
) -> jax.Array:
    """[] float32 metres between world points ``a_xy`` and ``b_xy`` [2]; each is first snapped
    to its free cell (:func:`nearest_free_cell`), so the result is symmetric. ``inf`` if the
    two are not connected."""
    field = distance_field(grid, goal_mask_point(grid, b_xy, cfg), cfg)
    a, found = nearest_free_cell(grid, a_xy, cfg)
    return jnp.where(found, field[a[0], a[1]], jnp.inf)


@functools.partial(jax.jit, static_argnames=("cfg",))
def reachable(grid: Grid, seed_xy: jax.Array, cfg: GeodesicConfig) -> jax.Array:
    """[G, G] bool: free cells connected to the seed ``seed_xy`` [2] (snapped to its free cell)."""
    return jnp.isfinite(distance_field(grid, goal_mask_point(grid, seed_xy, cfg), cfg))


# ---------------------------------------------------------------------------------------------
# Paths
# ---------------------------------------------------------------------------------------------


class Path(NamedTuple):
    waypoints: jax.Array  # [L, 2] float32 world xy of cell centres
    valid: jax.Array  # [L] bool; after the goal (or with no path) the last point repeats, False
    length: jax.Array  # [] float32 metres along the valid part


@functools.partial(jax.jit, static_argnames=("cfg",))
def shortest_path(field: jax.Array, grid: Grid, start_xy: jax.Array, cfg: GeodesicConfig) -> Path:
    """Steepest descent on ``field`` [G, G] from ``start_xy`` [2] to a goal cell.

    Start: the cell containing ``start_xy`` if its field is finite, else the nearest cell with
    a finite field (so a robot inside an obstacle's clearance margin still gets a path). From
    each cell it moves to the allowed 8-neighbour minimising ``field[n] + step``; on an exact
    field this follows a shortest path and ``length == field[start]``. Entries after the goal
    repeat it with ``valid == False``; with no finite cell at all every entry is invalid and
    ``length == 0``. A path longer than ``max_path_len`` points is cut (all valid, the last
    point is not a goal: check ``field`` there).
    """
    g, n = cfg.grid_size, cfg.max_path_len
    finite = jnp.isfinite(field)  # [G, G]
    own = world_to_cell(start_xy, grid.origin, cfg)
    own_ok = finite[own[0], own[1]] & in_grid(start_xy, grid.origin, cfg)
    d2 = jnp.sum((cell_centers(grid.origin, cfg) - start_xy) ** 2, axis=-1)  # [G, G]
    near = jnp.stack(jnp.unravel_index(jnp.argmin(jnp.where(finite, d2, jnp.inf)), (g, g))).astype(
        jnp.int32
    )
    start = jnp.where(own_ok, own, near)  # [2]
    has_path = jnp.any(finite)

    ok = edge_mask(grid.free)  # [8, G, G]
    w = _step_costs(cfg)  # [8]
    off = jnp.asarray(OFFSETS, jnp.int32)  # [8, 2]
    padded = jnp.pad(field, 1, constant_values=jnp.inf)  # [G + 2, G + 2]

    def step(c: tuple, _) -> tuple[tuple, tuple]:
        ij, done = c  # [2] int32, [] bool
        patch = jax.lax.dynamic_slice(padded, (ij[0], ij[1]), (3, 3))  # [3, 3] around ij
        nb = patch[off[:, 0] + 1, off[:, 1] + 1]  # [8]
        cost = jnp.where(ok[:, ij[0], ij[1]], nb + w, jnp.inf)  # [8]
        k = jnp.argmin(cost)
        here = field[ij[0], ij[1]]
        stop = done | (here <= 0.0) | ~jnp.isfinite(cost[k])
        nxt = jnp.where(stop, ij, ij + off[k])
        return (nxt, stop), (nxt, ~stop)

    _, (cells, moved) = jax.lax.scan(step, (start, ~has_path), None, length=n - 1)
    cells = jnp.concatenate([start[None], cells])  # [L, 2]
    valid = jnp.concatenate([has_path[None], moved])  # [L]
    pts = cell_to_world(cells, grid.origin, cfg)  # [L, 2]
    step_ij = jnp.abs(cells[1:] - cells[:-1])  # [L - 1, 2] 0/1 per axis
    diag = (step_ij[:, 0] + step_ij[:, 1]) == 2  # [L - 1]
    seg = jnp.where(
        diag, cfg.cell_size * SQRT2, cfg.cell_size * 1.0
    )  # [L - 1] metres (exact per move)
    length = jnp.sum(jnp.where(valid[1:], seg, 0.0))
    return Path(waypoints=pts, valid=valid, length=length)
