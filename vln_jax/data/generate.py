"""The jitted dataset generator: batched expert rollouts -> instructions -> native shards.

Pipeline (one *chunk* = ``DatasetConfig.attempts_per_chunk`` attempts = one shard):

1. A pool of ``houses`` procedural houses (seeds ``seed * 1_000_003 + i``); for each, the
   occupancy grid and the geodesic field of every object (one table ``[F, G, G]`` on device).
2. Attempt ``a`` (global id) is a pure function of ``(seed, a)``: its own rng picks an eligible
   house and samples an R2R episode or a long-horizon task there (``nav.tasks``), so the task
   list does not depend on batch sizes, chunking, or where a run was resumed.
3. :func:`make_rollout` steps ``B`` envs (each in its own house) by the PD expert on its current
   subtask's field (stop on arrival in long-horizon mode) in one ``lax.while_loop``; a slot whose
   episode ended takes the next attempt of the chunk (auto-reset), so the batch stays full until
   the chunk's queue is empty, or until the chunk has as many kept episodes as the dataset still
   needs (then only the running attempts finish: the last chunk runs what it needs, and the
   episodes are those the whole chunk would give). Per observation it records the robot pose, the camera pose, the
   geodesic distance, the subtask, the room, per-frame semantic tag counts and depth statistics
   (and the frames when ``store_images``); per action the action and whether it touched the house.
4. Host: successful episodes (all, with ``keep_failures``) get their instructions (trajectory
   splitting + the 5 most frequent tags per segment from the semantic channel + a template
   writer; long-horizon: the task instruction plus a step-by-step instruction per subtask) and
   tokens, and are written as one shard (``data.shards``); the manifest is updated atomically
   after each shard, so a killed run resumes at the next chunk and reproduces the same dataset.

Host work of chunk k (sampling k + 1, instruction writing and the shard of k) overlaps the
device rollout of chunk k + 1 (JAX dispatch is asynchronous).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax import config as C
from vln_jax.config import ConfigError, PhysicsConfig, SceneConfig, _check_float, _check_int
from vln_jax.data import shards as S
from vln_jax.locomotion import policy as loco_policy
from vln_jax.nav import env as nav
from vln_jax.nav import expert as E
from vln_jax.nav import instructions as I
from vln_jax.nav.splitting import ACTIONS, Segment, split_trajectory
from vln_jax.nav.tasks import Episode as R2REpisode
from vln_jax.nav.tasks import (
    LongHorizonTask,
    Sampler,
    TaskConfig,
    sample_long_horizon,
    sample_r2r,
    start_mask,
)
from vln_jax.sim_jit import sim_jit
from vln_jax.world import camera, geodesic, physics, render
from vln_jax.world.catalog import CATEGORY_NAMES
from vln_jax.world.scene import House, generate_house
from vln_jax.world.scene_arrays import MAX_ROOMS, SceneArrays, stack

NCAT = len(CATEGORY_NAMES)
N_TAGS = NCAT + MAX_ROOMS  # per-frame pixel counts: categories, then rooms
HOUSE_SEED_STRIDE = 1_000_003


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that defines a generated dataset (saved beside it; its hash names it)."""

    SECTION = "dataset"
    episodes: int = 1000  # episodes kept (successful expert episodes unless keep_failures)
    seed: int = 0
    batch: int = 1024  # envs stepped together
    chunk: int = 0  # attempts per rollout call = per shard; 0: 4 x batch
    houses: int = 64  # house pool size
    store_images: bool = False  # store RGB / depth / semantic frames in the shards
    keep_failures: bool = False  # keep failed expert episodes too (success = False), e.g. for DAgger
    max_len: int = 80  # instruction tokens (tokenizer max_len)
    max_attempt_factor: float = 20.0  # give up after episodes x this many attempts
    image_budget_gb: float = 4.0  # device memory allowed for stored frames of one chunk
    policy_sha256: str = ""  # sha256 of the locomotion policy file (set by the runner)
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    physics: PhysicsConfig = dataclasses.field(default_factory=PhysicsConfig)
    task: TaskConfig = dataclasses.field(default_factory=TaskConfig)
    nav: nav.NavConfig = dataclasses.field(default_factory=nav.NavConfig)
    expert: E.ExpertConfig = dataclasses.field(default_factory=E.ExpertConfig)

    def __post_init__(self) -> None:
        _check_int(self, "episodes", 1, 10**9)
        _check_int(self, "seed", 0, 2**31 - 1)
        _check_int(self, "batch", 1, 1 << 17)
        _check_int(self, "chunk", 0, 1 << 22)
        _check_int(self, "houses", 1, 100000)
        _check_int(self, "max_len", 3, 512)
        _check_float(self, "max_attempt_factor", 1.0, 1e6)
        _check_float(self, "image_budget_gb", 0.0, 1e4, lo_open=True)
        lh = self.task.task == "long_horizon"
        if self.nav.long_horizon != lh:
            object.__setattr__(self, "nav", dataclasses.replace(self.nav, long_horizon=lh))

    @property
    def attempts_per_chunk(self) -> int:
        return self.chunk or 4 * self.batch

    @property
    def slots(self) -> int:
        """Envs actually stepped together (a chunk smaller than the batch needs fewer)."""
        return min(self.batch, self.attempts_per_chunk)

    @property
    def long_horizon(self) -> bool:
        return self.task.task == "long_horizon"

    @property
    def max_decisions(self) -> int:
        """Upper bound of actions in one episode: the control budget, plus stops (which take
        no control steps) in long-horizon mode."""
        n = self.nav
        return -(-n.max_control_steps // n.steps_per_action) + (nav.MAX_SUBTASKS if self.long_horizon else 0)

    @property
    def field_slots(self) -> int:
        return nav.MAX_SUBTASKS if self.long_horizon else 1

    @property
    def token_rows(self) -> int:
        return 1 + nav.MAX_SUBTASKS if self.long_horizon else 1


def config_dict(cfg: DatasetConfig) -> dict[str, Any]:
    return json.loads(C.to_json(cfg))


# (section, key) -> the value a saved dataset config without the key was generated with: fields
# added after sets were committed, whose defaults changed what is drawn
LEGACY_DEFAULTS: dict[tuple[str, str], Any] = {("task", "goal_gap"): 0.0}
# (section, key) -> the task type it has no effect on (left out when two configs are compared)
UNUSED_BY_TASK: dict[tuple[str, str], str] = {("task", "goal_gap"): "r2r"}


def with_legacy_defaults(d: dict[str, Any]) -> dict[str, Any]:
    """A saved config dict with the keys of ``LEGACY_DEFAULTS`` it lacks set to their legacy
    values (a copy; sections it lacks stay absent)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    for (sec, key), val in LEGACY_DEFAULTS.items():
        if isinstance(out.get(sec), dict):
            out[sec].setdefault(key, val)
    return out


def comparable_config(d: dict[str, Any]) -> dict[str, Any]:
    """The config dict two datasets are compared by (resume): legacy values filled in,
    ``task.goal_gap`` None as the ``task.min_distance`` it stands for, keys with no effect on the
    set's task type left out, so an R2R set committed before ``task.goal_gap``
    existed still resumes."""
    out = with_legacy_defaults(d)
    t = out.get("task")
    if not isinstance(t, dict):
        return out
    if "goal_gap" in t and t["goal_gap"] is None:  # TaskConfig.gap: None draws as min_distance
        t["goal_gap"] = t.get("min_distance")
    for (sec, key), unused in UNUSED_BY_TASK.items():
        if t.get("task") == unused and isinstance(out.get(sec), dict):
            out[sec].pop(key, None)
    return out


def config_from_dict(d: dict[str, Any]) -> DatasetConfig:
    return C.from_dict(DatasetConfig, with_legacy_defaults(d))


def diff_configs(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two config dicts."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += diff_configs(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} != {vb!r}")
    return out


# ---------------------------------------------------------------------------------------------
# House pool: houses, occupancy grids, geodesic fields of every object, samplers
# ---------------------------------------------------------------------------------------------


class PoolSampler(Sampler):
    """A :class:`nav.tasks.Sampler` over precomputed fields (numpy look-ups, cached candidate
    cells): the same draws as the base class for the same fields, without per-call JAX work."""

    def __init__(self, house: House, cfg: TaskConfig, geo: C.GeodesicConfig, free: np.ndarray,
                 origin: np.ndarray, fields: np.ndarray):
        self.house, self.cfg, self.geo = house, cfg, geo
        self.free = free
        self.origin = np.asarray(origin, np.float32)
        self.grid = geodesic.Grid(free, self.origin)
        self.centers = np.asarray(geodesic.cell_centers(jnp.asarray(self.origin), geo))
        self.start_ok = start_mask(free, cfg, geo)
        self._fields = {i: fields[i] for i in range(len(house.objects))}
        self._gaps: dict[tuple[int, int], float] = {}
        self._cells: dict[tuple, np.ndarray] = {}

    def field(self, obj: int) -> np.ndarray:
        return self._fields[obj]

    def cell_of(self, xy) -> tuple[int, int]:  # noqa: ANN001
        """geodesic.world_to_cell in numpy (float32, the same rounding)."""
        u = (np.asarray(xy, np.float32)[:2] - self.origin) / np.float32(self.geo.cell_size)
        ij = np.clip(np.floor(u).astype(np.int32), 0, self.geo.grid_size - 1)
        return int(ij[0]), int(ij[1])

    def distance_from(self, obj: int, xy: np.ndarray) -> float:
        i, j = self.cell_of(xy)
        return float(self._fields[obj][i, j])

    def _cached(self, key: tuple, fn: Callable[[], np.ndarray]) -> np.ndarray:
        if key not in self._cells:
            self._cells[key] = fn()
        return self._cells[key]

    def goal_cell(self, obj: int, rng: np.random.Generator) -> np.ndarray:
        cells = self._cached(("goal", obj), lambda: np.argwhere(self._fields[obj] <= 1e-6))
        return self.centers[tuple(cells[rng.integers(len(cells))])]

    def start_cells(self, obj: int, lo: float, hi: float) -> np.ndarray:
        return self._cached(("start", obj, lo, hi), lambda: Sampler.start_cells(self, obj, lo, hi))


@functools.partial(jax.jit, static_argnames=("geo",))
def _house_fields(scene: SceneArrays, radius: jax.Array, geo: C.GeodesicConfig):
    """(free [G, G], origin [2], fields [NO, G, G]) of every (padded) object of one house."""
    grid = geodesic.occupancy_grid(scene, geo)
    masks = jax.vmap(lambda c, h: geodesic.goal_mask_object(grid, c, h, radius, geo))(scene.obj_center, scene.obj_half)
    fields = jax.vmap(lambda m: geodesic.distance_field(grid, m, geo))(masks)
    return grid.free, grid.origin, fields


@dataclass
class Pool:
    seeds: list[int]
    houses: list[House]
    samplers: list[PoolSampler]
    scenes: SceneArrays  # numpy, leaves [H, ...]
    free: np.ndarray  # [H, G, G] bool
    fields: np.ndarray  # [H * max_objects, G, G] float32, house h's object o at row field_base[h] + o
    field_base: np.ndarray  # [H] int64
    eligible: list[int]  # houses that can give the configured tasks
    build_s: float = 0.0


def house_seeds(cfg: DatasetConfig) -> list[int]:
    return [cfg.seed * HOUSE_SEED_STRIDE + i for i in range(cfg.houses)]


def check_request(cfg: DatasetConfig) -> None:
    """Cheap checks of an impossible request (before any house is built)."""
    geo = cfg.nav.geodesic
    span = 2.0 * geo.grid_size * geo.cell_size  # no geodesic in the grid is longer than this... roughly
    if cfg.task.min_distance > span:
        raise ConfigError(
            f"task.min_distance={cfg.task.min_distance}: no house fits a geodesic distance this long in the "
            f"{geo.grid_size * geo.cell_size:.1f} m grid (geodesic.grid_size x cell_size); lower task.min_distance")
    if cfg.store_images:
        n_bytes = image_bytes(cfg)
        if n_bytes > cfg.image_budget_gb * 1e9:
            raise ConfigError(
                f"dataset.store_images: one chunk's frames need {n_bytes / 1e9:.1f} GB "
                f"(chunk {cfg.attempts_per_chunk} x {cfg.max_decisions + 1} steps x "
                f"{cfg.nav.camera.width}x{cfg.nav.camera.height}), above dataset.image_budget_gb="
                f"{cfg.image_budget_gb}; lower --batch / dataset.chunk or the camera size, or drop --store-images "
                f"(frames are re-rendered bit-identically on load)")


def image_bytes(cfg: DatasetConfig) -> int:
    cam = cfg.nav.camera
    return cfg.attempts_per_chunk * (cfg.max_decisions + 1) * cam.width * cam.height * (3 + 4 + 12)


def build_pool(cfg: DatasetConfig, log: Callable[[str], None] | None = None) -> Pool:
    """Generate the house pool and every object's geodesic field; raises ConfigError when no
    house of the pool can give the configured tasks (e.g. a distance range no house has)."""
    t0 = time.perf_counter()
    geo, tcfg = cfg.nav.geodesic, cfg.task
    seeds = house_seeds(cfg)
    houses, samplers, frees, fields = [], [], [], []
    for s in seeds:
        h = generate_house(s, cfg.scene, geo)
        arr = h.to_arrays()
        free, origin, f = _house_fields(arr, jnp.float32(tcfg.goal_radius), geo)
        free, origin, f = np.asarray(free), np.asarray(origin), np.asarray(f)  # f [NO, G, G] (padded rows unused)
        houses.append(h)
        samplers.append(PoolSampler(h, tcfg, geo, free, origin, f[: len(h.objects)]))
        frees.append(free)
        fields.append(f)
    scenes = stack([h.to_arrays() for h in houses])
    no = cfg.scene.max_objects
    # fixed budget: house h's object o at row h * max_objects + o, so every pool compiles alike
    pool = Pool(seeds, houses, samplers, scenes, np.stack(frees), np.concatenate(fields),
                np.arange(len(houses), dtype=np.int64) * no, [])
    pool.eligible = eligible_houses(pool, cfg)
    if not pool.eligible:
        longest = max((float(np.max(np.where(np.isfinite(f[: len(h.objects)]), f[: len(h.objects)], 0.0)))
                       for f, h in zip(fields, houses) if h.objects), default=0.0)
        if cfg.long_horizon:
            raise ConfigError(
                f"task: none of the dataset.houses={cfg.houses} houses gives a long-horizon task with "
                f"{tcfg.min_subtasks}-{tcfg.max_subtasks} subtasks over <= {tcfg.max_regions} regions and per-subtask "
                f"geodesic distances in [task.min_distance={tcfg.min_distance}, task.max_distance={tcfg.max_distance}] m "
                f"and goal sets >= task.goal_gap={tcfg.gap} m from the start and from the previous goal set (longest "
                f"geodesic distance to an object in the pool: {longest:.1f} m); widen the range or task.max_regions, "
                f"lower task.goal_gap, or use larger houses")
        raise ConfigError(
            f"task.min_distance={tcfg.min_distance}, task.max_distance={tcfg.max_distance}: none of the "
            f"dataset.houses={cfg.houses} houses has an open-floor start (task.start_clearance="
            f"{tcfg.start_clearance} m) within this geodesic range of any object (the pool's distances span "
            f"0-{longest:.1f} m); widen the range, lower task.start_clearance or use larger houses (scene.min_rooms)")
    pool.build_s = time.perf_counter() - t0
    if log:
        log(f"house pool: {len(houses)} houses, {sum(len(h.objects) for h in houses)} objects, {len(pool.eligible)} eligible "
            f"({pool.build_s:.1f} s)")
    return pool


def eligible_houses(pool: Pool, cfg: DatasetConfig) -> list[int]:
    t = cfg.task
    out = []
    for h, smp in enumerate(pool.samplers):
        if cfg.long_horizon:
            try:
                sample_long_horizon(smp, np.random.default_rng([cfg.seed, h, 0xE11]))
                out.append(h)
            except ConfigError:
                pass
        else:
            if any(len(smp.start_cells(o, t.min_distance, t.max_distance)) for o in range(len(smp.house.objects))):
                out.append(h)
    return out


# ---------------------------------------------------------------------------------------------
# Attempts (host): a pure function of (seed, attempt id)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Attempt:
    attempt: int
    house: int  # index into the pool
    task: R2REpisode | LongHorizonTask

    @property
    def targets(self) -> tuple[int, ...]:
        return (self.task.goal_object,) if isinstance(self.task, R2REpisode) else self.task.targets

    @property
    def gt_distances(self) -> tuple[float, ...]:
        t = self.task
        return (t.geodesic_distance,) if isinstance(t, R2REpisode) else t.gt_distances


def sample_attempt(pool: Pool, cfg: DatasetConfig, attempt: int) -> Attempt:
    rng = np.random.default_rng([cfg.seed, attempt, 0xA77E])
    el = pool.eligible
    first = int(rng.integers(len(el)))
    for k in range(len(el)):
        h = el[(first + k) % len(el)]
        try:
            if cfg.long_horizon:
                task = sample_long_horizon(pool.samplers[h], rng)
            else:
                task = sample_r2r(pool.samplers[h], rng)
            return Attempt(attempt, h, task)
        except ConfigError:
            continue
    raise ConfigError(f"task: attempt {attempt}: no eligible house gave a task (check the task.* ranges)")


class AttemptArrays(NamedTuple):
    house: jax.Array  # [Q] int32 pool index
    rows: jax.Array  # [Q, NS] int32 field-table rows of the navigation subtasks (last one repeated)
    n_subtasks: jax.Array  # [Q] int32
    start: jax.Array  # [Q, 3] float32 x, y, yaw


def attempt_arrays(pool: Pool, cfg: DatasetConfig, attempts: Sequence[Attempt]) -> AttemptArrays:
    ns = cfg.field_slots
    rows = np.zeros((len(attempts), ns), np.int32)
    for i, a in enumerate(attempts):
        t = list(a.targets)[:ns]
        t = t + [t[-1]] * (ns - len(t))
        rows[i] = pool.field_base[a.house] + np.asarray(t)
    return AttemptArrays(
        house=np.asarray([a.house for a in attempts], np.int32), rows=rows,
        n_subtasks=np.asarray([len(a.targets) for a in attempts], np.int32),
        start=np.asarray([a.task.start for a in attempts], np.float32))


# ---------------------------------------------------------------------------------------------
# The jitted rollout
# ---------------------------------------------------------------------------------------------


class Tables(NamedTuple):
    scenes: SceneArrays  # leaves [H, ...]
    free: jax.Array  # [H, G, G] bool
    fields: jax.Array  # [F, G, G] float32


class Records(NamedTuple):
    """Per attempt and observation t (leading axes [Q, T + 1])."""

    robot_pos: jax.Array  # [Q, T+1, 3]
    robot_quat: jax.Array  # [Q, T+1, 4]
    camera_pos: jax.Array  # [Q, T+1, 3]
    camera_quat: jax.Array  # [Q, T+1, 4]
    geodesic: jax.Array  # [Q, T+1] float32
    subtask: jax.Array  # [Q, T+1] int8
    room: jax.Array  # [Q, T+1] int8 room of the trunk (-1 none)
    action: jax.Array  # [Q, T+1] int8 action from observation t (-1: none)
    collided: jax.Array  # [Q, T+1] bool
    depth_stats: jax.Array  # [Q, T+1, 4] float32 min, max, mean, mean of squares
    tags: jax.Array  # [Q, T+1, N_TAGS] uint16/int32 pixels per category, then per room
    rgb: jax.Array | None  # [Q, T+1, H, W, 3] uint8 (store_images)
    depth: jax.Array | None  # [Q, T+1, H, W] float32
    semantic: jax.Array | None  # [Q, T+1, H, W, 3] int16


class Outcome(NamedTuple):
    """Per attempt (leading axis Q), written when its episode ends."""

    finished: jax.Array  # [Q] bool
    success: jax.Array  # [Q] bool
    fell: jax.Array  # [Q] bool
    n_actions: jax.Array  # [Q] int32
    control_steps: jax.Array  # [Q] int32
    path_length: jax.Array  # [Q] float32
    collisions: jax.Array  # [Q] int32
    subtask_success: jax.Array  # [Q, MAX_SUBTASKS] bool
    subtask_ne: jax.Array  # [Q, MAX_SUBTASKS] float32


class RolloutOut(NamedTuple):
    records: Records
    outcome: Outcome
    iterations: jax.Array  # [] int32 loop iterations
    busy: jax.Array  # [] int32 slot-iterations that stepped an env (utilisation = busy / (it * B))
    handed: jax.Array  # [] int32 attempts run: 0 .. handed-1 (the rest were not needed, see ``need``)


class _Carry(NamedTuple):
    state: nav.NavState  # [B] (fields and frame replaced by empty placeholders)
    slot: jax.Array  # [B] int32 attempt index in the chunk, -1 idle
    house: jax.Array  # [B] int32
    rows: jax.Array  # [B, NS] int32
    t: jax.Array  # [B] int32 observations recorded so far - 1 (= actions taken)
    next: jax.Array  # [] int32 next attempt to hand out
    it: jax.Array  # [] int32
    busy: jax.Array  # [] int32
    rec: Records
    out: Outcome


_listeners: dict[int, Callable[[int, int, int], None]] = {}
_listener_lock = threading.Lock()


def _progress_cb(token, it, finished, succ) -> None:  # noqa: ANN001
    with _listener_lock:
        fn = _listeners.get(int(token))
    if fn is not None:
        fn(int(it), int(finished), int(succ))


def frame_tag_counts(semantic: jax.Array) -> jax.Array:
    """[N_TAGS] int32 pixels per category id, then per room id, of one semantic frame [H, W, 3]."""
    cat = semantic[..., 1]
    reg = semantic[..., 2]
    c = jnp.sum((cat[..., None] == jnp.arange(NCAT, dtype=cat.dtype)).astype(jnp.int32), axis=(0, 1))
    r = jnp.sum((reg[..., None] == jnp.arange(MAX_ROOMS, dtype=reg.dtype)).astype(jnp.int32), axis=(0, 1))
    return jnp.concatenate([c, r])


def depth_stats(depth: jax.Array) -> jax.Array:
    """[4] min, max, mean, mean of squares of one depth frame [H, W]."""
    return jnp.stack([jnp.min(depth), jnp.max(depth), jnp.mean(depth), jnp.mean(depth * depth)])


def tag_dtype(cfg: DatasetConfig):  # noqa: ANN201
    cam = cfg.nav.camera
    return jnp.uint16 if cam.width * cam.height <= 65535 else jnp.int32


RENDER_RAYS_PER_CHUNK = 1 << 22  # cameras are rendered in chunks of about this many rays (live memory)


def render_chunk(b: int, cam: C.CameraConfig) -> int:
    """Cameras per render chunk: a power of two near RENDER_RAYS_PER_CHUNK rays dividing ``b``."""
    rc = 1 << max(0, (RENDER_RAYS_PER_CHUNK // (cam.width * cam.height)).bit_length() - 1)
    rc = min(rc, b)
    while b % rc:
        rc -= 1
    return max(rc, 1)


def _observe_chunked(scenes: SceneArrays, cp: jax.Array, cq: jax.Array, cam: C.CameraConfig, tdt, img: bool):  # noqa: ANN001
    """Per camera [B]: tag counts, depth statistics (and the frames when ``img``), rendered in
    chunks (``lax.map``) so only one chunk's frames and ray intermediates are live at a time."""
    b = cp.shape[0]
    rc = render_chunk(b, cam)

    def one(args):
        fr = render.render_batch(*args, cam)
        out = {"tags": jnp.minimum(jax.vmap(frame_tag_counts)(fr.semantic), jnp.iinfo(tdt).max).astype(tdt),
               "depth_stats": jax.vmap(depth_stats)(fr.depth)}
        if img:
            out.update(rgb=fr.rgb, depth=fr.depth, semantic=fr.semantic.astype(jnp.int16))
        return out

    xs = jax.tree.map(lambda x: x.reshape(b // rc, rc, *x.shape[1:]), (scenes, cp, cq))
    out = jax.lax.map(one, xs)
    return jax.tree.map(lambda x: x.reshape(b, *x.shape[2:]), out)


def _strip(s: nav.NavState) -> nav.NavState:
    """One env's state without its fields (gathered from the table when needed) and frame (the
    rollout renders itself), so the loop carries neither. The env's reset and step are called
    with ``with_frame=False`` (their frame, dropped here, was dead code XLA removed: the compiled
    rollout is the same, and its trace ~1/3 shorter on the CPU)."""
    return s._replace(fields=jnp.zeros((0,), jnp.float32), frame=nav.blank_frame())


_ROLLOUTS: dict[tuple, tuple[physics.World, Callable]] = {}


class Need(NamedTuple):
    """The rollout's stopping rule, run-time values (so one compiled rollout serves every
    ``need`` and both values of ``keep_failures``): stop handing out attempts once ``count``
    finished attempts would be kept."""

    count: jax.Array  # [] int32 kept attempts wanted, 1 .. Q
    keep_failures: jax.Array  # [] bool: failed attempts are kept too (``DatasetConfig.keep_failures``)


def need_arg(cfg: DatasetConfig, need: int | None) -> Need:
    """The rollout's ``need`` argument: ``need`` clipped to [1, Q], Q (the whole chunk) if None,
    with ``cfg.keep_failures``."""
    q = cfg.attempts_per_chunk
    return Need(jnp.int32(q if need is None else min(max(int(need), 1), q)), jnp.bool_(cfg.keep_failures))


def kept_count(cfg: DatasetConfig, outcome: Outcome) -> int:
    """Attempts of a finished rollout that ``Generator.finish`` would keep (before its limit)."""
    oc = jax.device_get(outcome)
    return int(np.sum(np.asarray(oc.finished) & (np.asarray(oc.success) | cfg.keep_failures)))


def rollout_fn(cfg: DatasetConfig, live_progress: bool = False) -> tuple[physics.World, Callable]:
    """(world, jitted rollout) for ``cfg``, cached on everything the rollout depends on."""
    key = (cfg.physics, cfg.nav, cfg.expert, cfg.slots, cfg.attempts_per_chunk, cfg.store_images, cfg.task.task,
           live_progress)
    if key not in _ROLLOUTS:
        world = physics.make_world(cfg.physics)
        _ROLLOUTS[key] = (world, make_rollout(world, cfg, live_progress))
    return _ROLLOUTS[key]


def make_rollout(world: physics.World, cfg: DatasetConfig, live_progress: bool = False):
    """A jitted ``rollout(policy, tables, attempts, token, need) -> RolloutOut`` for one chunk.

    Slots B = ``cfg.slots``, attempts Q = ``cfg.attempts_per_chunk``, observations per attempt
    T + 1 = ``cfg.max_decisions + 1``; tables and attempts are arguments (any pool size).
    ``need`` (:class:`Need`, run-time values from :func:`need_arg`): once ``need.count`` attempts
    have finished and would be kept (successes, or all with ``need.keep_failures``), no further
    attempt is handed out; the ones running finish. Attempts are handed out in order, so the
    first ``need.count`` kept attempts are the same as with the whole chunk run (the last chunk
    of a dataset then runs only what it needs).
    ``live_progress``: report (iterations, finished, successes) to the chunk's listener every 8
    loop iterations through a host callback (JAX never caches programs with host callbacks on
    disk, so it is off for short CPU runs).
    """
    ncfg, ecfg = cfg.nav, cfg.expert
    geo, cam = ncfg.geodesic, ncfg.camera
    b, q_n, t_n = cfg.slots, cfg.attempts_per_chunk, cfg.max_decisions
    lh = cfg.long_horizon
    tdt = tag_dtype(cfg)
    max_it = (-(-q_n // b)) * (t_n + 1) + 2

    reset_env = nav.NavEnv(world, None, ncfg)  # reset does not use the policy

    @sim_jit
    def reset_slots_jit(tables: Tables, att: AttemptArrays, qis: jax.Array) -> nav.NavState:
        """Stripped NavStates [B] of attempts ``qis`` [B] (jitted: traced once, called twice)."""

        def reset_one(qi):
            h = att.house[qi]
            scene = jax.tree.map(lambda x: x[h], tables.scenes)
            fields = tables.fields[att.rows[qi]]  # [NS, G, G]
            return _strip(nav.reset(reset_env, scene, fields, att.n_subtasks[qi], att.start[qi], with_frame=False))

        return jax.vmap(reset_one)(qis)

    def rollout(policy: loco_policy.PolicyParams, tables: Tables, att: AttemptArrays, token: jax.Array,
                need: Need) -> RolloutOut:
        env = nav.NavEnv(world, policy, ncfg)

        def reset_slots(qis):
            return reset_slots_jit(tables, att, qis)

        slot0 = jnp.where(jnp.arange(b) < q_n, jnp.arange(b), -1).astype(jnp.int32)
        q0 = jnp.clip(slot0, 0, q_n - 1)
        st = reset_slots(q0)
        st = st._replace(done=st.done | (slot0 < 0))

        def zeros(shape, dtype, fill=0):
            return jnp.full((q_n, t_n + 1, *shape), fill, dtype)

        img = cfg.store_images
        rec = Records(
            robot_pos=zeros((3,), jnp.float32), robot_quat=zeros((4,), jnp.float32),
            camera_pos=zeros((3,), jnp.float32), camera_quat=zeros((4,), jnp.float32),
            geodesic=zeros((), jnp.float32), subtask=zeros((), jnp.int8), room=zeros((), jnp.int8, -1),
            action=zeros((), jnp.int8, -1), collided=zeros((), bool), depth_stats=zeros((4,), jnp.float32),
            tags=zeros((N_TAGS,), tdt),
            rgb=zeros((cam.height, cam.width, 3), jnp.uint8) if img else None,
            depth=zeros((cam.height, cam.width), jnp.float32) if img else None,
            semantic=zeros((cam.height, cam.width, 3), jnp.int16) if img else None)
        ms = nav.MAX_SUBTASKS
        out = Outcome(
            finished=jnp.zeros(q_n, bool), success=jnp.zeros(q_n, bool), fell=jnp.zeros(q_n, bool),
            n_actions=jnp.zeros(q_n, jnp.int32), control_steps=jnp.zeros(q_n, jnp.int32),
            path_length=jnp.zeros(q_n, jnp.float32), collisions=jnp.zeros(q_n, jnp.int32),
            subtask_success=jnp.zeros((q_n, ms), bool), subtask_ne=jnp.full((q_n, ms), jnp.inf, jnp.float32))
        carry = _Carry(state=st, slot=slot0, house=att.house[q0], rows=att.rows[q0],
                       t=jnp.zeros(b, jnp.int32), next=jnp.int32(min(b, q_n)), it=jnp.int32(0),
                       busy=jnp.int32(0), rec=rec, out=out)

        def cond(c: _Carry):
            return jnp.any(c.slot >= 0) & (c.it < max_it)

        def body(c: _Carry) -> _Carry:
            s = c.state
            live = c.slot >= 0
            qpos = s.data.qpos  # [B, nq]
            # 1. observe: camera pose -> frame; record the observation at (slot, t)
            cp, cq = jax.vmap(lambda p, r: camera.camera_pose(p, r, cam.mount))(qpos[:, :3], qpos[:, 3:7])
            cp, cq = jax.lax.optimization_barrier((cp, cq))  # the render sees exactly the stored pose
            obs = _observe_chunked(s.scene, cp, cq, cam, tdt, img)
            qi = jnp.where(live, c.slot, q_n)  # out of range -> dropped
            t = c.t

            def put(buf, val):
                return buf.at[qi, t].set(val.astype(buf.dtype), mode="drop")

            room = jax.vmap(lambda sc, x, y: render.room_at(sc, x, y))(s.scene, qpos[:, 0], qpos[:, 1])
            r = c.rec
            r = r._replace(
                robot_pos=put(r.robot_pos, qpos[:, :3]), robot_quat=put(r.robot_quat, qpos[:, 3:7]),
                camera_pos=put(r.camera_pos, cp), camera_quat=put(r.camera_quat, cq),
                geodesic=put(r.geodesic, s.distance), subtask=put(r.subtask, s.subtask),
                room=put(r.room, room),
                depth_stats=put(r.depth_stats, obs["depth_stats"]), tags=put(r.tags, obs["tags"]))
            if img:
                r = r._replace(rgb=put(r.rgb, obs["rgb"]), depth=put(r.depth, obs["depth"]),
                               semantic=put(r.semantic, obs["semantic"]))
            # 2. episodes that ended (their last observation is recorded now)
            finished = live & (s.done | (t >= t_n))
            qf = jnp.where(finished, c.slot, q_n)

            def fin(buf, val):
                return buf.at[qf].set(val.astype(buf.dtype), mode="drop")

            o = c.out
            o = Outcome(
                finished=fin(o.finished, jnp.ones(b, bool)), success=fin(o.success, s.success),
                fell=fin(o.fell, s.fell), n_actions=fin(o.n_actions, t),
                control_steps=fin(o.control_steps, s.control_steps), path_length=fin(o.path_length, s.path_length),
                collisions=fin(o.collisions, s.collisions), subtask_success=fin(o.subtask_success, s.subtask_success),
                subtask_ne=fin(o.subtask_ne, s.subtask_ne))
            # 3. the expert acts on the current subtask's field; every env steps (done ones are frozen)
            stepping = live & ~finished
            rows_now = jnp.take_along_axis(c.rows, s.subtask[:, None].astype(jnp.int32), axis=1)[:, 0]
            field = tables.fields[rows_now]  # [B, G, G]
            free = tables.free[c.house]  # [B, G, G]

            def act_one(f, fr, origin, qp):
                return E.expert_action(f, geodesic.Grid(fr, origin), qp[:3], qp[3:7], ecfg, geo, with_stop=lh)

            act = jax.vmap(act_one)(field, free, s.grid_origin, qpos)
            qs = jnp.where(stepping, c.slot, q_n)
            full = s._replace(fields=tables.fields[c.rows])  # [B, NS, G, G]
            new = jax.vmap(lambda st_, a: _strip(nav.step(env, st_, a, with_frame=False)))(full, act)
            r = r._replace(action=r.action.at[qs, t].set(act.astype(jnp.int8), mode="drop"),
                           collided=r.collided.at[qs, t].set(new.collisions > s.collisions, mode="drop"))
            t = t + stepping.astype(jnp.int32)
            # 4. hand the chunk's next attempts to the slots that finished (auto-reset), unless
            #    ``need`` kept attempts have finished already
            kept = o.finished & (o.success | need.keep_failures)  # [Q]
            open_ = jnp.sum(kept.astype(jnp.int32)) < need.count
            rank = jnp.cumsum(finished.astype(jnp.int32)) - 1
            nq = c.next + rank
            assign = finished & (nq < q_n) & open_
            slot = jnp.where(assign, nq, jnp.where(finished, -1, c.slot))
            nxt = jnp.where(open_, jnp.minimum(c.next + jnp.sum(finished.astype(jnp.int32)), q_n), c.next)

            def do_reset(args):
                st_, house, rows = args
                qq = jnp.clip(nq, 0, q_n - 1)
                fresh = reset_slots(qq)

                def pick(a, bb):
                    m = assign.reshape(assign.shape + (1,) * (a.ndim - 1))
                    return jnp.where(m, a, bb)

                return (jax.tree.map(pick, fresh, st_), jnp.where(assign, att.house[qq], house),
                        jnp.where(assign[:, None], att.rows[qq], rows))

            new, house, rows = jax.lax.cond(jnp.any(assign), do_reset, lambda a: a, (new, c.house, c.rows))
            t = jnp.where(assign, 0, t)
            it = c.it + 1
            if live_progress:
                jax.lax.cond(it % 8 == 0, lambda: jax.debug.callback(
                    _progress_cb, token, it, jnp.sum(o.finished.astype(jnp.int32)),
                    jnp.sum((o.finished & o.success).astype(jnp.int32))), lambda: None)
            return _Carry(state=new, slot=slot, house=house, rows=rows, t=t, next=nxt, it=it,
                          busy=c.busy + jnp.sum(stepping.astype(jnp.int32)), rec=r, out=o)

        c = jax.lax.while_loop(cond, body, carry)
        return RolloutOut(records=c.rec, outcome=c.out, iterations=c.it, busy=c.busy, handed=c.next)

    return sim_jit(rollout)


# ---------------------------------------------------------------------------------------------
# Host post-processing: instructions, tokens, episodes
# ---------------------------------------------------------------------------------------------


def tags_from_counts(counts: np.ndarray, region_names: Sequence[str]) -> Counter:
    """``instructions.frame_tags`` from one frame's [N_TAGS] pixel counts (same tags, same pixels)."""
    tags: Counter = Counter()
    for c in range(NCAT):
        n = int(counts[c])
        if c not in I.DROPPED and n >= I.MIN_PIXELS:
            tags[CATEGORY_NAMES[c]] += n
    for r in range(min(len(region_names), MAX_ROOMS)):
        n = int(counts[NCAT + r])
        if n >= I.MIN_PIXELS:
            tags[region_names[r]] += n
    return tags


def segment_tags_from_counts(counts: np.ndarray, segments: Sequence[Segment], region_names: Sequence[str],
                             top_k: int = I.TOP_K) -> list[list[str]]:
    """``instructions.segment_tags`` from per-frame counts [T, N_TAGS] (frame t: after action t)."""
    per_frame = [tags_from_counts(f, region_names) for f in counts]
    out = []
    for s in segments:
        frames: Counter = Counter()
        pixels: Counter = Counter()
        for t in range(s.start, min(s.end + 1, len(per_frame))):
            for tag, n in per_frame[t].items():
                frames[tag] += 1
                pixels[tag] += n
        out.append(sorted(frames, key=lambda k: (-frames[k], -pixels[k], k))[:top_k])
    return out


def _target(house: House, obj: int) -> I.Target:
    o = house.objects[obj]
    rgb = tuple(float(v) for v in o.parts[0].rgb) if o.parts else None
    return I.Target(o.category, house.rooms[o.room].name, rgb)


def _room_name(house: House, room: int, fallback: str) -> str:
    return house.rooms[room].name if 0 <= room < len(house.rooms) else fallback


def write_instructions(house: House, att: Attempt, actions: np.ndarray, subtask: np.ndarray, room: np.ndarray,
                       tags: np.ndarray, rng: np.random.Generator, writer: I.InstructionWriter,
                       long_horizon: bool) -> dict[str, Any]:
    """The step-by-step instruction(s) of one episode. actions [T] expert ids; subtask, room [T+1];
    tags [T+1, N_TAGS] (row t = observation after t actions). Returns meta entries."""
    names = [r.name for r in house.rooms]
    strs = [ACTIONS[int(a)] for a in actions]
    parts = []
    groups = [(0, np.arange(len(actions)))]
    if long_horizon:
        groups = [(k, np.nonzero(subtask[: len(actions)] == k)[0]) for k in range(len(att.targets))]
    for k, idx in groups:
        if len(idx) == 0:
            parts.append({"subtask": int(k), "instruction": "", "segments": [], "tags": []})
            continue
        seg_actions = [strs[i] for i in idx]
        segs = split_trajectory(seg_actions)
        seg_tags = segment_tags_from_counts(tags[idx + 1], segs, names)
        target = _target(house, att.targets[k])
        start_region = _room_name(house, int(room[idx[0]]), target.region)
        text = writer.write(segs, seg_tags, start_region, target, rng)
        parts.append({"subtask": int(k), "instruction": text, "first_step": int(idx[0]),
                      "segments": [[s.start, s.end, s.label] for s in segs], "tags": seg_tags})
    if long_horizon:
        return {"instruction": att.task.instruction, "sub_instructions": [p["instruction"] for p in parts],
                "segments": [p["segments"] for p in parts], "tags": [p["tags"] for p in parts]}
    p = parts[0]
    return {"instruction": p["instruction"], "sub_instructions": [], "segments": [p["segments"]], "tags": [p["tags"]]}


def task_meta(pool: Pool, att: Attempt) -> dict[str, Any]:
    house = pool.houses[att.house]
    t = att.task
    objs = [house.objects[i] for i in att.targets]
    meta = {
        "task": "long_horizon" if isinstance(t, LongHorizonTask) else "r2r",
        "house_seed": int(house.seed), "house_objects": len(house.objects), "house_rooms": len(house.rooms),
        "target_names": [o.name for o in objs], "target_categories": [o.category for o in objs],
        "target_regions": [house.rooms[o.room].name for o in objs],
        "target_positions": [[float(v) for v in o.center] for o in objs],
    }
    if isinstance(t, LongHorizonTask):
        meta.update(subtasks=[list(s) for s in t.subtasks], kind=t.kind)
    else:
        meta.update(subtasks=[["Move_to", t.goal_name]], kind="r2r")
    return meta


# ---------------------------------------------------------------------------------------------
# Vocab
# ---------------------------------------------------------------------------------------------


def vocab_corpus() -> list[str]:
    """A fixed corpus of every word the template writer and the task sampler can produce (the
    vocab is then the same for every dataset; unknown words still split into characters)."""
    from vln_jax.config import ROOM_TYPES
    from vln_jax.nav.instructions import _COLOURS, TemplateWriter

    words = [c.replace("_", " ") for c in CATEGORY_NAMES] + [r.replace("_", " ") for r in ROOM_TYPES]
    lines = []
    w = TemplateWriter
    for tmpl in (*w.FORWARD_T, *w.THROUGH_T, *w.TURN_T, *w.TURN_BARE_T, *w.START_T, *w.END_T):
        for x in words:
            lines.append(tmpl.format(o=x, r=x, d="left", c="red ").capitalize())
            lines.append(tmpl.format(o=x, r=x, d="right", c="").capitalize())
    lines += [f"{c} {x}" for c in _COLOURS for x in words]
    lines += [f"Take the {a} in the {b} to the {a} in the {b}, then go to the {a} in the {b}. walk forward, and"
              for a in words for b in words[:: max(1, len(words) // 8)]]
    return lines


def ensure_vocab(out: str, vocab: str | None) -> str:
    """Path of the dataset's vocab.txt: a copy of ``vocab`` or one trained on :func:`vocab_corpus`."""
    from vln_jax.model.tokenizer import train_vocab

    path = os.path.join(out, S.VOCAB)
    if os.path.exists(path):
        return path
    if vocab:
        S.copy_file(vocab, path)
    else:
        train_vocab(vocab_corpus(), 8000, path)
    return path


# ---------------------------------------------------------------------------------------------
# The generator
# ---------------------------------------------------------------------------------------------


def standing_policy(hidden: int = 8) -> loco_policy.PolicyParams:
    """All-zero weights: joint targets stay at home (the robot stands). For tests and smoke runs."""
    z = lambda *s: jnp.zeros(s, jnp.float32)
    return loco_policy.PolicyParams(z(45), jnp.ones(45, jnp.float32), (z(45, hidden), z(hidden, 24)), (z(hidden), z(24)))


class Generator:
    """Chunks -> episodes. ``chunk_inputs``/``launch`` /``finish`` are separate so callers can
    overlap host work with the device (see :func:`generate` and ``bench/dataset.py``)."""

    def __init__(self, cfg: DatasetConfig, policy: loco_policy.PolicyParams, pool: Pool | None = None,
                 writer: I.InstructionWriter | None = None, tokenizer: Any = None,
                 log: Callable[[str], None] | None = None, live_progress: bool | None = None):
        self.cfg = cfg
        if live_progress is None:
            live_progress = jax.default_backend() != "cpu"
        check_request(cfg)
        self.pool = pool if pool is not None else build_pool(cfg, log)
        self.writer = writer or I.TemplateWriter()
        self.tokenizer = tokenizer
        self.policy = policy
        self.world, self._rollout = rollout_fn(cfg, live_progress)
        self.tables = Tables(jax.tree.map(jnp.asarray, self.pool.scenes), jnp.asarray(self.pool.free),
                             jnp.asarray(self.pool.fields))
        self.token = id(self) & 0x7FFFFFFF

    def chunk_inputs(self, k: int) -> tuple[list[Attempt], AttemptArrays]:
        q = self.cfg.attempts_per_chunk
        atts = [sample_attempt(self.pool, self.cfg, k * q + i) for i in range(q)]
        return atts, attempt_arrays(self.pool, self.cfg, atts)

    def launch(self, arrays: AttemptArrays, need: int | None = None) -> RolloutOut:
        """Start the chunk's rollout; ``need``: stop handing out attempts once this many would be
        kept (default: run the whole chunk). See :func:`make_rollout`."""
        return self._rollout(self.policy, self.tables, jax.tree.map(jnp.asarray, arrays), jnp.int32(self.token),
                             need_arg(self.cfg, need))

    def listen(self, fn: Callable[[int, int, int], None] | None) -> None:
        with _listener_lock:
            if fn is None:
                _listeners.pop(self.token, None)
            else:
                _listeners[self.token] = fn

    def finish(self, atts: Sequence[Attempt], out: RolloutOut, first_index: int, limit: int) -> tuple[list[S.Episode], dict]:
        """Host: the kept episodes of a finished chunk (at most ``limit``), numbered from
        ``first_index``; and the chunk's counts (attempts run, successes, timings)."""
        t0 = time.perf_counter()
        host = jax.device_get(out)
        t_get = time.perf_counter() - t0
        rec, cfg = host.records, self.cfg
        h = int(host.handed)  # attempts 0 .. h-1 ran
        oc = jax.tree.map(lambda x: np.asarray(x)[:h], host.outcome)  # [h, ...]
        if not np.all(oc.finished) or np.any(np.asarray(host.outcome.finished)[h:]):
            raise RuntimeError(f"rollout ended with {int(np.sum(~oc.finished))} unfinished attempts of {h} run "
                               f"(iterations {int(host.iterations)}): a bug in the rollout loop")
        success = oc.success
        keep = np.nonzero(success | cfg.keep_failures)[0][:limit]
        eps, texts = [], []
        for j, qi in enumerate(keep):
            att = atts[qi]
            house = self.pool.houses[att.house]
            n = int(oc.n_actions[qi])
            steps = {
                "robot_pos": rec.robot_pos[qi, : n + 1], "robot_quat": rec.robot_quat[qi, : n + 1],
                "camera_pos": rec.camera_pos[qi, : n + 1], "camera_quat": rec.camera_quat[qi, : n + 1],
                "geodesic": rec.geodesic[qi, : n + 1], "subtask": rec.subtask[qi, : n + 1],
                "room": rec.room[qi, : n + 1], "action": rec.action[qi, : n + 1],
                "collided": rec.collided[qi, : n + 1], "depth_stats": rec.depth_stats[qi, : n + 1],
            }
            rng = np.random.default_rng([cfg.seed, att.attempt, 0x1257])
            meta = task_meta(self.pool, att)
            meta["start_region"] = _room_name(house, int(steps["room"][0]), "")
            meta.update(write_instructions(house, att, steps["action"][:n], steps["subtask"], steps["room"],
                                           rec.tags[qi, : n + 1], rng, self.writer, cfg.long_horizon))
            ms = nav.MAX_SUBTASKS
            tg = list(att.targets) + [-1] * (ms - len(att.targets))
            gd = list(att.gt_distances) + [0.0] * (ms - len(att.gt_distances))
            fields = {
                "attempt": np.int64(att.attempt), "house_seed": np.int64(house.seed),
                "start": np.asarray(att.task.start, np.float32), "n_subtasks": np.int8(len(att.targets)),
                "targets": np.asarray(tg, np.int32), "gt_distances": np.asarray(gd, np.float32),
                "success": np.bool_(oc.success[qi]), "fell": np.bool_(oc.fell[qi]),
                "control_steps": np.int32(oc.control_steps[qi]), "path_length": np.float32(oc.path_length[qi]),
                "collisions": np.int32(oc.collisions[qi]), "subtask_success": oc.subtask_success[qi],
                "subtask_ne": oc.subtask_ne[qi],
            }
            images = None
            if cfg.store_images:
                images = {"rgb": rec.rgb[qi, : n + 1], "depth": rec.depth[qi, : n + 1],
                          "semantic": rec.semantic[qi, : n + 1]}
            eps.append(S.Episode(first_index + j, fields, steps, meta, images))
            texts.append([meta["instruction"], *meta["sub_instructions"]])
        self._tokenize(eps, texts)
        failed = ~success
        fell = failed & np.asarray(oc.fell)
        timeout = failed & ~fell & (np.asarray(oc.control_steps) >= cfg.nav.max_control_steps)
        # [h] geodesic metres left at the attempt's last observation (to its current subtask's goal)
        ne = np.asarray(rec.geodesic)[np.arange(len(success)), np.asarray(oc.n_actions)]
        stats = {"attempts": h, "successes": int(np.sum(success)), "kept": len(eps),
                 # why the failed attempts failed: fell, ran out of control steps, or ended otherwise
                 # (long-horizon: a stop too far from the target)
                 "failures": {"fell": int(np.sum(fell)), "timeout": int(np.sum(timeout)),
                              "other": int(np.sum(failed & ~fell & ~timeout))},
                 "failed_distance_left_m": [round(float(x), 2) for x in ne[failed]],
                 "iterations": int(host.iterations),
                 "utilisation": float(host.busy) / max(1, int(host.iterations) * cfg.slots),
                 "device_get_s": t_get, "host_s": time.perf_counter() - t0}
        return eps, stats

    def _tokenize(self, eps: list[S.Episode], texts: list[list[str]]) -> None:
        k, ln = self.cfg.token_rows, self.cfg.max_len
        for e, tx in zip(eps, texts):
            ids = np.zeros((k, ln), np.int32)
            mask = np.zeros((k, ln), bool)
            rows = [(i, t) for i, t in enumerate(tx[:k]) if t.strip()]
            if self.tokenizer is not None and rows:
                enc = self.tokenizer.encode_batch([t for _, t in rows], max_len=ln)
                for (i, _), a, m in zip(rows, enc.ids, enc.mask):
                    ids[i], mask[i] = a, m
            e.fields["tokens"], e.fields["token_mask"] = ids, mask


# ---------------------------------------------------------------------------------------------
# The resumable run
# ---------------------------------------------------------------------------------------------


def shard_name(k: int) -> str:
    return f"shard_{k:05d}.npz"


def check_out_dir(out: str, cfg: DatasetConfig) -> S.Manifest | None:
    """The existing manifest of ``out`` if it holds this same dataset (resume), None if ``out``
    is new or empty; raises DatasetError if it holds a different dataset or foreign files."""
    if not os.path.exists(out):
        return None
    if not os.path.isdir(out):
        raise S.DatasetError(f"--out {out}: exists and is not a folder")
    if os.path.exists(S.manifest_path(out)):
        m = S.load_manifest(out)
        mine = config_dict(cfg)
        saved, now = comparable_config(m.config), comparable_config(mine)
        if S.config_hash(saved) != S.config_hash(now):
            diff = diff_configs(saved, now)
            raise S.DatasetError(
                f"--out {out} holds a different dataset (config differs: {'; '.join(diff[:6]) or 'format'}); "
                f"use another --out or delete it")
        return m
    names = [n for n in os.listdir(out) if not n.startswith(".")]
    if names:
        raise S.DatasetError(f"--out {out} holds files but no {S.MANIFEST} ({sorted(names)[:5]}): not a dataset "
                             f"folder this runner wrote; use another --out")
    return None



def open_manifest(out: str, cfg: DatasetConfig, existing: S.Manifest | None,
                  vocab: str | None) -> tuple[S.Manifest, str]:
    """(manifest, vocab path) of the dataset in ``out``: leftovers of a killed run removed
    (``*.tmp``, shards written but never committed), the vocab made or checked, a new manifest
    and ``config.json`` written when ``existing`` is None."""
    for n in os.listdir(out):  # leftovers of a killed run
        if n.endswith(".tmp"):
            os.remove(os.path.join(out, n))
    vocab_path = ensure_vocab(out, vocab)
    vsha = S.sha256_file(vocab_path)
    cdict = config_dict(cfg)
    if existing is None:
        m = S.Manifest(cdict, S.config_hash(cdict), vsha)
        S.write_json(os.path.join(out, S.CONFIG), cdict)
        S.save_manifest(out, m)
    else:
        m = existing
        if m.vocab_sha256 != vsha:
            raise S.DatasetError(f"{out}: vocab.txt changed since the dataset was started (sha256 mismatch)")
    listed = {s.file for s in m.shards}
    for n in os.listdir(out):  # a shard written but not committed before a kill: redone by the caller
        if n.startswith("shard_") and n.endswith(".npz") and n not in listed:
            os.remove(os.path.join(out, n))
    return m, vocab_path


def commit_shard(out: str, m: S.Manifest, cfg: DatasetConfig, name: str, chunk: int,
                 eps: list, st: dict[str, Any]) -> None:
    """Write chunk ``chunk``'s episodes as shard ``name`` (none when no episode was kept) and
    commit it to the manifest. A first chunk without a single success fails loudly."""
    if not eps and st["successes"] == 0 and not cfg.keep_failures and not m.shards:
        raise RuntimeError(
            f"no expert episode succeeded in the first chunk of {st['attempts']} attempts: is the "
            f"locomotion policy walking? (dataset.policy_sha256={cfg.policy_sha256[:12]})")
    if eps:
        digest, size = S.write_shard(os.path.join(out, name), eps)
    else:
        name, digest, size = "", "", 0
    m.shards.append(S.ShardInfo(name, chunk, st["attempts"], st["successes"], len(eps), digest, size))
    S.save_manifest(out, m)

def generate(cfg: DatasetConfig, out: str, policy: loco_policy.PolicyParams, *, max_shards: int | None = None,
             progress: bool = True, writer: I.InstructionWriter | None = None, vocab: str | None = None,
             log: Callable[[str], None] = print, pool: Pool | None = None) -> S.Manifest:
    """Generate (or resume) the dataset ``cfg`` into ``out``. ``max_shards``: stop after this
    many shards in total (simulates a kill; rerun to resume). Returns the manifest."""
    from vln_jax.model.tokenizer import Tokenizer

    existing = check_out_dir(out, cfg)  # a different dataset fails before any work
    check_request(cfg)
    if existing is not None and existing.complete:
        bad = [s.file for s in existing.shards if not _shard_ok(out, s)]
        if not bad:
            log(f"{out}: complete ({existing.episodes} episodes), nothing to do")
            return existing
    pool = pool or build_pool(cfg, log)
    os.makedirs(out, exist_ok=True)
    m, vocab_path = open_manifest(out, cfg, existing, vocab)
    gen = Generator(cfg, policy, pool, writer, Tokenizer.from_vocab(vocab_path), log)
    # shards already committed but now corrupt are regenerated (chunks are pure functions of k)
    redo = [i for i, s in enumerate(m.shards) if not _shard_ok(out, s, log)]
    n_total = cfg.episodes
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, initial=m.episodes, unit="ep", dynamic_ncols=True, smoothing=0.1)
    state = {"base_att": m.attempts, "base_succ": m.successes}

    def on_progress(it, finished, succ):  # called from the device loop every 8 iterations
        if bar is not None:
            a, s_ = state["base_att"] + finished, state["base_succ"] + succ
            bar.set_postfix_str(f"success {s_ / max(a, 1):.1%} ({a} attempts)", refresh=True)

    gen.listen(on_progress)
    run_log = os.path.join(out, "run_log.jsonl")
    try:
        for i in redo:
            info = m.shards[i]
            first = sum(s.episodes for s in m.shards[:i])
            atts, arr = gen.chunk_inputs(info.chunk)
            eps, st = gen.finish(atts, gen.launch(arr, info.episodes), first, info.episodes)
            digest, size = S.write_shard(os.path.join(out, info.file), eps)
            if digest != info.sha256:
                raise S.DatasetError(f"{info.file}: regenerated shard differs from the manifest's (sha256 "
                                     f"{digest[:12]} != {info.sha256[:12]}): the run is not deterministic here")
            log(f"regenerated {info.file} ({info.episodes} episodes)")
        k = len(m.shards)
        max_att = int(cfg.max_attempt_factor * n_total) + cfg.attempts_per_chunk
        pending = None
        t_start = time.perf_counter()
        while m.episodes < n_total and (max_shards is None or len(m.shards) < max_shards):
            if m.attempts >= max_att:
                raise RuntimeError(
                    f"expert success rate {m.successes / max(m.attempts, 1):.1%} over {m.attempts} attempts: "
                    f"{m.episodes}/{n_total} episodes after dataset.max_attempt_factor={cfg.max_attempt_factor} x "
                    f"episodes attempts; is the locomotion policy walking?")
            if pending is None:
                atts, arr = gen.chunk_inputs(k)
                pending = (k, atts, gen.launch(arr, n_total - m.episodes))
            kk, atts, dev = pending
            # host work for the next chunk overlaps this chunk's rollout (skipped when this chunk
            # is expected to finish the dataset or reach max_shards)
            rate = m.successes / m.attempts if m.attempts else 1.0
            expect = len(atts) if cfg.keep_failures else rate * len(atts)
            want_next = (max_shards is None or len(m.shards) + 1 < max_shards) and m.episodes + expect < n_total
            nxt = gen.chunk_inputs(kk + 1) if want_next else None
            jax.block_until_ready(dev)
            if nxt is not None:  # it needs at most what this chunk leaves to find
                left = n_total - m.episodes
                pending = (kk + 1, nxt[0], gen.launch(nxt[1], left - min(kept_count(cfg, dev.outcome), left)))
            else:
                pending = None
            eps, st = gen.finish(atts, dev, m.episodes, n_total - m.episodes)
            commit_shard(out, m, cfg, shard_name(kk), kk, eps, st)
            state["base_att"], state["base_succ"] = m.attempts, m.successes
            with open(run_log, "a") as f:
                f.write(json.dumps({"chunk": kk, **st, "elapsed_s": time.perf_counter() - t_start}) + "\n")
            if bar is not None:
                bar.update(len(eps))
                bar.set_postfix_str(f"success {m.successes / max(m.attempts, 1):.1%} ({m.attempts} attempts)")
            k = kk + 1
        if pending is not None:
            jax.block_until_ready(pending[2])  # an uncommitted look-ahead chunk (max_shards): dropped
    finally:
        gen.listen(None)
        if bar is not None:
            bar.close()
    if m.episodes >= n_total:
        m.complete = True
        S.save_manifest(out, m)
    return m


def _shard_ok(out: str, info: S.ShardInfo, log: Callable[[str], None] | None = None) -> bool:
    if not info.file:  # a chunk with no kept episode has no file
        return True
    p = os.path.join(out, info.file)
    ok = os.path.isfile(p) and os.path.getsize(p) == info.bytes and S.sha256_file(p) == info.sha256
    if not ok and log:
        log(f"shard {info.file}: missing, truncated or corrupt (sha256 mismatch): regenerating it")
    return ok
