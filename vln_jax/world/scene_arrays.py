"""The fixed-budget array form of a house: what the renderer, the geodesics and MJX consume.

Every house is padded to the same sizes (``SceneConfig.max_boxes`` / ``max_cylinders`` /
``max_objects`` / 8 rooms) with masks, so a batch of different houses stacks into one pytree
and compiles once. Padded primitives have ``mask == False``, zero size and sit far below the
floor, so even code that ignores the mask never hits them.

Geometry conventions: world frame z up, metres. Boxes are axis-aligned (furniture is rotated by
multiples of 90 degrees, which keeps boxes axis-aligned). Cylinders are vertical. The floor is
the plane z = 0, the ceiling the plane z = ``ceiling_height``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

MAX_ROOMS = 8  # room budget (SceneConfig.max_rooms is at most this)
PAD_Z = -100.0  # padded primitives sit here

# Surface patterns, evaluated by the renderer from the hit point (see render.py).
PATTERN_PLAIN = 0
PATTERN_CHECKER = 1  # square tiles
PATTERN_PLANKS = 2  # long wooden planks
PATTERN_STRIPES = 3  # vertical stripes (wallpaper)
PATTERN_GRID = 4  # thin grout lines
N_PATTERNS = 5


class SceneArrays(NamedTuple):
    """One house as fixed-size arrays. Batch by stacking (leading axis B)."""

    box_center: jax.Array  # [NB, 3] float32 metres, world frame
    box_half: jax.Array  # [NB, 3] float32 half extents, axis-aligned
    box_rgb: jax.Array  # [NB, 3] float32 base colour in [0, 1]
    box_pattern: jax.Array  # [NB] int32 PATTERN_* id
    box_obj: jax.Array  # [NB] int32 object id (index into obj_*), -1 for walls
    box_cat: jax.Array  # [NB] int32 category id (catalog.CATEGORY_NAMES index)
    box_region: jax.Array  # [NB] int32 room id the primitive belongs to, -1 for walls
    box_mask: jax.Array  # [NB] bool, True for real primitives

    cyl_center: jax.Array  # [NC, 3] float32 metres (centre of the cylinder)
    cyl_radius: jax.Array  # [NC] float32 metres
    cyl_half_height: jax.Array  # [NC] float32 metres
    cyl_rgb: jax.Array  # [NC, 3] float32
    cyl_obj: jax.Array  # [NC] int32 object id
    cyl_cat: jax.Array  # [NC] int32 category id
    cyl_region: jax.Array  # [NC] int32 room id
    cyl_mask: jax.Array  # [NC] bool

    room_rect: jax.Array  # [NR, 4] float32 (x0, y0, x1, y1) wall centre lines, metres
    room_type: jax.Array  # [NR] int32 index into config.ROOM_TYPES, -1 padded
    room_floor_rgb: jax.Array  # [NR, 3] float32
    room_floor_pattern: jax.Array  # [NR] int32
    room_wall_rgb: jax.Array  # [NR, 3] float32 (walls are coloured by the room they face)
    room_wall_pattern: jax.Array  # [NR] int32
    room_mask: jax.Array  # [NR] bool

    obj_center: jax.Array  # [NO, 3] float32 centre of the object's bounding box
    obj_half: jax.Array  # [NO, 3] float32 half extents of the bounding box
    obj_cat: jax.Array  # [NO] int32 category id
    obj_room: jax.Array  # [NO] int32 room id
    obj_portable: jax.Array  # [NO] bool
    obj_mask: jax.Array  # [NO] bool

    bounds: jax.Array  # [4] float32 (x0, y0, x1, y1) outer wall centre lines
    ceiling_height: jax.Array  # [] float32 metres


def num_boxes(scene: SceneArrays) -> int:
    return int(scene.box_center.shape[-2])


def stack(scenes: list[SceneArrays]) -> SceneArrays:
    """Stack houses of one budget into a batch (leading axis B)."""
    shapes = {tuple(np.shape(s.box_center)) + tuple(np.shape(s.cyl_center)) for s in scenes}
    if len(shapes) != 1:
        raise ValueError(f"cannot stack houses with different budgets: {sorted(shapes)}")
    return jax.tree.map(lambda *xs: np.stack(xs), *scenes)


def index(scenes: SceneArrays, i: int) -> SceneArrays:
    """House ``i`` of a batch."""
    return jax.tree.map(lambda x: x[i], scenes)


def from_primitives(
    *,
    boxes: list[dict],
    cylinders: list[dict],
    rooms: list[dict],
    objects: list[dict],
    bounds: tuple[float, float, float, float],
    ceiling_height: float,
    max_boxes: int,
    max_cylinders: int,
    max_objects: int,
) -> SceneArrays:
    """Pack python lists into a padded :class:`SceneArrays` (numpy leaves).

    boxes:     dicts with center (3,), half (3,), rgb (3,), pattern, obj, cat, region
    cylinders: dicts with center (3,), radius, half_height, rgb (3,), obj, cat, region
    rooms:     dicts with rect (x0, y0, x1, y1), type (int), floor_rgb, floor_pattern,
               wall_rgb, wall_pattern
    objects:   dicts with center (3,), half (3,), cat, room, portable
    Raises ValueError naming the budget field when a list does not fit.
    """
    for name, items, cap in (
        ("scene.max_boxes", boxes, max_boxes),
        ("scene.max_cylinders", cylinders, max_cylinders),
        ("scene.max_objects", objects, max_objects),
        ("rooms (MAX_ROOMS)", rooms, MAX_ROOMS),
    ):
        if len(items) > cap:
            raise ValueError(f"{name}={cap} is too small for this house: it needs {len(items)}")
    f32, i32 = np.float32, np.int32

    def col(items: list[dict], key: str, n: int, shape: tuple, dtype, fill) -> np.ndarray:
        out = np.full((n, *shape), fill, dtype=dtype)
        for k, it in enumerate(items):
            out[k] = it[key]
        return out

    def mask(items: list[dict], n: int) -> np.ndarray:
        m = np.zeros((n,), dtype=bool)
        m[: len(items)] = True
        return m

    nb, nc, no, nr = max_boxes, max_cylinders, max_objects, MAX_ROOMS
    box_center = col(boxes, "center", nb, (3,), f32, 0.0)
    box_center[len(boxes) :, 2] = PAD_Z
    cyl_center = col(cylinders, "center", nc, (3,), f32, 0.0)
    cyl_center[len(cylinders) :, 2] = PAD_Z
    return SceneArrays(
        box_center=box_center,
        box_half=col(boxes, "half", nb, (3,), f32, 0.0),
        box_rgb=col(boxes, "rgb", nb, (3,), f32, 0.0),
        box_pattern=col(boxes, "pattern", nb, (), i32, 0),
        box_obj=col(boxes, "obj", nb, (), i32, -1),
        box_cat=col(boxes, "cat", nb, (), i32, 0),
        box_region=col(boxes, "region", nb, (), i32, -1),
        box_mask=mask(boxes, nb),
        cyl_center=cyl_center,
        cyl_radius=col(cylinders, "radius", nc, (), f32, 0.0),
        cyl_half_height=col(cylinders, "half_height", nc, (), f32, 0.0),
        cyl_rgb=col(cylinders, "rgb", nc, (3,), f32, 0.0),
        cyl_obj=col(cylinders, "obj", nc, (), i32, -1),
        cyl_cat=col(cylinders, "cat", nc, (), i32, 0),
        cyl_region=col(cylinders, "region", nc, (), i32, -1),
        cyl_mask=mask(cylinders, nc),
        room_rect=col(rooms, "rect", nr, (4,), f32, 0.0),
        room_type=col(rooms, "type", nr, (), i32, -1),
        room_floor_rgb=col(rooms, "floor_rgb", nr, (3,), f32, 0.0),
        room_floor_pattern=col(rooms, "floor_pattern", nr, (), i32, 0),
        room_wall_rgb=col(rooms, "wall_rgb", nr, (3,), f32, 0.0),
        room_wall_pattern=col(rooms, "wall_pattern", nr, (), i32, 0),
        room_mask=mask(rooms, nr),
        obj_center=col(objects, "center", no, (3,), f32, 0.0),
        obj_half=col(objects, "half", no, (3,), f32, 0.0),
        obj_cat=col(objects, "cat", no, (), i32, 0),
        obj_room=col(objects, "room", no, (), i32, -1),
        obj_portable=col(objects, "portable", no, (), bool, False),
        obj_mask=mask(objects, no),
        bounds=np.asarray(bounds, dtype=f32),
        ceiling_height=np.asarray(ceiling_height, dtype=f32),
    )
