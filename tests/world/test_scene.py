"""Procedural houses: determinism, room/furniture rules, reachability, fixed budget, bad input."""

import dataclasses
import itertools

import numpy as np
import pytest

from vln_jax.config import ROOM_TYPES, ConfigError, GeodesicConfig, SceneConfig
from vln_jax.world import catalog
from vln_jax.world.scene import REACH_RADIUS, generate_house, reachability_report
from vln_jax.world.scene_arrays import stack

SEEDS = range(24)


@pytest.fixture(scope="module")
def houses():
    return [generate_house(s) for s in SEEDS]


def test_same_seed_same_house_and_different_seeds_differ(houses):
    again = generate_house(5)
    assert again.to_dict() == houses[5].to_dict()
    assert houses[5].to_dict() != houses[6].to_dict()


def test_room_counts_and_types(houses):
    cfg = SceneConfig()
    seen = set()
    for h in houses:
        assert cfg.min_rooms <= len(h.rooms) <= cfg.max_rooms
        seen.update(r.type for r in h.rooms)
        names = [r.name for r in h.rooms]
        assert len(set(names)) == len(names), "room names must be unique"
    assert seen == set(ROOM_TYPES), f"room types never generated: {set(ROOM_TYPES) - seen}"


def test_every_room_reachable_through_doors(houses):
    for h in houses:
        adj = {r.id: set() for r in h.rooms}
        for d in h.doors:
            a, b = d.rooms
            adj[a].add(b)
            adj[b].add(a)
        seen, todo = {0}, [0]
        while todo:
            for n in adj[todo.pop()] - seen:
                seen.add(n)
                todo.append(n)
        assert seen == set(adj), f"seed {h.seed}: rooms {set(adj) - seen} have no door path"


def test_catalog_has_25_categories_with_own_shapes_palettes_and_portables():
    assert len(catalog.CATEGORIES) >= 25
    shapes = set()
    for c in catalog.CATEGORIES:
        parts = c.builder(*(lo for lo, _ in c.size))
        assert parts, c.name
        assert {p.kind for p in parts} <= {"box", "cyl"}
        assert c.palette, c.name
        shapes.add(tuple((p.kind, len(p.size)) for p in parts) + (c.builder.__name__,))
    assert len({c.builder.__name__ for c in catalog.CATEGORIES}) >= 25, (
        "too many categories share one shape"
    )
    assert sum(c.portable for c in catalog.CATEGORIES) >= 4
    # multi-part shapes: a table has a top and four legs, a bed a frame, mattress and headboard
    assert len(catalog.CATEGORY_BY_NAME["dining_table"].builder(1.5, 0.9, 0.75)) == 5
    assert len(catalog.CATEGORY_BY_NAME["bed"].builder(1.6, 2.0, 1.0)) >= 3


def test_objects_follow_room_rules_and_stay_inside_their_room(houses):
    for h in houses:
        for o in h.objects:
            cat = catalog.CATEGORY_BY_NAME[o.category]
            room = h.rooms[o.room]
            assert room.type in cat.rooms, f"{o.name} in a {room.type}"
            x0, y0, x1, y1 = room.rect
            assert x0 <= o.center[0] - o.half[0] + 1e-6 and o.center[0] + o.half[0] <= x1 + 1e-6, (
                o.name
            )
            assert y0 <= o.center[1] - o.half[1] + 1e-6 and o.center[1] + o.half[1] <= y1 + 1e-6, (
                o.name
            )
        beds = [o for o in h.objects if o.category == "bed"]
        assert all(h.rooms[b.room].type == "bedroom" for b in beds)


def test_floor_standing_objects_do_not_overlap(houses):
    for h in houses:
        floor = [o for o in h.objects if o.center[2] - o.half[2] < 0.05]
        for a, b in itertools.combinations(floor, 2):
            ox = min(a.center[0] + a.half[0], b.center[0] + b.half[0]) - max(
                a.center[0] - a.half[0], b.center[0] - b.half[0]
            )
            oy = min(a.center[1] + a.half[1], b.center[1] + b.half[1]) - max(
                a.center[1] - a.half[1], b.center[1] - b.half[1]
            )
            assert ox <= 1e-6 or oy <= 1e-6, f"seed {h.seed}: {a.name} overlaps {b.name}"


def test_every_object_reachable_within_1m_of_free_floor(houses):
    geo = GeodesicConfig()
    for h in houses[:8]:
        reach, rooms_ok, objs_ok = reachability_report(h, geo)
        assert all(rooms_ok), f"seed {h.seed}: unreachable rooms"
        assert all(objs_ok), f"seed {h.seed}: objects not reachable within {REACH_RADIUS} m"
        assert reach.sum() > 100


def test_ids_categories_names(houses):
    h = houses[3]
    assert [o.id for o in h.objects] == list(range(len(h.objects)))
    for o in h.objects:
        assert o.name == f"{o.category}_{o.id}"
        assert o.category in catalog.CATEGORY_ID
    a = h.to_arrays()
    ids = np.asarray(a.box_obj)[np.asarray(a.box_mask)]
    assert set(ids[ids >= 0]) <= set(range(len(h.objects)))


def test_fixed_budget_stacks_and_rooms_look_different(houses):
    arrays = [h.to_arrays() for h in houses]
    batch = stack(arrays)
    assert batch.box_center.shape == (len(houses), SceneConfig().max_boxes, 3)
    assert batch.cyl_center.shape == (len(houses), SceneConfig().max_cylinders, 3)
    a = arrays[1]
    n = int(a.room_mask.sum())
    floors = {
        tuple(np.round(np.asarray(a.room_floor_rgb[i]), 2)) + (int(a.room_floor_pattern[i]),)
        for i in range(n)
    }
    assert len(floors) > 1, "rooms of one house all look the same"
    # padded primitives are masked, sized zero and parked below the floor
    pad = ~np.asarray(a.box_mask)
    assert np.all(np.asarray(a.box_half)[pad] == 0) and np.all(
        np.asarray(a.box_center)[pad, 2] < -50
    )


def test_budget_too_small_is_a_clear_error():
    with pytest.raises(ConfigError, match="scene.max_boxes"):
        generate_house(1, SceneConfig(max_boxes=4))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(min_rooms=0), "scene.min_rooms"),
        (dict(max_rooms=9), "scene.max_rooms"),
        (dict(min_rooms=5, max_rooms=4), "scene.max_rooms"),
        (dict(room_types=("bedroom", "garage")), "garage"),
        (dict(wall_height=0.0), "scene.wall_height"),
        (dict(max_boxes=0), "scene.max_boxes"),
    ],
)
def test_bad_scene_config_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        SceneConfig(**kwargs)


def test_restricted_room_types_are_respected():
    cfg = dataclasses.replace(
        SceneConfig(), room_types=("bedroom", "office"), min_rooms=3, max_rooms=4
    )
    h = generate_house(2, cfg)
    assert {r.type for r in h.rooms} <= {"bedroom", "office"}


def test_negative_seed_rejected():
    with pytest.raises(ConfigError, match="seed"):
        generate_house(-1)


def test_grid_too_small_for_house_is_a_clear_error():
    with pytest.raises(ConfigError, match="geodesic.grid_size"):
        generate_house(1, geo=GeodesicConfig(grid_size=32))
