"""Task sampling: R2R-style episodes and LH-VLN long-horizon tasks on generated houses."""

import numpy as np
import pytest

from vln_jax.config import ConfigError, GeodesicConfig
from vln_jax.nav.tasks import Sampler, TaskConfig, sample_long_horizon, sample_r2r
from vln_jax.world import geodesic
from vln_jax.world.scene import generate_house

GEO = GeodesicConfig()


@pytest.fixture(scope="module")
def sampler():
    return Sampler(generate_house(1), TaskConfig(), GEO)


def test_r2r_episodes_in_range_and_reachable(sampler):
    rng = np.random.default_rng(0)
    for _ in range(5):
        ep = sample_r2r(sampler, rng)
        assert 3.0 <= ep.geodesic_distance <= 20.0
        i, j = np.asarray(geodesic.world_to_cell(np.asarray(ep.start[:2], np.float32), sampler.grid.origin, GEO))
        assert sampler.free[i, j], "start must be on free floor"
        assert ep.goal_name == sampler.house.objects[ep.goal_object].name
        assert ep.goal_region == sampler.house.rooms[sampler.house.objects[ep.goal_object].room].name


def _metres_to_nearest_blocked_cell(sampler, xy) -> float:
    i, j = np.asarray(geodesic.world_to_cell(np.asarray(xy, np.float32), sampler.grid.origin, GEO))
    blocked = np.argwhere(~sampler.free)
    return float(np.min(np.hypot(*(blocked - [i, j]).T))) * GEO.cell_size


def test_starts_leave_the_body_room_to_turn(sampler):
    # the default start_clearance (0.5 m of free cells around the start, beyond the grid's 0.3 m
    # clearance): the 0.7 m Go2 at any yaw touches nothing; with 0 some starts are that close
    rng = np.random.default_rng(1)
    starts = [sample_r2r(sampler, rng).start for _ in range(40)]
    starts += [sample_long_horizon(sampler, rng).start for _ in range(10)]
    assert min(_metres_to_nearest_blocked_cell(sampler, s[:2]) for s in starts) > 0.5
    anywhere = Sampler(sampler.house, TaskConfig(start_clearance=0.0), GEO)
    near = [_metres_to_nearest_blocked_cell(anywhere, sample_r2r(anywhere, rng).start[:2]) for _ in range(40)]
    assert min(near) <= 0.5, "without the clearance the draw would reach free cells next to obstacles"


def test_r2r_deterministic_per_rng(sampler):
    a = sample_r2r(sampler, np.random.default_rng(7))
    b = sample_r2r(sampler, np.random.default_rng(7))
    assert a == b


def test_impossible_distance_range_fails_clearly():
    s = Sampler(generate_house(1), TaskConfig(min_distance=80.0, max_distance=90.0, attempts=20), GEO)
    with pytest.raises(ConfigError, match="task.min_distance"):
        sample_r2r(s, np.random.default_rng(0))


def test_long_horizon_task_structure(sampler):
    rng = np.random.default_rng(3)
    h = sampler.house
    for _ in range(3):
        t = sample_long_horizon(sampler, rng)
        assert 2 <= len(t.targets) <= 4 and len(set(t.target_regions)) <= 2
        kinds = [k for k, _ in t.subtasks]
        assert kinds.count("Move_to") == len(t.targets)
        assert kinds.count("Grab") == 1 and kinds.count("Release") == 1
        grab = kinds.index("Grab")
        assert h.objects[t.targets[[k for k, _ in t.subtasks][:grab].count("Move_to") - 1]].portable
        assert kinds.index("Release") > grab
        assert all(3.0 <= d <= 20.0 for d in t.gt_distances)
        assert t.instruction.startswith(("Take the", "Go to the")) and t.instruction.endswith(".")


def _set_distance(sampler, a: int, b: int) -> float:
    """Geodesic metres between two goal sets, read off ``a``'s field at ``b``'s cells (the other
    direction from ``Sampler.set_gap``)."""
    fa, fb = sampler.field(a), sampler.field(b)
    return float(np.min(fa[fb <= 1e-6]))


def _start_distances(sampler, task) -> list[float]:
    return [sampler.distance_from(t, np.asarray(task.start[:2])) for t in task.targets]


def test_long_horizon_goals_lie_apart_from_the_start_and_the_previous_goal(sampler):
    """task.goal_gap (default: task.min_distance, 3 m): no later goal set within 3 m of the start (a robot that only says
    Stop fails every subtask) or of the previous goal set (a second Stop where a subtask ended
    fails the next); with 0 (the draw before session 46) the same house gives both."""
    tasks = [sample_long_horizon(sampler, np.random.default_rng([5, k])) for k in range(12)]
    assert sampler.cfg.goal_gap is None and sampler.cfg.gap == 3.0  # None: task.min_distance
    for t in tasks:
        assert min(_start_distances(sampler, t)) >= 3.0, t
        for a, b in zip(t.targets, t.targets[1:]):
            assert _set_distance(sampler, a, b) >= 3.0 and sampler.set_gap(a, b) == pytest.approx(_set_distance(sampler, a, b))
    legacy = Sampler(sampler.house, TaskConfig(goal_gap=0.0), GEO)
    old = [sample_long_horizon(legacy, np.random.default_rng([5, k])) for k in range(40)]
    assert any(min(_start_distances(legacy, t)[1:]) < 1.0 for t in old), "the legacy draw puts later goals at the start"
    assert any(_set_distance(legacy, a, b) < 3.0 for t in old for a, b in zip(t.targets, t.targets[1:]))


def test_goal_gap_too_wide_for_the_house_fails_clearly():
    s = Sampler(generate_house(1), TaskConfig(task="long_horizon", goal_gap=19.0, attempts=20), GEO)
    with pytest.raises(ConfigError, match="task.goal_gap=19.0"):
        sample_long_horizon(s, np.random.default_rng(0))


def test_bad_task_config():
    with pytest.raises(ConfigError, match="task.task"):
        TaskConfig(task="fetch")
    with pytest.raises(ConfigError, match="task.max_distance"):
        TaskConfig(min_distance=5.0, max_distance=4.0)
    with pytest.raises(ConfigError, match="task.max_subtasks"):
        TaskConfig(min_subtasks=3, max_subtasks=2)
    with pytest.raises(ConfigError, match=r"task.start_clearance=-1"):
        TaskConfig(start_clearance=-1.0)
    with pytest.raises(ConfigError, match=r"task.goal_gap=-0.5"):
        TaskConfig(goal_gap=-0.5)
