"""Procedural houses: ``seed -> House`` (rooms, walls with doorways, furniture), on the host.

The plan is a binary space partition of a rectangular footprint (with a hallway strip carved
first in larger houses); rooms get types by size; doors join adjacent rooms along a random
spanning tree (every room reachable) plus all hallway neighbours and a few extra doors.
Furniture is placed by room-type rules (``catalog``): against walls or free-standing, never
overlapping, never in front of a door, and every object reachable within 1 m from free floor
(checked on the occupancy grid that the geodesics use; objects that fail are dropped).
A house converts to the fixed-budget :class:`SceneArrays` with :meth:`House.to_arrays`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vln_jax.config import ROOM_TYPES, ConfigError, GeodesicConfig, SceneConfig
from vln_jax.world import catalog
from vln_jax.world.catalog import CATEGORY_BY_NAME, CATEGORY_ID, Category
from vln_jax.world.scene_arrays import SceneArrays, from_primitives

REACH_RADIUS = 1.0  # metres: every object is reachable within this distance from free floor
DOOR_KEEPOUT = 1.1  # metres into the room kept clear in front of each door
SPACING = 0.12  # metres kept between furniture footprints
# Typical size rank for matching room types to BSP leaves (larger first).
_SIZE_RANK = {
    "living_room": 6,
    "dining_room": 5,
    "kitchen": 4,
    "bedroom": 4,
    "office": 3,
    "laundry_room": 1,
    "bathroom": 1,
    "hallway": 0,
}
# Order in which room types enter a house of n rooms (the tail is shuffled per seed).
_TYPE_ORDER = ("living_room", "kitchen", "bedroom", "bathroom")
_TYPE_TAIL = ("dining_room", "office", "laundry_room", "bedroom", "bathroom", "office")


@dataclass(frozen=True)
class Room:
    id: int
    type: str
    name: str
    rect: tuple[float, float, float, float]  # wall centre lines (x0, y0, x1, y1), metres
    floor_rgb: tuple[float, float, float]
    floor_pattern: int
    wall_rgb: tuple[float, float, float]
    wall_pattern: int

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)


@dataclass(frozen=True)
class Door:
    rooms: tuple[int, int]
    axis: str  # "x": the wall runs along x (line y = coord); "y": along y (line x = coord)
    coord: float
    interval: tuple[float, float]  # opening along the wall, metres


@dataclass(frozen=True)
class Primitive:
    kind: str  # "box" or "cyl"
    center: tuple[float, float, float]
    size: tuple[float, ...]  # box: half extents; cyl: (radius, half_height)
    rgb: tuple[float, float, float]


@dataclass(frozen=True)
class Obj:
    id: int
    name: str  # e.g. "bed_3"
    category: str
    room: int
    center: tuple[float, float, float]  # bounding box centre
    half: tuple[float, float, float]  # bounding box half extents
    rotation: int  # multiples of 90 degrees about z (0: front faces +y)
    portable: bool
    parts: tuple[Primitive, ...]


@dataclass(frozen=True)
class House:
    seed: int
    config: SceneConfig
    bounds: tuple[float, float, float, float]
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    walls: tuple[Primitive, ...]
    objects: tuple[Obj, ...]

    def to_arrays(self) -> SceneArrays:
        return house_arrays(self)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["config"] = dataclasses.asdict(self.config)
        return d

    def room_of(self, xy: tuple[float, float]) -> int:
        for r in self.rooms:
            x0, y0, x1, y1 = r.rect
            if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
                return r.id
        return -1


# ---------------------------------------------------------------------------------------------
# Floor plan
# ---------------------------------------------------------------------------------------------

Rect = tuple[float, float, float, float]


def _snap(v: float, q: float = 0.1) -> float:
    return round(round(v / q) * q, 4)


def _split(rect: Rect, rng: np.random.Generator, min_side: float) -> tuple[Rect, Rect] | None:
    x0, y0, x1, y1 = rect
    w, d = x1 - x0, y1 - y0
    along_x = w >= d if abs(w - d) > 0.5 else bool(rng.integers(2))
    if (w if along_x else d) < 2 * min_side:
        along_x = not along_x
    length = w if along_x else d
    if length < 2 * min_side:
        return None
    lo = max(min_side, 0.38 * length)
    hi = min(length - min_side, 0.62 * length)
    if hi < lo:
        return None
    cut = _snap(rng.uniform(lo, hi))
    if along_x:
        return (x0, y0, x0 + cut, y1), (x0 + cut, y0, x1, y1)
    return (x0, y0, x1, y0 + cut), (x0, y0 + cut, x1, y1)


def _floor_plan(n: int, cfg: SceneConfig, rng: np.random.Generator) -> tuple[Rect, list[Rect], int]:
    """BSP footprint -> (bounds, room rects, index of the hallway leaf or -1)."""
    area = n * cfg.room_area * rng.uniform(0.9, 1.15)
    aspect = rng.uniform(1.0, 1.7)
    w = max(_snap(math.sqrt(area * aspect)), 2 * cfg.min_room_side if n > 1 else cfg.min_room_side)
    d = max(_snap(area / w), cfg.min_room_side)
    bounds: Rect = (0.0, 0.0, w, d)
    leaves: list[Rect] = [bounds]
    hallway = -1
    carve = n >= 5 and "hallway" in cfg.room_types
    if carve:
        hw = _snap(rng.uniform(1.6, 2.0))
        if w >= d:  # hallway runs along x in the middle
            ys = _snap(rng.uniform(0.35, 0.5) * (d - hw))
            if ys >= cfg.min_room_side and d - ys - hw >= cfg.min_room_side:
                leaves = [(0.0, 0.0, w, ys), (0.0, ys + hw, w, d)]
                hall = (0.0, ys, w, ys + hw)
            else:
                carve = False
        else:
            xs = _snap(rng.uniform(0.35, 0.5) * (w - hw))
            if xs >= cfg.min_room_side and w - xs - hw >= cfg.min_room_side:
                leaves = [(0.0, 0.0, xs, d), (xs + hw, 0.0, w, d)]
                hall = (xs, 0.0, xs + hw, d)
            else:
                carve = False
    target = n - 1 if carve else n
    while len(leaves) < target:
        order = sorted(
            range(len(leaves)),
            key=lambda i: -(leaves[i][2] - leaves[i][0]) * (leaves[i][3] - leaves[i][1]),
        )
        for i in order:
            parts = _split(leaves[i], rng, cfg.min_room_side)
            if parts is not None:
                leaves[i : i + 1] = list(parts)
                break
        else:
            break
    if carve:
        leaves.append(hall)
        hallway = len(leaves) - 1
    return bounds, leaves, hallway


def _assign_types(
    rects: list[Rect], hallway: int, cfg: SceneConfig, rng: np.random.Generator
) -> list[str]:
    allowed = [t for t in cfg.room_types if t != "hallway"] or list(cfg.room_types)
    tail = list(_TYPE_TAIL)
    rng.shuffle(tail)
    wanted = [t for t in (*_TYPE_ORDER, *tail) if t in allowed]
    idx = [i for i in range(len(rects)) if i != hallway]
    while len(wanted) < len(idx):
        wanted.append(allowed[int(rng.integers(len(allowed)))])
    wanted = wanted[: len(idx)]
    # Match: larger rooms get larger types (ties broken at random).
    by_area = sorted(idx, key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
    by_rank = sorted(wanted, key=lambda t: (-_SIZE_RANK[t], rng.uniform()))
    types = ["" for _ in rects]
    for i, t in zip(by_area, by_rank):
        types[i] = t
    if hallway >= 0:
        types[hallway] = "hallway"
    return types


def _adjacency(
    rects: list[Rect], min_overlap: float
) -> list[tuple[int, int, str, float, float, float]]:
    """Shared walls long enough for a door: (a, b, axis, coord, lo, hi)."""
    out = []
    eps = 1e-6
    for a in range(len(rects)):
        for b in range(a + 1, len(rects)):
            ax0, ay0, ax1, ay1 = rects[a]
            bx0, by0, bx1, by1 = rects[b]
            for ca, cb in ((ax1, bx0), (ax0, bx1)):
                if abs(ca - cb) < eps:
                    lo, hi = max(ay0, by0), min(ay1, by1)
                    if hi - lo >= min_overlap:
                        out.append((a, b, "y", ca, lo, hi))
            for ca, cb in ((ay1, by0), (ay0, by1)):
                if abs(ca - cb) < eps:
                    lo, hi = max(ax0, bx0), min(ax1, bx1)
                    if hi - lo >= min_overlap:
                        out.append((a, b, "x", ca, lo, hi))
    return out


def _doors(
    rects: list[Rect], types: list[str], cfg: SceneConfig, rng: np.random.Generator
) -> list[Door] | None:
    margin = 0.3 + cfg.wall_thickness / 2
    cands = _adjacency(rects, cfg.door_width + 2 * margin)
    parent = list(range(len(rects)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen: list[int] = []
    order = rng.permutation(len(cands))
    for k in order:
        a, b = cands[k][0], cands[k][1]
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            chosen.append(int(k))
    if len({find(i) for i in range(len(rects))}) != 1:
        return None
    for k in range(len(cands)):
        if k in chosen:
            continue
        a, b = cands[k][0], cands[k][1]
        if "hallway" in (types[a], types[b]) or rng.uniform() < cfg.extra_door_prob:
            # at most one door per pair of rooms
            if not any({cands[j][0], cands[j][1]} == {a, b} for j in chosen):
                chosen.append(k)
    doors = []
    for k in sorted(chosen):
        a, b, axis, coord, lo, hi = cands[k]
        mid = _snap(
            rng.uniform(lo + margin + cfg.door_width / 2, hi - margin - cfg.door_width / 2), 0.05
        )
        doors.append(
            Door((a, b), axis, coord, (mid - cfg.door_width / 2, mid + cfg.door_width / 2))
        )
    return doors


def _union(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1] + 1e-6:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return [(a, b) for a, b in out]


def _subtract(
    intervals: list[tuple[float, float]], holes: list[tuple[float, float]]
) -> list[tuple[float, float, bool, bool]]:
    """Interval pieces with flags telling whether each end is an original end (not a hole)."""
    pieces = []
    for lo, hi in intervals:
        cur, cur_orig = lo, True
        for hlo, hhi in sorted(holes):
            if hhi <= cur or hlo >= hi:
                continue
            if hlo > cur + 1e-6:
                pieces.append((cur, hlo, cur_orig, False))
            cur, cur_orig = hhi, False
        if hi > cur + 1e-6:
            pieces.append((cur, hi, cur_orig, True))
    return pieces


_WALL_RGB = (0.85, 0.85, 0.82)


def _walls(rects: list[Rect], doors: list[Door], cfg: SceneConfig) -> list[Primitive]:
    t, H = cfg.wall_thickness, cfg.wall_height
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for x0, y0, x1, y1 in rects:
        for key, iv in (
            (("x", round(y0, 4)), (x0, x1)),
            (("x", round(y1, 4)), (x0, x1)),
            (("y", round(x0, 4)), (y0, y1)),
            (("y", round(x1, 4)), (y0, y1)),
        ):
            lines.setdefault(key, []).append(iv)
    walls: list[Primitive] = []
    for (axis, coord), ivs in sorted(lines.items()):
        holes = [d.interval for d in doors if d.axis == axis and abs(d.coord - coord) < 1e-4]
        for lo, hi, lo_orig, hi_orig in _subtract(_union(ivs), holes):
            lo -= t / 2 if lo_orig else 0.0
            hi += t / 2 if hi_orig else 0.0
            mid, half = (lo + hi) / 2, (hi - lo) / 2
            if axis == "x":
                walls.append(Primitive("box", (mid, coord, H / 2), (half, t / 2, H / 2), _WALL_RGB))
            else:
                walls.append(Primitive("box", (coord, mid, H / 2), (t / 2, half, H / 2), _WALL_RGB))
        for lo, hi in holes:  # lintels above the doorways
            mid, half = (lo + hi) / 2, (hi - lo) / 2
            zc, zh = (cfg.door_height + H) / 2, (H - cfg.door_height) / 2
            if axis == "x":
                walls.append(Primitive("box", (mid, coord, zc), (half, t / 2, zh), _WALL_RGB))
            else:
                walls.append(Primitive("box", (coord, mid, zc), (t / 2, half, zh), _WALL_RGB))
    return walls


# ---------------------------------------------------------------------------------------------
# Furniture
# ---------------------------------------------------------------------------------------------


def _rotate(x: float, y: float, k: int) -> tuple[float, float]:
    for _ in range(k % 4):
        x, y = -y, x
    return x, y


def _build_parts(
    cat: Category,
    w: float,
    d: float,
    h: float,
    k: int,
    origin: tuple[float, float, float],
    rng: np.random.Generator,
) -> tuple[Primitive, ...]:
    main = np.asarray(cat.palette[int(rng.integers(len(cat.palette)))]) + rng.uniform(
        -0.04, 0.04, 3
    )
    main = np.clip(main, 0.0, 1.0)
    tones = (tuple(main), cat.secondary, tuple(np.clip(main * 0.45, 0, 1)))
    prims = []
    for p in cat.builder(w, d, h):
        px, py = _rotate(p.center[0], p.center[1], k)
        c = (origin[0] + px, origin[1] + py, origin[2] + p.center[2])
        if p.kind == "box":
            hx, hy, hz = p.size
            size = (hy, hx, hz) if k % 2 else (hx, hy, hz)
        else:
            size = p.size
        prims.append(
            Primitive(
                p.kind,
                tuple(float(v) for v in c),
                tuple(float(v) for v in size),
                tuple(float(v) for v in tones[p.tone]),
            )
        )
    return tuple(prims)


def _bbox(
    prims: tuple[Primitive, ...],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for p in prims:
        c = np.asarray(p.center)
        e = np.asarray(p.size) if p.kind == "box" else np.asarray([p.size[0], p.size[0], p.size[1]])
        lo, hi = np.minimum(lo, c - e), np.maximum(hi, c + e)
    return tuple((lo + hi) / 2), tuple((hi - lo) / 2)


def _overlap(a: Rect, b: Rect) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _door_zones(room: int, rect: Rect, doors: list[Door]) -> list[Rect]:
    zones = []
    x0, y0, x1, y1 = rect
    for d in doors:
        if room not in d.rooms:
            continue
        lo, hi = d.interval[0] - 0.3, d.interval[1] + 0.3
        if d.axis == "x":
            zones.append((lo, d.coord - DOOR_KEEPOUT, hi, d.coord + DOOR_KEEPOUT))
        else:
            zones.append((d.coord - DOOR_KEEPOUT, lo, d.coord + DOOR_KEEPOUT, hi))
    return zones


def _choose_categories(
    room_type: str, area: float, cfg: SceneConfig, rng: np.random.Generator
) -> list[str]:
    n = int(
        np.clip(
            round(area / 5.0) + int(rng.integers(-1, 2)),
            cfg.min_objects_per_room,
            cfg.max_objects_per_room,
        )
    )
    names = list(catalog.REQUIRED[room_type])[:n]
    pool = list(catalog.ROOM_POOL[room_type])
    rng.shuffle(pool)
    while len(names) < n and pool:
        names.append(pool.pop())
    return names


@dataclass
class _Placer:
    cfg: SceneConfig
    rng: np.random.Generator
    objects: list[Obj] = field(default_factory=list)
    footprints: list[Rect] = field(default_factory=list)
    n_box: int = 0
    n_cyl: int = 0
    box_budget: int = 0
    cyl_budget: int = 0

    def fits_budget(self, prims: tuple[Primitive, ...]) -> bool:
        nb = sum(p.kind == "box" for p in prims)
        nc = len(prims) - nb
        return (
            self.n_box + nb <= self.box_budget
            and self.n_cyl + nc <= self.cyl_budget
            and len(self.objects) < self.cfg.max_objects
        )

    def add(
        self, name: str, cat: Category, room: Room, prims: tuple[Primitive, ...], k: int, fp: Rect
    ) -> None:
        center, half = _bbox(prims)
        oid = len(self.objects)
        self.objects.append(
            Obj(oid, f"{name}_{oid}", name, room.id, center, half, k, cat.portable, prims)
        )
        self.footprints.append(fp)
        nb = sum(p.kind == "box" for p in prims)
        self.n_box += nb
        self.n_cyl += len(prims) - nb

    def place_room(self, room: Room, doors: list[Door]) -> None:
        t = self.cfg.wall_thickness / 2 + 0.02
        x0, y0, x1, y1 = room.rect
        inner = (x0 + t, y0 + t, x1 - t, y1 - t)
        zones = _door_zones(room.id, room.rect, doors)
        for name in _choose_categories(room.type, room.area, self.cfg, self.rng):
            cat = CATEGORY_BY_NAME[name]
            self._place_one(name, cat, room, inner, zones)

    def _surface_spot(self, room: Room, w: float, d: float) -> tuple[float, float, float] | None:
        tops = [
            o for o in self.objects if o.room == room.id and CATEGORY_BY_NAME[o.category].surface
        ]
        if not tops:
            return None
        o = tops[int(self.rng.integers(len(tops)))]
        cx, cy, cz = o.center
        hx, hy, hz = o.half
        if hx * 2 < w + 0.1 or hy * 2 < d + 0.1:
            return None
        x = self.rng.uniform(cx - hx + w / 2 + 0.05, cx + hx - w / 2 - 0.05)
        y = self.rng.uniform(cy - hy + d / 2 + 0.05, cy + hy - d / 2 - 0.05)
        return float(x), float(y), float(cz + hz)

    def _place_one(
        self, name: str, cat: Category, room: Room, inner: Rect, zones: list[Rect]
    ) -> None:
        rng = self.rng
        w, d, h = (float(rng.uniform(lo, hi)) for lo, hi in cat.size)
        ix0, iy0, ix1, iy1 = inner
        for _attempt in range(40):
            z0 = 0.0
            if cat.on_surface and rng.uniform() < 0.4:
                k = int(rng.integers(4))
                spot = self._surface_spot(room, w, d)
                if spot is None:
                    continue
                cx, cy, z0 = spot
            elif cat.placement == "wall":
                side = int(rng.integers(4))  # 0: against y0, 1: x1, 2: y1, 3: x0
                k = side
                ew, ed = (d, w) if k % 2 else (w, d)
                if ew > ix1 - ix0 or ed > iy1 - iy0:
                    continue
                if side == 0:
                    cx, cy = rng.uniform(ix0 + ew / 2, ix1 - ew / 2), iy0 + ed / 2
                elif side == 1:
                    cx, cy = ix1 - ew / 2, rng.uniform(iy0 + ed / 2, iy1 - ed / 2)
                elif side == 2:
                    cx, cy = rng.uniform(ix0 + ew / 2, ix1 - ew / 2), iy1 - ed / 2
                else:
                    cx, cy = ix0 + ew / 2, rng.uniform(iy0 + ed / 2, iy1 - ed / 2)
            else:
                k = int(rng.integers(4))
                ew, ed = (d, w) if k % 2 else (w, d)
                m = 0.35
                if ew + 2 * m > ix1 - ix0 or ed + 2 * m > iy1 - iy0:
                    continue
                cx = rng.uniform(ix0 + m + ew / 2, ix1 - m - ew / 2)
                cy = rng.uniform(iy0 + m + ed / 2, iy1 - m - ed / 2)
            ew, ed = (d, w) if k % 2 else (w, d)
            fp = (cx - ew / 2, cy - ed / 2, cx + ew / 2, cy + ed / 2)
            if z0 == 0.0:
                grown = (fp[0] - SPACING, fp[1] - SPACING, fp[2] + SPACING, fp[3] + SPACING)
                if any(_overlap(grown, z) for z in zones):
                    continue
                if any(
                    _overlap(grown, o)
                    for o, ob in zip(self.footprints, self.objects)
                    if ob.center[2] - ob.half[2] < 0.05
                ):
                    continue
            else:
                if any(
                    _overlap(fp, o)
                    for o, ob in zip(self.footprints, self.objects)
                    if ob.center[2] - ob.half[2] > 0.05
                ):
                    continue
            prims = _build_parts(cat, w, d, h, k, (float(cx), float(cy), z0), rng)
            if not self.fits_budget(prims):
                return
            self.add(name, cat, room, prims, k, fp)
            return


# ---------------------------------------------------------------------------------------------
# Reachability (on the geodesic occupancy grid)
# ---------------------------------------------------------------------------------------------


def _flood(free: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """[G, G] cells 8-connected to the seeds through free cells (corner cutting allowed)."""
    reach = seeds & free
    while True:
        grown = reach.copy()
        grown[1:, :] |= reach[:-1, :]
        grown[:-1, :] |= reach[1:, :]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown &= free
        if (grown == reach).all():
            return reach
        reach = grown


def _cell_xy(origin: np.ndarray, geo: GeodesicConfig) -> np.ndarray:
    idx = (np.arange(geo.grid_size) + 0.5) * geo.cell_size
    gx, gy = np.meshgrid(origin[0] + idx, origin[1] + idx, indexing="ij")
    return np.stack([gx, gy], -1)


def reachability_report(
    house: House, geo: GeodesicConfig
) -> tuple[np.ndarray, list[bool], list[bool]]:
    """(reachable [G, G], room reachable per room, object reachable within 1 m per object)."""
    from vln_jax.world.geodesic import occupancy_grid  # jax import deferred

    grid = occupancy_grid(house_arrays(house), geo)
    free, origin = np.asarray(grid.free), np.asarray(grid.origin)
    xy = _cell_xy(origin, geo)
    in_room = [
        (xy[..., 0] > r.rect[0])
        & (xy[..., 0] < r.rect[2])
        & (xy[..., 1] > r.rect[1])
        & (xy[..., 1] < r.rect[3])
        for r in house.rooms
    ]
    biggest = max(range(len(house.rooms)), key=lambda i: (free & in_room[i]).sum())
    reach = _flood(free, free & in_room[biggest])
    rooms_ok = [bool((reach & m).any()) for m in in_room]
    objs_ok = []
    for o in house.objects:
        dx = np.maximum(np.abs(xy[..., 0] - o.center[0]) - o.half[0], 0.0)
        dy = np.maximum(np.abs(xy[..., 1] - o.center[1]) - o.half[1], 0.0)
        objs_ok.append(bool((reach & (dx * dx + dy * dy <= REACH_RADIUS**2)).any()))
    return reach, rooms_ok, objs_ok


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------


def _styles(room_type: str, rng: np.random.Generator) -> tuple:
    fc, fp = catalog.FLOOR_STYLE[room_type]
    wc, wp = catalog.WALL_STYLE[room_type]
    j = lambda c: tuple(
        float(v) for v in np.clip(np.asarray(c) + rng.uniform(-0.03, 0.03, 3), 0, 1)
    )
    return (
        j(fc[int(rng.integers(len(fc)))]),
        int(fp[int(rng.integers(len(fp)))]),
        j(wc[int(rng.integers(len(wc)))]),
        int(wp[int(rng.integers(len(wp)))]),
    )


def generate_house(
    seed: int, cfg: SceneConfig | None = None, geo: GeodesicConfig | None = None
) -> House:
    """Deterministic: the same seed and configs always give the same house."""
    cfg = cfg or SceneConfig()
    geo = geo or GeodesicConfig()
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed={seed!r}: must be an integer >= 0")
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    for _attempt in range(50):
        n = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))
        bounds, rects, hallway = _floor_plan(n, cfg, rng)
        if len(rects) < cfg.min_rooms:
            continue
        types = _assign_types(rects, hallway, cfg, rng)
        doors = _doors(rects, types, cfg, rng) if len(rects) > 1 else []
        if doors is None:
            continue
        break
    else:
        raise ConfigError(
            f"scene: could not lay out a house with {cfg.min_rooms}-{cfg.max_rooms} rooms "
            f"of min side {cfg.min_room_side} m; lower scene.min_room_side or raise scene.room_area"
        )
    span = max(bounds[2] - bounds[0], bounds[3] - bounds[1])
    if span + 2 * geo.clearance > geo.grid_size * geo.cell_size:
        raise ConfigError(
            f"geodesic.grid_size={geo.grid_size}: the grid ({geo.grid_size * geo.cell_size:.1f} m) "
            f"is smaller than this house ({span:.1f} m); raise geodesic.grid_size or cell_size"
        )
    counts: dict[str, int] = {}
    rooms = []
    for i, (rect, rtype) in enumerate(zip(rects, types)):
        counts[rtype] = counts.get(rtype, 0) + 1
        rooms.append(
            Room(i, rtype, f"{rtype}_{i}", tuple(float(v) for v in rect), *_styles(rtype, rng))
        )
    walls = _walls(rects, doors, cfg)
    if len(walls) > cfg.max_boxes:
        raise ConfigError(
            f"scene.max_boxes={cfg.max_boxes} is too small for this house: its walls alone need "
            f"{len(walls)} boxes"
        )
    placer = _Placer(cfg, rng, box_budget=cfg.max_boxes - len(walls), cyl_budget=cfg.max_cylinders)
    for room in rooms:
        placer.place_room(room, doors)
    house = House(
        int(seed),
        cfg,
        tuple(float(v) for v in bounds),
        tuple(rooms),
        tuple(doors),
        tuple(walls),
        (),
    )
    objects = list(placer.objects)
    while True:
        house = dataclasses.replace(house, objects=tuple(_renumber(objects)))
        _, rooms_ok, objs_ok = reachability_report(house, geo)
        if not all(rooms_ok):
            # furniture cut a room off: drop that room's furniture, last placed first
            bad = {r.id for r, ok in zip(house.rooms, rooms_ok) if not ok}
            near = bad | {a for d in house.doors if set(d.rooms) & bad for a in d.rooms}
            victims = [o for o in objects if o.room in bad] or [
                o for o in objects if o.room in near
            ]
            if not victims:
                raise ConfigError(
                    f"scene: seed {seed} gives a room unreachable without furniture; "
                    f"raise scene.door_width or lower geodesic.clearance"
                )
            objects.remove(victims[-1])
            continue
        if all(objs_ok):
            return house
        objects = [o for o, ok in zip(house.objects, objs_ok) if ok]


def _renumber(objects: list[Obj]) -> list[Obj]:
    out = []
    for i, o in enumerate(objects):
        out.append(dataclasses.replace(o, id=i, name=f"{o.category}_{i}"))
    return out


def house_arrays(house: House) -> SceneArrays:
    """Pack a house into the fixed budget of its config (error names the budget field)."""
    cfg = house.config
    boxes, cyls = [], []
    for w in house.walls:
        boxes.append(
            dict(
                center=w.center,
                half=w.size,
                rgb=w.rgb,
                pattern=0,
                obj=-1,
                cat=catalog.CAT_WALL,
                region=-1,
            )
        )
    for o in house.objects:
        cat = CATEGORY_ID[o.category]
        for p in o.parts:
            if p.kind == "box":
                boxes.append(
                    dict(
                        center=p.center,
                        half=p.size,
                        rgb=p.rgb,
                        pattern=0,
                        obj=o.id,
                        cat=cat,
                        region=o.room,
                    )
                )
            else:
                cyls.append(
                    dict(
                        center=p.center,
                        radius=p.size[0],
                        half_height=p.size[1],
                        rgb=p.rgb,
                        obj=o.id,
                        cat=cat,
                        region=o.room,
                    )
                )
    rooms = [
        dict(
            rect=r.rect,
            type=ROOM_TYPES.index(r.type),
            floor_rgb=r.floor_rgb,
            floor_pattern=r.floor_pattern,
            wall_rgb=r.wall_rgb,
            wall_pattern=r.wall_pattern,
        )
        for r in house.rooms
    ]
    objects = [
        dict(
            center=o.center,
            half=o.half,
            cat=CATEGORY_ID[o.category],
            room=o.room,
            portable=o.portable,
        )
        for o in house.objects
    ]
    try:
        return from_primitives(
            boxes=boxes,
            cylinders=cyls,
            rooms=rooms,
            objects=objects,
            bounds=house.bounds,
            ceiling_height=cfg.wall_height,
            max_boxes=cfg.max_boxes,
            max_cylinders=cfg.max_cylinders,
            max_objects=cfg.max_objects,
        )
    except ValueError as e:
        raise ConfigError(str(e)) from None
