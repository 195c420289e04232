"""Room types and furniture categories: shapes built from boxes and cylinders, palettes, rules.

An object is built in its local frame: footprint ``w`` along x, ``d`` along y, height ``h``,
origin at the centre of the footprint on the floor, back side at -y (against a wall) and front
side at +y. ``parts`` returns its primitives; the scene rotates them by a multiple of 90 degrees.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from vln_jax.config import ROOM_TYPES

STRUCTURAL = ("void", "floor", "wall", "ceiling")
CAT_VOID, CAT_FLOOR, CAT_WALL, CAT_CEILING = 0, 1, 2, 3


@dataclass(frozen=True)
class Part:
    """One primitive in the object's local frame."""

    kind: str  # "box" or "cyl"
    center: tuple[float, float, float]  # metres, local frame
    size: tuple[float, ...]  # box: half extents (hx, hy, hz); cyl: (radius, half_height)
    tone: int = 0  # 0 main colour, 1 secondary colour, 2 dark accent


Builder = Callable[[float, float, float], list[Part]]


def _box(cx: float, cy: float, z0: float, w: float, d: float, h: float, tone: int = 0) -> Part:
    """A box with footprint w x d centred at (cx, cy), from z0 to z0 + h."""
    return Part("box", (cx, cy, z0 + h / 2), (w / 2, d / 2, h / 2), tone)


def _cyl(cx: float, cy: float, z0: float, r: float, h: float, tone: int = 0) -> Part:
    return Part("cyl", (cx, cy, z0 + h / 2), (r, h / 2), tone)


def _legs(w: float, d: float, h: float, t: float, tone: int = 2) -> list[Part]:
    ox, oy = w / 2 - t / 2, d / 2 - t / 2
    return [_box(sx * ox, sy * oy, 0.0, t, t, h, tone) for sx in (-1, 1) for sy in (-1, 1)]


def _table(w: float, d: float, h: float) -> list[Part]:
    top = 0.04
    return [_box(0, 0, h - top, w, d, top, 0), *_legs(w, d, h - top, 0.05)]


def _bed(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, 0.05, 0.0, w, d - 0.1, 0.28, 2),  # frame
        _box(0, 0.07, 0.28, w - 0.06, d - 0.16, 0.22, 1),  # mattress
        _box(0, -d / 2 + 0.05, 0.0, w, 0.1, h, 0),  # headboard
        _box(0, -d / 2 + 0.3, 0.5, w * 0.7, 0.3, 0.1, 1),  # pillow
    ]


def _cabinet(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, 0, 0.0, w, d, 0.08, 2),  # plinth
        _box(0, -0.02, 0.08, w, d - 0.04, h - 0.08, 0),  # body
        _box(0, d / 2 - 0.02, 0.12, w - 0.04, 0.04, h - 0.16, 1),  # doors
    ]


def _dresser(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, 0, 0.0, w, d, h - 0.03, 0),
        _box(0, 0.01, h - 0.03, w + 0.02, d + 0.02, 0.03, 1),
    ]


def _desk(w: float, d: float, h: float) -> list[Part]:
    top = 0.04
    return [
        _box(0, 0, h - top, w, d, top, 0),
        _box(-w / 2 + 0.025, 0, 0.0, 0.05, d, h - top, 2),
        _box(w / 2 - 0.2, 0, 0.0, 0.4, d - 0.04, h - top, 1),  # drawer unit
    ]


def _chair(w: float, d: float, h: float) -> list[Part]:
    seat = 0.45
    return [
        _box(0, 0, seat - 0.05, w, d, 0.05, 0),
        _box(0, -d / 2 + 0.025, seat, w, 0.05, h - seat, 0),
        *_legs(w, d, seat - 0.05, 0.04),
    ]


def _office_chair(w: float, d: float, h: float) -> list[Part]:
    seat = 0.48
    return [
        _cyl(0, 0, 0.0, w / 2, 0.06, 2),  # star base
        _cyl(0, 0, 0.06, 0.03, seat - 0.14, 2),  # post
        _box(0, 0, seat - 0.08, w * 0.9, d * 0.9, 0.08, 0),  # seat
        _box(0, -d / 2 + 0.04, seat, w * 0.8, 0.06, h - seat, 0),  # back
    ]


def _bookshelf(w: float, d: float, h: float) -> list[Part]:
    t = 0.03
    parts = [
        _box(-w / 2 + t / 2, 0, 0.0, t, d, h, 0),
        _box(w / 2 - t / 2, 0, 0.0, t, d, h, 0),
        _box(0, -d / 2 + 0.01, 0.0, w, 0.02, h, 2),
    ]
    for k in range(5):
        parts.append(_box(0, 0, k * (h - t) / 4, w - 2 * t, d, t, 0))
    for k in range(4):  # rows of books
        parts.append(_box(0, 0.0, k * (h - t) / 4 + t, w - 3 * t, d * 0.7, (h - t) / 4 * 0.7, 1))
    return parts


def _sofa(w: float, d: float, h: float) -> list[Part]:
    arm = 0.18
    return [
        _box(0, 0.05, 0.0, w, d - 0.1, 0.42, 0),  # base / seat
        _box(0, -d / 2 + 0.1, 0.0, w, 0.2, h, 0),  # back
        _box(-w / 2 + arm / 2, 0.05, 0.0, arm, d - 0.1, 0.62, 0),  # arms
        _box(w / 2 - arm / 2, 0.05, 0.0, arm, d - 0.1, 0.62, 0),
        _box(0, 0.1, 0.42, w - 2 * arm, d - 0.35, 0.08, 1),  # cushion
    ]


def _tv_stand(w: float, d: float, h: float) -> list[Part]:
    base = 0.5
    return [
        _box(0, 0, 0.0, w, d, base, 0),
        _box(0, -0.05, base, 0.3, 0.08, 0.1, 2),  # foot of the screen
        _box(0, -0.05, base + 0.1, w * 0.9, 0.05, h - base - 0.1, 2),  # screen
    ]


def _counter(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, -0.02, 0.0, w, d - 0.04, h - 0.04, 0),
        _box(0, 0, h - 0.04, w, d, 0.04, 1),  # worktop
        _box(0, -d / 2 + 0.1, 1.45, w, 0.35, 0.6, 0),  # wall cupboards
    ]


def _fridge(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, 0, 0.0, w, d - 0.03, h, 0),
        _box(0, d / 2 - 0.015, 0.05, w - 0.02, 0.03, h * 0.62, 1),
        _box(0, d / 2 - 0.015, 0.08 + h * 0.62, w - 0.02, 0.03, h * 0.36 - 0.08, 1),
    ]


def _stove(w: float, d: float, h: float) -> list[Part]:
    parts = [_box(0, 0, 0.0, w, d, h - 0.02, 0), _box(0, 0, h - 0.02, w, d, 0.02, 2)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_cyl(sx * w / 4, sy * d / 4, h, 0.08, 0.015, 1))
    return parts


def _sink(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, 0, 0.0, w, d, h - 0.15, 0),
        _box(0, 0.02, h - 0.15, w, d - 0.04, 0.15, 1),  # basin
        _cyl(0, -d / 2 + 0.06, h, 0.02, 0.25, 2),  # tap
    ]


def _toilet(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, -d / 2 + 0.1, 0.0, w, 0.2, h, 0),  # cistern
        _cyl(0, 0.08, 0.0, w / 2 * 0.85, 0.42, 0),  # bowl
        _cyl(0, 0.08, 0.42, w / 2 * 0.9, 0.02, 1),  # seat
    ]


def _bathtub(w: float, d: float, h: float) -> list[Part]:
    t = 0.08
    return [
        _box(0, 0, 0.0, w, d, 0.12, 0),
        _box(0, -d / 2 + t / 2, 0.0, w, t, h, 0),
        _box(0, d / 2 - t / 2, 0.0, w, t, h, 0),
        _box(-w / 2 + t / 2, 0, 0.0, t, d, h, 0),
        _box(w / 2 - t / 2, 0, 0.0, t, d, h, 0),
        _box(0, 0, 0.12, w - 2 * t, d - 2 * t, 0.02, 1),  # water
    ]


def _shower(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, 0, 0.0, w, d, 0.08, 0),  # tray
        _box(0, d / 2 - 0.01, 0.08, w, 0.02, h - 0.08, 1),  # glass front
        _box(-w / 2 + 0.01, 0, 0.08, 0.02, d, h - 0.08, 1),  # glass side
        _cyl(0, -d / 2 + 0.05, h - 0.2, 0.08, 0.03, 2),  # head
    ]


def _appliance(w: float, d: float, h: float) -> list[Part]:
    return [_box(0, 0, 0.0, w, d - 0.02, h, 0), _cyl(0, d / 2 - 0.01, h * 0.45, w * 0.3, 0.01, 2)]


def _basket(w: float, d: float, h: float) -> list[Part]:
    return [_cyl(0, 0, 0.0, w / 2, h, 0), _cyl(0, 0, h, w / 2 * 1.05, 0.02, 1)]


def _plant(w: float, d: float, h: float) -> list[Part]:
    pot = min(0.35, h * 0.3)
    return [
        _cyl(0, 0, 0.0, w * 0.3, pot, 1),
        _cyl(0, 0, pot, 0.02, h * 0.3, 2),
        _cyl(0, 0, pot + h * 0.25, w / 2, h - pot - h * 0.25, 0),  # foliage
    ]


def _floor_lamp(w: float, d: float, h: float) -> list[Part]:
    return [
        _cyl(0, 0, 0.0, w * 0.4, 0.03, 2),
        _cyl(0, 0, 0.03, 0.015, h - 0.35, 2),
        _cyl(0, 0, h - 0.35, w / 2, 0.35, 0),
    ]


def _bin(w: float, d: float, h: float) -> list[Part]:
    return [_cyl(0, 0, 0.0, w / 2, h - 0.03, 0), _cyl(0, 0, h - 0.03, w / 2 * 1.02, 0.03, 1)]


def _bag(w: float, d: float, h: float) -> list[Part]:
    return [_box(0, 0, 0.0, w, d, h * 0.75, 0), _box(0, 0, h * 0.75, w * 0.5, d * 0.3, h * 0.25, 1)]


def _backpack(w: float, d: float, h: float) -> list[Part]:
    return [_box(0, 0, 0.0, w, d * 0.7, h, 0), _box(0, d * 0.3, 0.05, w * 0.8, d * 0.3, h * 0.5, 1)]


def _carton(w: float, d: float, h: float) -> list[Part]:
    return [_box(0, 0, 0.0, w, d, h, 0), _box(0, 0, h - 0.01, w * 0.15, d, 0.012, 1)]  # tape


def _vase(w: float, d: float, h: float) -> list[Part]:
    return [_cyl(0, 0, 0.0, w / 2, h * 0.8, 0), _cyl(0, 0, h * 0.8, w / 4, h * 0.2, 1)]


def _bench(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(0, 0, h - 0.05, w, d, 0.05, 0),
        _box(-w / 2 + 0.04, 0, 0.0, 0.08, d, h - 0.05, 2),
        _box(w / 2 - 0.04, 0, 0.0, 0.08, d, h - 0.05, 2),
    ]


def _shoe_rack(w: float, d: float, h: float) -> list[Part]:
    return [
        _box(-w / 2 + 0.015, 0, 0.0, 0.03, d, h, 0),
        _box(w / 2 - 0.015, 0, 0.0, 0.03, d, h, 0),
        *[_box(0, 0, k * (h - 0.03) / 2, w - 0.06, d, 0.03, 0) for k in range(3)],
        _box(0, 0, 0.03, w - 0.1, d * 0.7, 0.1, 1),
    ]


def _coat_rack(w: float, d: float, h: float) -> list[Part]:
    return [
        _cyl(0, 0, 0.0, w / 2, 0.03, 2),
        _cyl(0, 0, 0.03, 0.02, h - 0.03, 2),
        _cyl(0, 0, h - 0.6, w * 0.35, 0.45, 1),  # coats
    ]


@dataclass(frozen=True)
class Category:
    name: str
    rooms: tuple[str, ...]  # room types it may be placed in
    size: tuple[tuple[float, float], ...]  # (lo, hi) for w, d, h in metres
    palette: tuple[tuple[float, float, float], ...]  # main colours to pick from
    secondary: tuple[float, float, float]  # secondary tone
    builder: Builder
    placement: str = "wall"  # "wall": back against a wall; "free": anywhere inside
    portable: bool = False
    on_surface: bool = False  # portable objects may stand on tables/desks/counters
    surface: bool = False  # furniture whose top holds portable objects


_WOOD = ((0.55, 0.38, 0.22), (0.70, 0.52, 0.33), (0.40, 0.26, 0.15), (0.82, 0.70, 0.52))
_FABRIC = (
    (0.25, 0.35, 0.55),
    (0.55, 0.20, 0.22),
    (0.35, 0.50, 0.35),
    (0.50, 0.50, 0.52),
    (0.75, 0.65, 0.45),
)
_WHITE = ((0.92, 0.92, 0.90), (0.85, 0.86, 0.88))
_METAL = ((0.70, 0.72, 0.75), (0.35, 0.36, 0.38), (0.92, 0.92, 0.90))
_BRIGHT = (
    (0.85, 0.15, 0.15),
    (0.15, 0.45, 0.85),
    (0.95, 0.75, 0.10),
    (0.20, 0.65, 0.30),
    (0.60, 0.25, 0.70),
)

LIVING_DINING = ("living_room", "dining_room")

CATEGORIES: tuple[Category, ...] = (
    Category(
        "bed", ("bedroom",), ((1.4, 1.8), (1.9, 2.1), (0.9, 1.1)), _WOOD, (0.93, 0.93, 0.95), _bed
    ),
    Category(
        "nightstand",
        ("bedroom",),
        ((0.4, 0.5), (0.35, 0.45), (0.5, 0.6)),
        _WOOD,
        (0.9, 0.85, 0.7),
        _dresser,
        surface=True,
    ),
    Category(
        "wardrobe",
        ("bedroom", "hallway"),
        ((1.0, 1.6), (0.55, 0.6), (1.9, 2.1)),
        _WOOD + _WHITE,
        (0.8, 0.8, 0.8),
        _cabinet,
    ),
    Category(
        "dresser",
        ("bedroom",),
        ((0.8, 1.2), (0.45, 0.5), (0.8, 0.9)),
        _WOOD,
        (0.3, 0.2, 0.1),
        _dresser,
        surface=True,
    ),
    Category(
        "desk",
        ("office", "bedroom"),
        ((1.0, 1.4), (0.6, 0.7), (0.72, 0.76)),
        _WOOD + _WHITE,
        (0.3, 0.3, 0.3),
        _desk,
        surface=True,
    ),
    Category(
        "office_chair",
        ("office",),
        ((0.55, 0.6), (0.55, 0.6), (0.95, 1.1)),
        ((0.1, 0.1, 0.12), (0.2, 0.25, 0.4)),
        (0.3, 0.3, 0.3),
        _office_chair,
        placement="free",
    ),
    Category(
        "bookshelf",
        ("office", "living_room", "bedroom"),
        ((0.8, 1.2), (0.3, 0.35), (1.6, 2.0)),
        _WOOD + _WHITE,
        (0.65, 0.2, 0.2),
        _bookshelf,
    ),
    Category(
        "sofa",
        ("living_room",),
        ((1.8, 2.4), (0.85, 0.95), (0.8, 0.9)),
        _FABRIC,
        (0.85, 0.8, 0.7),
        _sofa,
    ),
    Category(
        "armchair",
        ("living_room", "office"),
        ((0.8, 0.95), (0.8, 0.9), (0.8, 0.95)),
        _FABRIC,
        (0.85, 0.8, 0.7),
        _sofa,
        placement="free",
    ),
    Category(
        "coffee_table",
        ("living_room",),
        ((0.9, 1.2), (0.5, 0.7), (0.4, 0.45)),
        _WOOD,
        (0.2, 0.2, 0.2),
        _table,
        placement="free",
        surface=True,
    ),
    Category(
        "tv_stand",
        ("living_room", "bedroom"),
        ((1.2, 1.6), (0.4, 0.45), (1.1, 1.3)),
        _WOOD + ((0.15, 0.15, 0.15),),
        (0.1, 0.1, 0.1),
        _tv_stand,
    ),
    Category(
        "dining_table",
        ("dining_room", "kitchen"),
        ((1.2, 1.8), (0.8, 1.0), (0.74, 0.78)),
        _WOOD + _WHITE,
        (0.3, 0.2, 0.1),
        _table,
        placement="free",
        surface=True,
    ),
    Category(
        "chair",
        ("dining_room", "kitchen", "bedroom"),
        ((0.42, 0.48), (0.42, 0.48), (0.85, 0.95)),
        _WOOD + _BRIGHT[:2],
        (0.3, 0.2, 0.1),
        _chair,
        placement="free",
    ),
    Category(
        "kitchen_counter",
        ("kitchen", "laundry_room"),
        ((1.2, 2.4), (0.6, 0.65), (0.9, 0.92)),
        _WHITE + _WOOD[:2],
        (0.25, 0.25, 0.27),
        _counter,
        surface=True,
    ),
    Category(
        "fridge",
        ("kitchen",),
        ((0.6, 0.75), (0.65, 0.7), (1.7, 1.9)),
        _METAL,
        (0.8, 0.8, 0.82),
        _fridge,
    ),
    Category(
        "stove",
        ("kitchen",),
        ((0.6, 0.75), (0.6, 0.65), (0.88, 0.92)),
        _METAL,
        (0.7, 0.1, 0.1),
        _stove,
    ),
    Category(
        "sink",
        ("kitchen", "bathroom", "laundry_room"),
        ((0.6, 0.9), (0.45, 0.55), (0.85, 0.9)),
        _WHITE + _WOOD[:1],
        (0.75, 0.78, 0.8),
        _sink,
    ),
    Category(
        "toilet",
        ("bathroom",),
        ((0.38, 0.42), (0.65, 0.72), (0.75, 0.8)),
        _WHITE,
        (0.8, 0.8, 0.8),
        _toilet,
    ),
    Category(
        "bathtub",
        ("bathroom",),
        ((1.5, 1.7), (0.7, 0.8), (0.55, 0.6)),
        _WHITE,
        (0.45, 0.7, 0.9),
        _bathtub,
    ),
    Category(
        "shower",
        ("bathroom",),
        ((0.8, 0.9), (0.8, 0.9), (2.0, 2.1)),
        _WHITE,
        (0.7, 0.85, 0.9),
        _shower,
    ),
    Category(
        "washing_machine",
        ("laundry_room", "bathroom", "kitchen"),
        ((0.6, 0.6), (0.6, 0.62), (0.85, 0.85)),
        _WHITE,
        (0.2, 0.2, 0.2),
        _appliance,
    ),
    Category(
        "dryer",
        ("laundry_room",),
        ((0.6, 0.6), (0.6, 0.62), (0.85, 0.85)),
        _WHITE + _METAL[:1],
        (0.2, 0.2, 0.2),
        _appliance,
    ),
    Category(
        "laundry_basket",
        ("laundry_room", "bathroom", "bedroom"),
        ((0.4, 0.5), (0.4, 0.5), (0.45, 0.55)),
        ((0.85, 0.8, 0.65), (0.3, 0.5, 0.8), (0.9, 0.9, 0.9)),
        (0.7, 0.6, 0.4),
        _basket,
        placement="free",
        portable=True,
    ),
    Category(
        "plant",
        ROOM_TYPES,
        ((0.4, 0.6), (0.4, 0.6), (0.8, 1.5)),
        ((0.2, 0.55, 0.2), (0.3, 0.6, 0.25), (0.15, 0.45, 0.3)),
        (0.65, 0.35, 0.2),
        _plant,
        placement="free",
    ),
    Category(
        "floor_lamp",
        ("living_room", "bedroom", "office"),
        ((0.35, 0.45), (0.35, 0.45), (1.5, 1.8)),
        ((0.95, 0.9, 0.75), (0.9, 0.9, 0.9), (0.8, 0.6, 0.4)),
        (0.2, 0.2, 0.2),
        _floor_lamp,
        placement="free",
    ),
    Category(
        "trash_bin",
        ("kitchen", "bathroom", "office", "laundry_room"),
        ((0.3, 0.4), (0.3, 0.4), (0.45, 0.65)),
        _METAL + _BRIGHT[1:2],
        (0.2, 0.2, 0.2),
        _bin,
        placement="free",
    ),
    Category(
        "bag",
        ("bedroom", "hallway", "living_room", "kitchen"),
        ((0.35, 0.5), (0.2, 0.3), (0.3, 0.45)),
        _BRIGHT + ((0.45, 0.3, 0.2),),
        (0.15, 0.15, 0.15),
        _bag,
        placement="free",
        portable=True,
        on_surface=True,
    ),
    Category(
        "backpack",
        ("bedroom", "hallway", "office"),
        ((0.3, 0.38), (0.2, 0.28), (0.42, 0.5)),
        _BRIGHT,
        (0.15, 0.15, 0.15),
        _backpack,
        placement="free",
        portable=True,
    ),
    Category(
        "box",
        ROOM_TYPES,
        ((0.3, 0.6), (0.3, 0.5), (0.25, 0.45)),
        ((0.72, 0.55, 0.35), (0.78, 0.62, 0.42)),
        (0.85, 0.8, 0.6),
        _carton,
        placement="free",
        portable=True,
        on_surface=True,
    ),
    Category(
        "vase",
        LIVING_DINING + ("hallway", "office"),
        ((0.15, 0.25), (0.15, 0.25), (0.3, 0.5)),
        _BRIGHT + _WHITE[:1],
        (0.2, 0.5, 0.2),
        _vase,
        placement="free",
        portable=True,
        on_surface=True,
    ),
    Category(
        "side_table",
        ("living_room", "bedroom", "hallway"),
        ((0.45, 0.6), (0.45, 0.6), (0.5, 0.6)),
        _WOOD + _WHITE[:1],
        (0.2, 0.2, 0.2),
        _table,
        surface=True,
    ),
    Category(
        "bench",
        ("hallway", "dining_room"),
        ((1.0, 1.4), (0.35, 0.4), (0.45, 0.48)),
        _WOOD,
        (0.2, 0.2, 0.2),
        _bench,
    ),
    Category(
        "shoe_rack",
        ("hallway",),
        ((0.6, 0.9), (0.3, 0.35), (0.5, 0.6)),
        _WOOD + _WHITE[:1],
        (0.3, 0.3, 0.3),
        _shoe_rack,
    ),
    Category(
        "coat_rack",
        ("hallway",),
        ((0.45, 0.5), (0.45, 0.5), (1.7, 1.8)),
        ((0.35, 0.25, 0.15),),
        (0.35, 0.4, 0.55),
        _coat_rack,
    ),
)

CATEGORY_NAMES: tuple[str, ...] = STRUCTURAL + tuple(c.name for c in CATEGORIES)
CATEGORY_ID: dict[str, int] = {n: i for i, n in enumerate(CATEGORY_NAMES)}
CATEGORY_BY_NAME: dict[str, Category] = {c.name: c for c in CATEGORIES}

# Objects every room of a type gets (when they fit), then a random draw from the room's pool.
REQUIRED: dict[str, tuple[str, ...]] = {
    "bedroom": ("bed",),
    "bathroom": ("toilet", "sink"),
    "kitchen": ("kitchen_counter", "fridge"),
    "living_room": ("sofa",),
    "dining_room": ("dining_table",),
    "office": ("desk",),
    "hallway": (),
    "laundry_room": ("washing_machine",),
}
ROOM_POOL: dict[str, tuple[str, ...]] = {
    rt: tuple(c.name for c in CATEGORIES if rt in c.rooms and c.name not in REQUIRED[rt])
    for rt in ROOM_TYPES
}

# Floors and walls: room-type dependent (colour choices, pattern id from scene_arrays).
# pattern ids: 0 plain, 1 checker tiles, 2 planks, 3 stripes, 4 grid
FLOOR_STYLE: dict[str, tuple[tuple[tuple[float, float, float], ...], tuple[int, ...]]] = {
    "bedroom": (((0.62, 0.45, 0.30), (0.70, 0.55, 0.40)), (2,)),
    "bathroom": (((0.85, 0.88, 0.92), (0.55, 0.70, 0.80)), (1, 4)),
    "kitchen": (((0.80, 0.78, 0.72), (0.45, 0.45, 0.48)), (1,)),
    "living_room": (((0.55, 0.38, 0.25), (0.72, 0.60, 0.45)), (2,)),
    "dining_room": (((0.50, 0.32, 0.22), (0.66, 0.50, 0.36)), (2, 0)),
    "office": (((0.40, 0.42, 0.48), (0.55, 0.52, 0.50)), (0, 4)),
    "hallway": (((0.75, 0.72, 0.66), (0.60, 0.58, 0.55)), (4, 1)),
    "laundry_room": (((0.70, 0.72, 0.74), (0.60, 0.66, 0.62)), (1, 4)),
}
WALL_STYLE: dict[str, tuple[tuple[tuple[float, float, float], ...], tuple[int, ...]]] = {
    "bedroom": (((0.80, 0.74, 0.86), (0.70, 0.80, 0.90)), (0, 3)),
    "bathroom": (((0.88, 0.94, 0.96), (0.80, 0.90, 0.85)), (4,)),
    "kitchen": (((0.96, 0.92, 0.80), (0.92, 0.90, 0.88)), (0, 4)),
    "living_room": (((0.93, 0.88, 0.78), (0.85, 0.80, 0.70)), (0, 3)),
    "dining_room": (((0.80, 0.60, 0.50), (0.90, 0.82, 0.70)), (3, 0)),
    "office": (((0.78, 0.84, 0.78), (0.85, 0.85, 0.85)), (0,)),
    "hallway": (((0.90, 0.90, 0.86), (0.82, 0.78, 0.72)), (0, 3)),
    "laundry_room": (((0.86, 0.90, 0.94), (0.92, 0.92, 0.90)), (4, 0)),
}
CEILING_RGB = (0.95, 0.95, 0.93)
