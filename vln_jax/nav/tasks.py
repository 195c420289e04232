"""Task sampling on a procedural house: R2R-style episodes and LH-VLN long-horizon tasks.

R2R-style: a start pose on reachable open floor (free within ``start_clearance`` all around, so
the robot's body touches nothing at any yaw), a goal object (its goal set: free cells within
``goal_radius`` of its footprint), the start's geodesic distance to that set in
[``min_distance``, ``max_distance``]. Long-horizon: the LH-VLN form, e.g. "take the bag in the
bedroom to the desk in the office" = Move_to('bag_0'), Grab('bag'), Move_to('desk_4'),
Release('bag'): 2-4 navigation subtasks whose targets lie in 1-2 regions, a portable object for
every Grab; every goal set lies at least ``goal_gap`` metres (geodesic) from the start and from
the previous subtask's goal set, so no subtask is done by standing still at the start or by a
second Stop where the previous subtask ended. Host-side (numpy + the jitted geodesics); deterministic per rng.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from vln_jax.config import ConfigError, GeodesicConfig, _check_choice, _check_float, _check_int
from vln_jax.world import geodesic
from vln_jax.world.scene import House

TASK_TYPES = ("r2r", "long_horizon")


@dataclass(frozen=True)
class TaskConfig:
    SECTION = "task"
    task: str = "r2r"
    min_distance: float = 3.0  # metres, geodesic start -> goal set (R2R) / per subtask (LH)
    max_distance: float = 20.0
    goal_radius: float = 1.0  # metres: the goal set of an object
    min_subtasks: int = 2
    max_subtasks: int = 4
    max_regions: int = 2  # distinct regions among a long-horizon task's targets
    attempts: int = 200  # random draws before giving up on a house
    # metres of free floor all around a start cell (beyond the grid's clearance): the Go2 is
    # ~0.7 m long and starts at a random yaw, so a start on any free cell can put its body into
    # furniture, where it is wedged (cannot turn) or thrown over; 0 = any free cell
    start_clearance: float = 0.5
    # long-horizon only: metres (geodesic) from the task's start and from the previous subtask's
    # goal set to each goal set; None: ``min_distance``, the rule the first subtask's goal already
    # follows (so a test set with min_distance 0 draws as before). Without it (0: the draw before session 46, and the legacy value
    # of a saved config without the key) a later goal can lie at the start: 239 of the 2131
    # subtasks of the lh869 evaluation set had their goal within 1 m of it, so a robot that only
    # ever said Stop scored ISR 0.112 (NOTES.md, session 45), and consecutive goal sets could
    # touch (the expert's lone Stop). With it, standing still, or a second Stop where the last
    # subtask ended, is >= goal_gap - nav.success_distance metres from success. Goal sets two
    # subtasks apart may still be close (the robot has walked away in between); requiring every
    # pair apart left ~1% of the draws with 3 subtasks on 16 paper-world houses (~9% with this).
    goal_gap: float | None = None

    def __post_init__(self) -> None:
        _check_choice(self, "task", TASK_TYPES)
        _check_float(self, "min_distance", 0.0, 100.0)
        _check_float(self, "max_distance", 0.0, 100.0, lo_open=True)
        if self.max_distance <= self.min_distance:
            raise ConfigError(f"task.max_distance={self.max_distance}: must be > task.min_distance={self.min_distance}")
        _check_float(self, "goal_radius", 0.1, 5.0)
        _check_int(self, "min_subtasks", 1, 4)
        _check_int(self, "max_subtasks", self.min_subtasks, 4)
        _check_int(self, "max_regions", 1, 8)
        _check_int(self, "attempts", 1, 100000)
        _check_float(self, "start_clearance", 0.0, 2.0)
        if self.goal_gap is not None:
            _check_float(self, "goal_gap", 0.0, 20.0)

    @property
    def gap(self) -> float:
        """Metres every long-horizon goal set keeps from the start and the previous goal set."""
        return self.min_distance if self.goal_gap is None else self.goal_gap


@dataclass(frozen=True)
class Episode:
    """An R2R-style episode (or one navigation subtask of a long-horizon task)."""

    house_seed: int
    start: tuple[float, float, float]  # x, y, yaw (radians), world frame
    goal_object: int  # object id
    goal_name: str  # e.g. "sofa_3"
    goal_region: str  # room name
    goal_position: tuple[float, float, float]  # object bounding-box centre
    geodesic_distance: float  # metres from the start to the goal set


@dataclass(frozen=True)
class LongHorizonTask:
    house_seed: int
    start: tuple[float, float, float]
    instruction: str  # the task instruction
    subtasks: tuple[tuple[str, str], ...]  # (("Move_to", "bag_0"), ("Grab", "bag"), ...)
    targets: tuple[int, ...]  # object id of each navigation subtask
    target_regions: tuple[str, ...]
    gt_distances: tuple[float, ...]  # geodesic metres of each navigation subtask
    kind: str = "deliver"
    meta: dict = field(default_factory=dict)


def start_mask(free: np.ndarray, cfg: TaskConfig, geo: GeodesicConfig) -> np.ndarray:
    """[G, G] bool: the cells a start may use, free floor with ``cfg.start_clearance`` metres of
    free cells all around."""
    return geodesic.open_floor(free, int(round(cfg.start_clearance / geo.cell_size)))


class Sampler:
    """Per-house cache of goal sets and distance fields, and the task draws."""

    def __init__(self, house: House, cfg: TaskConfig, geo: GeodesicConfig):
        self.house, self.cfg, self.geo = house, cfg, geo
        self.grid = geodesic.occupancy_grid(house.to_arrays(), geo)
        self.free = np.asarray(self.grid.free)
        self.centers = np.asarray(geodesic.cell_centers(self.grid.origin, geo))
        self.start_ok = start_mask(self.free, cfg, geo)
        self._fields: dict[int, np.ndarray] = {}
        self._gaps: dict[tuple[int, int], float] = {}

    def field(self, obj: int) -> np.ndarray:
        if obj not in self._fields:
            o = self.house.objects[obj]
            goal = geodesic.goal_mask_object(self.grid, jnp.asarray(o.center), jnp.asarray(o.half),
                                             self.cfg.goal_radius, self.geo)
            self._fields[obj] = np.asarray(geodesic.distance_field(self.grid, goal, self.geo))
        return self._fields[obj]

    def distance_from(self, obj: int, xy: np.ndarray) -> float:
        f = self.field(obj)
        i, j = np.asarray(geodesic.world_to_cell(jnp.asarray(xy, jnp.float32), self.grid.origin, self.geo))
        return float(f[i, j])

    def goal_cell(self, obj: int, rng: np.random.Generator) -> np.ndarray:
        """A reachable cell of the object's goal set (where a subtask ends)."""
        f = self.field(obj)
        cells = np.argwhere(f <= 1e-6)
        return self.centers[tuple(cells[rng.integers(len(cells))])]

    def set_gap(self, a: int, b: int) -> float:
        """Geodesic metres between the goal sets of objects ``a`` and ``b`` (0 where they touch,
        inf where no cell of one reaches the other): the field of ``b`` at its nearest cell of
        ``a``'s set."""
        key = (min(a, b), max(a, b))
        if key not in self._gaps:
            fa, fb = self.field(key[0]), self.field(key[1])
            self._gaps[key] = float(np.min(fb[fa <= 1e-6], initial=np.inf))
        return self._gaps[key]

    def start_cells(self, obj: int, lo: float, hi: float) -> np.ndarray:
        """[N, 2] grid indices a start may use: open floor, geodesic distance to ``obj`` in [lo, hi]."""
        f = self.field(obj)
        return np.argwhere(self.start_ok & np.isfinite(f) & (f >= lo) & (f <= hi))

    def start_for(self, obj: int, rng: np.random.Generator, lo: float, hi: float) -> np.ndarray | None:
        cells = self.start_cells(obj, lo, hi)
        if len(cells) == 0:
            return None
        return self.centers[tuple(cells[rng.integers(len(cells))])]


def _region_name(house: House, obj: int) -> str:
    return house.rooms[house.objects[obj].room].name


def sample_r2r(sampler: Sampler, rng: np.random.Generator) -> Episode:
    h, cfg = sampler.house, sampler.cfg
    if not h.objects:
        raise ConfigError(f"task: house {h.seed} has no objects to navigate to")
    for _ in range(cfg.attempts):
        obj = int(rng.integers(len(h.objects)))
        xy = sampler.start_for(obj, rng, cfg.min_distance, cfg.max_distance)
        if xy is None:
            continue
        yaw = float(rng.uniform(-np.pi, np.pi))
        o = h.objects[obj]
        return Episode(h.seed, (float(xy[0]), float(xy[1]), yaw), obj, o.name, _region_name(h, obj),
                       tuple(float(v) for v in o.center), sampler.distance_from(obj, xy))
    raise ConfigError(
        f"task.min_distance={cfg.min_distance}, task.max_distance={cfg.max_distance}: house {h.seed} has no "
        f"open-floor start (task.start_clearance={cfg.start_clearance}) within this geodesic range of any object after "
        f"{cfg.attempts} draws; widen the range or lower task.start_clearance")


def _nice(name: str) -> str:
    parts = name.split("_")
    if parts[-1].isdigit():
        parts = parts[:-1]
    return " ".join(parts)


def separated(sampler: Sampler, targets: list[int], start: np.ndarray, gap: float) -> bool:
    """Every target's goal set is >= ``gap`` metres (geodesic) from ``start`` ([2] world xy) and
    from the previous target's goal set; always true for ``gap`` 0 (no field is computed)."""
    if gap <= 0.0:
        return True
    if any(sampler.distance_from(t, start) < gap for t in targets):
        return False
    return all(sampler.set_gap(a, b) >= gap for a, b in zip(targets, targets[1:]))


def sample_long_horizon(sampler: Sampler, rng: np.random.Generator) -> LongHorizonTask:
    """A deliver task (Move_to(portable), Grab, Move_to(place), Release) optionally followed or
    preceded by visits, with 2-4 navigation subtasks over at most ``max_regions`` regions."""
    h, cfg = sampler.house, sampler.cfg
    portables = [o.id for o in h.objects if o.portable]
    fixed = [o.id for o in h.objects if not o.portable]
    if not portables or not fixed:
        raise ConfigError(f"task: house {h.seed} needs a portable and a fixed object for a long-horizon task")
    for _ in range(cfg.attempts):
        n_nav = int(rng.integers(cfg.min_subtasks, cfg.max_subtasks + 1))
        bag = int(rng.choice(portables))
        place = int(rng.choice(fixed))
        extra = [int(v) for v in rng.choice(fixed, size=max(0, n_nav - 2), replace=True)]
        targets = [bag, place] + extra if rng.uniform() < 0.5 else extra + [bag, place]
        targets = targets[:n_nav] if n_nav >= 2 else [bag]
        if len(set(targets)) != len(targets):
            continue
        regions = [_region_name(h, t) for t in targets]
        if len(set(regions)) > cfg.max_regions:
            continue
        start = sampler.start_for(targets[0], rng, cfg.min_distance, cfg.max_distance)
        if start is None:
            continue
        dists = [sampler.distance_from(targets[0], start)]
        here = sampler.goal_cell(targets[0], rng)
        ok = True
        for t in targets[1:]:
            d = sampler.distance_from(t, here)
            if not (cfg.min_distance <= d <= cfg.max_distance):
                ok = False
                break
            dists.append(d)
            here = sampler.goal_cell(t, rng)
        if not ok or not separated(sampler, targets, start, cfg.gap):
            continue
        subtasks: list[tuple[str, str]] = []
        for t in targets:
            subtasks.append(("Move_to", h.objects[t].name))
            if t == bag:
                subtasks.append(("Grab", h.objects[bag].category))
            if t == place and bag in targets:
                subtasks.append(("Release", h.objects[bag].category))
        b, p = h.objects[bag], h.objects[place]
        deliver = f"take the {_nice(b.category)} in the {_nice(_region_name(h, bag))} to the {_nice(p.category)} in the {_nice(_region_name(h, place))}"
        visits = [f"go to the {_nice(h.objects[t].category)} in the {_nice(_region_name(h, t))}" for t in extra]
        parts = [deliver, *visits] if targets[0] == bag else [*visits, deliver]
        text = ", then ".join(parts)
        text = text[0].upper() + text[1:] + "."
        return LongHorizonTask(h.seed, (float(start[0]), float(start[1]), float(rng.uniform(-np.pi, np.pi))), text,
                               tuple(subtasks), tuple(targets), tuple(regions), tuple(dists),
                               kind="deliver" if not extra else "deliver+visit")
    raise ConfigError(
        f"task: house {h.seed} gave no long-horizon task with {cfg.min_subtasks}-{cfg.max_subtasks} subtasks "
        f"over <= {cfg.max_regions} regions, per-subtask distances in [{cfg.min_distance}, {cfg.max_distance}] m and "
        f"goal sets >= task.goal_gap={cfg.gap} m from the start and from the previous goal set after {cfg.attempts} draws; "
        f"widen task.max_regions or the distance range, or lower task.goal_gap")
