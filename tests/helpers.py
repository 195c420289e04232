"""Shared test setup: a standing locomotion policy and one house with a goal field and open-floor
starts (tests/nav/test_env.py, tests/eval/test_closed_loop.py and tests/train/test_dagger.py all
use house 2 with a goal at its first object)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.config import GeodesicConfig
from vln_jax.data.generate import standing_policy  # noqa: F401  (all-zero weights: the robot stands)
from vln_jax.locomotion.policy import PolicyParams
from vln_jax.world import geodesic
from vln_jax.world.scene import House, generate_house
from vln_jax.world.scene_arrays import SceneArrays

GEO = GeodesicConfig()


class GoalHouse(NamedTuple):
    house: House
    scene: SceneArrays
    grid: geodesic.Grid
    field: jax.Array  # [G, G] geodesic metres to the goal set (inf: unreachable)
    f: np.ndarray  # the field on the host
    centers: np.ndarray  # [G, G, 2] cell centres (world xy)
    clear: np.ndarray  # [G, G] open floor: free cells with a free 11x11 neighbourhood


@functools.cache
def goal_house(seed: int = 2, geo: GeodesicConfig = GEO) -> GoalHouse:
    """House ``seed``, its occupancy grid and the geodesic field to within 1 m of its first object
    (built once per process; the arrays are immutable)."""
    house = generate_house(seed)
    scene = house.to_arrays()
    grid = geodesic.occupancy_grid(scene, geo)
    o = house.objects[0]
    goal = geodesic.goal_mask_object(grid, jnp.asarray(o.center), jnp.asarray(o.half), 1.0, geo)
    field = geodesic.distance_field(grid, goal, geo)
    centers = np.asarray(geodesic.cell_centers(grid.origin, geo))
    # open floor: free cells whose 11x11 neighbourhood is free (the Go2 is 0.7 m long, its knees
    # reach 0.36 m behind the trunk, beyond the 0.3 m clearance of a single free cell)
    clear = np.asarray(geodesic.open_floor(grid.free))
    return GoalHouse(house, scene, grid, field, np.asarray(field), centers, clear)


def far_cells(g: GoalHouse, min_dist: float = 3.0) -> np.ndarray:
    """[N, 2] grid indices of open-floor cells with a finite geodesic distance > ``min_dist``."""
    return np.argwhere(g.clear & np.isfinite(g.f) & (g.f > min_dist))


def far_starts(g: GoalHouse, yaw) -> np.ndarray:  # noqa: ANN001
    """[2, 3] (x, y, yaw) starts 3+ m from the goal: the first and the middle far cell, where
    ``yaw(i)`` gives the yaw for far cell ``i``."""
    far = far_cells(g)
    return np.stack([np.r_[g.centers[tuple(far[i])], yaw(i)] for i in (0, len(far) // 2)]).astype(np.float32)


def two_episodes(g: GoalHouse, starts: np.ndarray, ids: np.ndarray):  # noqa: ANN201
    """``closed_loop.EpisodeInputs`` of 2 one-subtask episodes in house ``g`` (token ids [2, L])."""
    from vln_jax.eval import closed_loop as cl
    from vln_jax.nav import env as nav
    from vln_jax.world.scene_arrays import stack

    return cl.EpisodeInputs(
        scene=stack([g.scene, g.scene]), free=jnp.stack([g.grid.free] * 2),
        fields=jnp.stack([jnp.stack([g.field] * nav.MAX_SUBTASKS)] * 2),
        n_subtasks=jnp.ones(2, jnp.int32), start=jnp.asarray(starts), ids=jnp.asarray(ids),
        lang_mask=jnp.asarray(ids > 0))


def generate_fresh(cfg, out: str, policy: PolicyParams, **kwargs):  # noqa: ANN001, ANN201
    """``generate.generate`` quietly, after ``jax.clear_caches()``.

    JAX's trace caches make a program's lowering depend on what the process traced before: a
    nested jit (``jnp.where``'s ``_where``) traced earlier comes back as the same jaxpr and is
    emitted once, or is re-traced and emitted as a second function. The module text, hence the
    persistent-cache key, then differs between xdist workers for the same config (measured: the
    generator rollout of ``r2r_dataset_config`` compiled twice per suite, ~30 s each; with the
    caches cleared first its StableHLO equals a fresh process's line for line)."""
    from vln_jax.data import generate as G

    jax.clear_caches()
    return G.generate(cfg, out, policy, progress=False, log=lambda *_: None, **kwargs)


def shared_dataset(tmp_path_factory, name: str, cfg, policy: PolicyParams) -> str:  # noqa: ANN001
    """The dataset ``cfg`` generated once per test session and shared by every xdist worker
    (generation is deterministic per config): the first caller generates it under a file lock
    in the session's common base folder, later callers (in any worker) reuse it read-only."""
    import fcntl
    import os

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # <basetemp>/popen-gwN -> <basetemp>, common to the workers
    out, done = os.path.join(base, f"shared_{name}"), os.path.join(base, f"shared_{name}.done")
    with open(os.path.join(base, f"shared_{name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not os.path.exists(done):
            generate_fresh(cfg, out, policy)
            open(done, "w").close()
    return out


def r2r_dataset_config():  # noqa: ANN201
    """The tiny R2R dataset of tests/data/test_generate.py, test_evaluate.py and
    test_evaluate_navigator.py (6 episodes, 2 envs, 4 attempts per chunk, 16x16 camera, frames
    stored, standing policy): every task starts within the success distance. The 100 control
    steps (5 decisions) are for tests/train/test_native_train.py, whose dataset differs from this
    one only on the host side (failures kept, farther tasks), so both share one compiled rollout."""
    from vln_jax.config import CameraConfig, SceneConfig
    from vln_jax.data import generate as G
    from vln_jax.nav.env import NavConfig
    from vln_jax.nav.tasks import TaskConfig

    return G.DatasetConfig(
        episodes=6, batch=2, chunk=4, houses=2, store_images=True, scene=SceneConfig(min_rooms=3, max_rooms=4),
        task=TaskConfig(min_distance=0.0, max_distance=0.9),
        nav=NavConfig(camera=CameraConfig(width=16, height=16), geodesic=GeodesicConfig(grid_size=128),
                      max_control_steps=100),
        policy_sha256="standing")


def shared_r2r_dataset(tmp_path_factory) -> str:  # noqa: ANN001
    """``r2r_dataset_config()`` generated once per test session (see ``shared_dataset``)."""
    return shared_dataset(tmp_path_factory, "r2r", r2r_dataset_config(), standing_policy())


def lh_dataset_config():  # noqa: ANN201
    """The tiny long-horizon dataset of tests/data/test_generate_lh.py, test_evaluate_lh.py and
    test_native_train_lh.py (3 episodes, 2 envs, 16x16 camera, standing policy): success and stop
    distances are raised to 10 m so the standing expert ends every subtask at once with a stop."""
    from vln_jax.config import CameraConfig, SceneConfig
    from vln_jax.data import generate as G
    from vln_jax.nav.env import NavConfig
    from vln_jax.nav.expert import ExpertConfig
    from vln_jax.nav.tasks import TaskConfig

    return G.DatasetConfig(
        episodes=3, batch=2, chunk=4, houses=2, scene=SceneConfig(min_rooms=3, max_rooms=4),
        task=TaskConfig(task="long_horizon", min_distance=0.0, max_distance=8.0),
        nav=NavConfig(camera=CameraConfig(width=16, height=16), geodesic=GeodesicConfig(grid_size=128),
                      max_control_steps=40, success_distance=10.0),
        expert=ExpertConfig(stop_distance=10.0), policy_sha256="standing")


def shared_lh_dataset(tmp_path_factory) -> str:  # noqa: ANN001
    """``lh_dataset_config()`` generated once per test session (see ``shared_dataset``)."""
    return shared_dataset(tmp_path_factory, "lh", lh_dataset_config(), standing_policy())


SHIPPED_SECONDS, SHIPPED_WARMUP_S = 4.0, 1.0  # rollout length; velocity statistics after the warm-up
SHIPPED_PER_COMMAND = 4  # envs per command
SHIPPED_MODES = tuple(m for m in (0, 1, 2) for _ in range(SHIPPED_PER_COMMAND))  # forward, left, right


class ShippedRun(NamedTuple):
    cfg: object  # the LocomotionConfig of the flat condition
    env: object  # the JoystickEnv
    carry: object  # bench.locomotion Carry at the start [B]
    batch: object  # bench.locomotion EnvBatch [B]
    end: object  # Carry at the end [B]
    steps: int  # control steps rolled out
    warm: int  # control steps before the statistics start


def shipped_flat_rollout(params: PolicyParams, meta: dict) -> ShippedRun:
    """A locomotion policy on the MJX flat floor, noise and pushes off
    (``bench.locomotion``'s flat condition), 4 envs per command (forward, turn left, turn right;
    ``SHIPPED_MODES``), ``SHIPPED_SECONDS`` long with statistics after ``SHIPPED_WARMUP_S``.
    tests/locomotion/test_shipped_policy.py and test_sim2sim.py both use it, so its reset and
    rollout are one compile per suite (the persistent cache serves the second file)."""
    from bench import locomotion as L

    cfg = L.eval_config(L.env_config_from_meta(meta), "flat", 0)
    env = L.flat_env(cfg)
    steps, warm = int(round(SHIPPED_SECONDS / cfg.ctrl_dt)), int(round(SHIPPED_WARMUP_S / cfg.ctrl_dt))
    carry, batch = L.make_reset(env)(jax.random.PRNGKey(0), jnp.asarray(SHIPPED_MODES, jnp.int32))
    end = L.make_rollout(env, warmup_steps=warm)(params, carry, batch, n_steps=steps)
    return ShippedRun(cfg, env, carry, batch, end, steps, warm)


def dot_precisions(jaxpr) -> dict[str, int]:  # noqa: ANN001
    """How many ``dot_general`` / ``conv_general_dilated`` equations of a (closed) jaxpr, nested
    ones included (scan, pjit, cond, custom_jvp bodies), carry each precision: ``{"HIGH": n,
    "HIGHEST": m, "None": k, ...}`` by the name of the lhs operand's precision."""
    import collections

    from jax.extend import core as jcore

    counts: collections.Counter = collections.Counter()

    def visit(jp) -> None:  # noqa: ANN001
        for eqn in jp.eqns:
            if eqn.primitive.name in ("dot_general", "conv_general_dilated"):
                p = eqn.params.get("precision")
                name = "None" if p is None else str(p[0] if isinstance(p, tuple) else p).split(".")[-1]
                counts[name] += 1
            for v in eqn.params.values():
                for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                    if isinstance(sub, jcore.ClosedJaxpr):
                        visit(sub.jaxpr)
                    elif isinstance(sub, jcore.Jaxpr):
                        visit(sub)

    visit(jaxpr.jaxpr if hasattr(jaxpr, "jaxpr") else jaxpr)
    return dict(counts)


def assert_training_steps_get(steps, flag: str, value: str) -> None:  # noqa: ANN001
    """Every ``.train`` / ``.dagger`` step of an ablation plan (``{name: Step}``) passes ``flag
    value``; no other step (generation, evaluation) has ``flag``."""
    for name, step in steps.items():
        has = flag in step.argv
        assert has == name.endswith((".train", ".dagger")), name
        if has:
            assert step.argv[step.argv.index(flag) + 1] == value, (name, step.argv)
