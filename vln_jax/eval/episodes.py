"""Evaluation episodes from a native dataset (``vln_jax.data.shards``) as closed-loop inputs.

:func:`read_split` reads a dataset folder's manifest and episodes (no images) and keeps the
first ``n``; :func:`build_houses` rebuilds the houses those episodes use from their seeds with
the generator's own code (``generate_house`` + ``generate._house_fields``, the two calls of
``generate.build_pool``), so the occupancy grids and the per-object geodesic fields are exactly
those the dataset was generated with; :class:`Tables` holds them on the device once and
:func:`gather` turns a batch of episode indices into :class:`closed_loop.EpisodeInputs` (house,
free grid, one field per navigation subtask, start, tokens) inside jit.

Only the fields of objects some episode targets are kept (``[F, G, G]``, F distinct
(house, object) pairs), not every object of every house.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.config import GeodesicConfig
from vln_jax.data import generate as G
from vln_jax.data import shards as S
from vln_jax.eval.closed_loop import EpisodeInputs
from vln_jax.world import geodesic
from vln_jax.world.scene import House, generate_house
from vln_jax.world.scene_arrays import SceneArrays, stack


class EvalError(ValueError):
    """A request the evaluation cannot serve (bad split, empty split, mismatched checkpoint)."""


@dataclass
class Split:
    root: str
    cfg: G.DatasetConfig  # the dataset's generation config
    manifest: S.Manifest
    episodes: list[S.Episode]  # the first n (no images)
    available: int  # episodes in the dataset
    errors: list[str]  # shards that failed to load (named, with the reason)

    @property
    def house_seeds(self) -> list[int]:
        """Distinct house seeds of the episodes, in order of first use."""
        out: dict[int, None] = {}
        for e in self.episodes:
            out.setdefault(int(e.fields["house_seed"]), None)
        return list(out)


def read_split(root: str, n: int) -> Split:
    """The dataset at ``root`` and its first ``n`` episodes. Raises EvalError for a folder that
    is not a dataset or holds no (loadable) episode."""
    try:
        m = S.load_manifest(root)
    except S.DatasetError as e:
        raise EvalError(f"--data {root}: {e}") from None
    cfg = G.config_from_dict(m.config)
    eps, errors = S.load_dataset(root, images=False)
    if not eps:
        why = f" ({len(errors)} shards failed to load: {errors[0]})" if errors else ""
        raise EvalError(f"--data {root}: the split is empty: the dataset holds no episodes{why}")
    return Split(root, cfg, m, eps[:n], len(eps), errors)


@dataclass
class Houses:
    seeds: list[int]
    houses: list[House]
    scenes: SceneArrays  # numpy, leaves [H, ...]
    free: np.ndarray  # [H, G, G] bool
    fields: np.ndarray  # [F, G, G] float32, row rows[(house index, object id)]
    rows: dict[tuple[int, int], int]
    build_s: float = 0.0


def build_houses(cfg: G.DatasetConfig, episodes: Sequence[S.Episode],
                 log: Callable[[str], None] | None = None) -> Houses:
    """The houses and goal fields of ``episodes``, rebuilt exactly as ``generate.build_pool``
    builds them for ``cfg``. Raises EvalError if an episode's house seed is not one of the
    dataset's (``generate.house_seeds(cfg)``)."""
    import time

    t0 = time.perf_counter()
    allowed = set(G.house_seeds(cfg))
    seeds: list[int] = []
    for e in episodes:
        s = int(e.fields["house_seed"])
        if s not in allowed:
            raise EvalError(f"episode {e.index} ({e.shard}): house_seed {s} is not one of the dataset's "
                            f"houses (dataset.seed={cfg.seed}, dataset.houses={cfg.houses}): corrupt dataset?")
        if s not in seeds:
            seeds.append(s)
    targets: dict[int, set[int]] = {s: set() for s in seeds}
    for e in episodes:
        n = int(e.fields["n_subtasks"])
        targets[int(e.fields["house_seed"])].update(int(t) for t in e.fields["targets"][:n])
    geo = cfg.nav.geodesic
    houses, frees, fields, rows = [], [], [], {}
    for h, s in enumerate(seeds):
        house = generate_house(s, cfg.scene, geo)
        free, _, f = G._house_fields(house.to_arrays(), jnp.float32(cfg.task.goal_radius), geo)
        f = np.asarray(f)
        for o in sorted(targets[s]):
            if not 0 <= o < len(house.objects):
                raise EvalError(f"house {s}: target object {o} does not exist ({len(house.objects)} objects): "
                                f"the dataset was generated with another scene config?")
            rows[(h, o)] = len(fields)
            fields.append(f[o])
        houses.append(house)
        frees.append(np.asarray(free))
    out = Houses(seeds, houses, stack([h.to_arrays() for h in houses]), np.stack(frees), np.stack(fields), rows)
    out.build_s = time.perf_counter() - t0
    if log:
        log(f"evaluation houses: {len(seeds)} houses, {len(fields)} goal fields ({out.build_s:.1f} s)")
    return out


class Tables(NamedTuple):
    """Device tables (built once) and per-episode indices (leading axis N)."""

    scenes: SceneArrays  # leaves [H, ...]
    free: jax.Array  # [H, G, G] bool
    fields: jax.Array  # [F, G, G] float32
    house: jax.Array  # [N] int32 index into the house axis
    rows: jax.Array  # [N, NS] int32 field rows per navigation subtask (last one repeated)
    n_subtasks: jax.Array  # [N] int32
    start: jax.Array  # [N, 3] float32 x, y, yaw
    ids: jax.Array  # [N, L] int32 instruction tokens
    lang_mask: jax.Array  # [N, L] bool
    cam_offset: jax.Array | None = None  # [N, 3] float32 camera trunk-frame position (None: the env's mount)


def tables(houses: Houses, episodes: Sequence[S.Episode], field_slots: int, ids: np.ndarray,
           mask: np.ndarray) -> Tables:
    """Device tables for ``episodes`` (ids / mask [N, L] their instruction tokens)."""
    index = {s: h for h, s in enumerate(houses.seeds)}
    n = len(episodes)
    house = np.zeros(n, np.int32)
    rows = np.zeros((n, field_slots), np.int32)
    nsub = np.zeros(n, np.int32)
    start = np.zeros((n, 3), np.float32)
    for i, e in enumerate(episodes):
        h = index[int(e.fields["house_seed"])]
        k = int(e.fields["n_subtasks"])
        t = [int(x) for x in e.fields["targets"][:k]][:field_slots]
        t = t + [t[-1]] * (field_slots - len(t))
        house[i], nsub[i], start[i] = h, k, e.fields["start"]
        rows[i] = [houses.rows[(h, o)] for o in t]
    return Tables(jax.tree.map(jnp.asarray, houses.scenes), jnp.asarray(houses.free), jnp.asarray(houses.fields),
                  jnp.asarray(house), jnp.asarray(rows), jnp.asarray(nsub), jnp.asarray(start),
                  jnp.asarray(ids, jnp.int32), jnp.asarray(mask, bool))


@jax.jit
def gather(t: Tables, idx: jax.Array) -> EpisodeInputs:
    """EpisodeInputs [B] of episodes ``idx`` [B]."""
    h = t.house[idx]
    return EpisodeInputs(
        scene=jax.tree.map(lambda x: x[h], t.scenes), free=t.free[h], fields=t.fields[t.rows[idx]],
        n_subtasks=t.n_subtasks[idx], start=t.start[idx], ids=t.ids[idx], lang_mask=t.lang_mask[idx],
        cam_offset=None if t.cam_offset is None else t.cam_offset[idx])


# How far a rebuilt start distance may be from the recorded one, in grid cells. The occupancy
# grid and goal masks compare float distances with the clearance / goal radius, and a cell centre
# that sits on such a boundary can land on the other side on another platform: the r869 sets,
# generated on an H100 and rebuilt on this CPU, differ in 7% of their starts by one or two
# diagonal-for-straight moves (0.041 or 0.083 m, 0.83 of a 0.1 m cell; NOTES.md, session 33).
# Another scene or grid config moves whole paths, far beyond this.
START_DISTANCE_TOLERANCE_CELLS = 2.0


@functools.partial(jax.jit, static_argnums=1)
def start_distances(t: Tables, geo: GeodesicConfig) -> jax.Array:
    """[N] float32 geodesic metres from each episode's start to its first goal, the value
    ``nav.env.reset`` starts the episode with (the goal field at the start cell)."""
    origins = jax.vmap(lambda s: geodesic.grid_origin(s, geo))(t.scenes)  # [H, 2]
    return jax.vmap(lambda r, h, xy: geodesic.geodesic_distance(t.fields[r], origins[h], xy, geo))(
        t.rows[:, 0], t.house, t.start[:, :2])


def check_start_distances(rebuilt: np.ndarray, episodes: Sequence[S.Episode], geo: GeodesicConfig) -> dict:
    """``{"max_error_m", "mismatched"}`` of the rebuilt start distances ``rebuilt`` [N] against
    the ones the dataset recorded; raises EvalError naming the worst episode when one is off by
    more than ``START_DISTANCE_TOLERANCE_CELLS`` cells (the houses or fields are not the
    generation's), before any rollout."""
    recorded = np.asarray([float(e.steps["geodesic"][0]) for e in episodes], np.float64)  # [N]
    err = np.abs(np.asarray(rebuilt, np.float64) - recorded)  # [N]; inf - inf is nan
    err = np.where(np.isnan(err), np.where(np.isinf(recorded), 0.0, np.inf), err)
    tol = START_DISTANCE_TOLERANCE_CELLS * geo.cell_size
    worst = int(np.argmax(err)) if len(err) else 0
    if len(err) and err[worst] > tol:
        e = episodes[worst]
        raise EvalError(
            f"episode {e.index} ({e.shard}, house {int(e.fields['house_seed'])}): the rebuilt goal field "
            f"gives a start distance of {float(rebuilt[worst]):.3f} m, the dataset recorded "
            f"{recorded[worst]:.3f} m (error {err[worst]:.3f} m > {tol:.3f} m = "
            f"{START_DISTANCE_TOLERANCE_CELLS:g} cells of {geo.cell_size} m; {int((err > tol).sum())} of "
            f"{len(err)} episodes): the dataset was generated by other code or config; regenerate it")
    return {"max_error_m": float(err.max()) if len(err) else 0.0, "mismatched": int((err > 1e-4).sum())}


def batches(n: int, b: int) -> list[tuple[np.ndarray, int]]:
    """(indices [b], real count) per batch; the last batch is padded with its last episode so
    every batch has one shape (one compile)."""
    out = []
    for s in range(0, n, b):
        idx = np.arange(s, min(s + b, n))
        real = len(idx)
        out.append((np.concatenate([idx, np.full(b - real, idx[-1])]).astype(np.int32), real))
    return out


def dataset_tokens(episodes: Sequence[S.Episode]) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's own instruction tokens (row 0) [N, L] and mask."""
    return (np.stack([e.fields["tokens"][0] for e in episodes]).astype(np.int32),
            np.stack([e.fields["token_mask"][0] for e in episodes]).astype(bool))


def gt_steps(e: S.Episode) -> np.ndarray:
    """[n_subtasks] expert actions per navigation subtask (the dataset's recorded episode)."""
    n = int(e.fields["n_subtasks"])
    sub = e.steps["subtask"][:-1].astype(np.int64)  # subtask of observation t = of action t
    return np.asarray([int(np.sum(sub == i)) for i in range(n)], np.float64)
