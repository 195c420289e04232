"""Frozen config dataclasses, presets and command-line overrides.

Every component has one frozen dataclass; values are checked in ``__post_init__`` and a bad
value raises :class:`ConfigError` naming the field (dotted path) and the accepted range.
Overrides come from the command line as ``--scene.max_rooms 5`` or ``scene.max_rooms=5``.
The full config is written as JSON beside every artefact (:func:`to_json` / :func:`from_dict`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

ROOM_TYPES: tuple[str, ...] = (
    "bedroom",
    "bathroom",
    "kitchen",
    "living_room",
    "dining_room",
    "office",
    "hallway",
    "laundry_room",
)
CAMERA_MOUNTS: tuple[str, ...] = ("head", "mast")


class ConfigError(ValueError):
    """A config value outside its accepted range; the message names the field."""


def _check_int(obj: Any, name: str, lo: int, hi: int | None = None) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v > hi):
        rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ConfigError(f"{_prefix(obj)}{name}={v!r}: must be an integer {rng}")


def _check_float(
    obj: Any, name: str, lo: float, hi: float | None = None, lo_open: bool = False
) -> None:
    v = getattr(obj, name)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (v > lo if lo_open else v >= lo) and (hi is None or v <= hi)
    if not ok:
        left = "(" if lo_open else "["
        rng = f"{left}{lo}, {hi}]" if hi is not None else (f"> {lo}" if lo_open else f">= {lo}")
        raise ConfigError(f"{_prefix(obj)}{name}={v!r}: must be a finite number in {rng}")


def _check_choice(obj: Any, name: str, choices: Sequence[str]) -> None:
    v = getattr(obj, name)
    if v not in choices:
        raise ConfigError(f"{_prefix(obj)}{name}={v!r}: must be one of {list(choices)}")


def _prefix(obj: Any) -> str:
    return f"{getattr(obj, 'SECTION', type(obj).__name__)}."


@dataclass(frozen=True)
class SceneConfig:
    """Procedural house generation (``vln_jax.world.scene``)."""

    SECTION: typing.ClassVar[str] = "scene"
    min_rooms: int = 3
    max_rooms: int = 8
    room_types: tuple[str, ...] = ROOM_TYPES  # types the generator may use
    min_room_side: float = 2.6  # metres, shortest side of a room
    room_area: float = 14.0  # m^2, mean room area used to size the footprint
    wall_height: float = 2.5  # metres (the ceiling sits on top)
    wall_thickness: float = 0.12  # metres
    door_width: float = 1.0  # metres
    door_height: float = 2.1  # metres
    extra_door_prob: float = 0.25  # extra doors beyond the spanning tree
    min_objects_per_room: int = 2
    max_objects_per_room: int = 6
    # Fixed geometry budget: every house is padded to these sizes (masked), so a batch of
    # different houses compiles once.
    max_boxes: int = 128
    max_cylinders: int = 32
    max_objects: int = 48

    def __post_init__(self) -> None:
        _check_int(self, "min_rooms", 1, 8)
        _check_int(self, "max_rooms", 1, 8)
        if self.max_rooms < self.min_rooms:
            raise ConfigError(
                f"scene.max_rooms={self.max_rooms}: must be >= scene.min_rooms={self.min_rooms}"
            )
        if not self.room_types:
            raise ConfigError(f"scene.room_types=(): must name at least one of {list(ROOM_TYPES)}")
        for t in self.room_types:
            if t not in ROOM_TYPES:
                raise ConfigError(
                    f"scene.room_types: unknown room type {t!r}; accepted: {list(ROOM_TYPES)}"
                )
        _check_float(self, "min_room_side", 1.5, 10.0)
        _check_float(self, "room_area", 4.0, 100.0)
        _check_float(self, "wall_height", 1.0, 5.0)
        _check_float(self, "wall_thickness", 0.02, 0.5)
        _check_float(self, "door_width", 0.6, 3.0)
        if self.door_width > self.min_room_side - 0.4:
            raise ConfigError(
                f"scene.door_width={self.door_width}: must be <= scene.min_room_side - 0.4 = "
                f"{self.min_room_side - 0.4:.2f}"
            )
        _check_float(self, "door_height", 0.5, self.wall_height)
        _check_float(self, "extra_door_prob", 0.0, 1.0)
        _check_int(self, "min_objects_per_room", 0, 32)
        _check_int(self, "max_objects_per_room", self.min_objects_per_room, 32)
        _check_int(self, "max_boxes", 1, 4096)
        _check_int(self, "max_cylinders", 1, 4096)
        _check_int(self, "max_objects", 1, 1024)


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole RGB-D-semantic camera (``vln_jax.world.render``)."""

    SECTION: typing.ClassVar[str] = "camera"
    width: int = 224  # pixels
    height: int = 224  # pixels
    fov_deg: float = 90.0  # horizontal field of view, degrees
    max_depth: float = 10.0  # metres; depth is clipped to [0, max_depth]
    mount: str = "head"  # "head" (Go2 front camera) or "mast" (0.5 m above the base)

    def __post_init__(self) -> None:
        _check_int(self, "width", 1, 4096)
        _check_int(self, "height", 1, 4096)
        _check_float(self, "fov_deg", 1.0, 170.0)
        _check_float(self, "max_depth", 0.0, 1000.0, lo_open=True)
        _check_choice(self, "mount", CAMERA_MOUNTS)


@dataclass(frozen=True)
class GeodesicConfig:
    """Occupancy grid and geodesic distance fields (``vln_jax.world.geodesic``)."""

    SECTION: typing.ClassVar[str] = "geodesic"
    cell_size: float = 0.1  # metres per grid cell
    grid_size: int = 256  # cells per side (fixed budget; covers grid_size * cell_size metres)
    clearance: float = 0.3  # metres: free cells are at least this far from any obstacle
    robot_height: float = 0.5  # metres: obstacles whose bottom is above this are passable
    max_path_len: int = 1024  # fixed number of waypoints in an extracted path

    def __post_init__(self) -> None:
        _check_float(self, "cell_size", 0.01, 1.0)
        _check_int(self, "grid_size", 8, 2048)
        _check_float(self, "clearance", 0.0, 2.0)
        _check_float(self, "robot_height", 0.05, 3.0)
        _check_int(self, "max_path_len", 2, 65536)


@dataclass(frozen=True)
class PhysicsConfig:
    """MJX world (``vln_jax.world.physics``)."""

    SECTION: typing.ClassVar[str] = "physics"
    timestep: float = 0.004  # seconds per physics step
    substeps: int = 5  # physics steps per 50 Hz control step
    n_proxies: int = 4  # nearest house boxes mirrored into the MJX model for body contact
    # contacts handed to the constraint solver each step: MJX's max_contact_points keeps the
    # deepest ones after the narrow phase (floor and house together); 0 = keep all candidates
    max_contacts: int = 24
    solver_iterations: int = 4
    ls_iterations: int = 6

    def __post_init__(self) -> None:
        _check_float(self, "timestep", 1e-4, 0.05)
        _check_int(self, "substeps", 1, 100)
        _check_int(self, "n_proxies", 0, 64)
        _check_int(self, "max_contacts", 0, 4096)
        _check_int(self, "solver_iterations", 1, 100)
        _check_int(self, "ls_iterations", 1, 100)


@dataclass(frozen=True)
class WorldConfig:
    """Everything the world needs: scene, camera, geodesics, physics."""

    SECTION: typing.ClassVar[str] = "world"
    scene: SceneConfig = field(default_factory=SceneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    geodesic: GeodesicConfig = field(default_factory=GeodesicConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)


PRESETS: dict[str, WorldConfig] = {
    # The source work's sizes: 224x224 RGB-D at 90 degrees.
    "paper": WorldConfig(),
    # CPU tests and the demo: small images, small houses.
    "small": WorldConfig(
        scene=SceneConfig(min_rooms=3, max_rooms=5),
        camera=CameraConfig(width=64, height=64),
    ),
}


def pick_preset(presets: dict[str, Any], name: str, what: str = "preset") -> Any:
    """``presets[name]``, or a ConfigError naming ``what`` and the accepted names."""
    if name not in presets:
        raise ConfigError(f"{what}={name!r}: must be one of {sorted(presets)}")
    return presets[name]


def preset(name: str) -> WorldConfig:
    return pick_preset(PRESETS, name)


# ---------------------------------------------------------------------------------------------
# Overrides and JSON
# ---------------------------------------------------------------------------------------------


def _coerce(text: str, typ: Any, path: str) -> Any:
    origin = typing.get_origin(typ)
    if typ is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{path}={text!r}: must be a boolean (true/false)")
    if typ is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{path}={text!r}: must be an integer") from None
    if typ is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{path}={text!r}: must be a number") from None
    if origin is tuple:
        (elem, *_rest) = typing.get_args(typ)
        parts = [p for p in text.replace(" ", "").split(",") if p]
        return tuple(_coerce(p, elem, path) for p in parts)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if text.lower() in ("none", "null"):
            return None
        return _coerce(text, args[0], path)
    return text


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def replace_path(cfg: Any, path: str, text: str) -> Any:
    """Return ``cfg`` with the dotted field ``path`` set from its string ``text``."""
    head, _, rest = path.partition(".")
    if not dataclasses.is_dataclass(cfg):
        raise ConfigError(f"{path}: {type(cfg).__name__} has no fields")
    names = {f.name for f in dataclasses.fields(cfg)}
    if head not in names:
        raise ConfigError(f"unknown config key {path!r}; accepted at this level: {sorted(names)}")
    sub = getattr(cfg, head)
    if rest:
        return dataclasses.replace(cfg, **{head: replace_path(sub, rest, text)})
    typ = _field_types(type(cfg))[head]
    if dataclasses.is_dataclass(sub):
        raise ConfigError(f"{path}: is a section; set one of its fields, e.g. {path}.<name>")
    return dataclasses.replace(cfg, **{head: _coerce(text, typ, path)})


def parse_overrides(argv: Sequence[str]) -> list[tuple[str, str]]:
    """``["--a.b", "3", "c=4"]`` -> ``[("a.b", "3"), ("c", "4")]``."""
    pairs: list[tuple[str, str]] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        key = tok[2:] if tok.startswith("--") else tok
        if "=" in key:
            k, v = key.split("=", 1)
            pairs.append((k.replace("-", "_"), v))
            i += 1
        elif tok.startswith("--"):
            if i + 1 >= len(argv):
                raise ConfigError(f"{key}: missing value")
            pairs.append((key.replace("-", "_"), argv[i + 1]))
            i += 2
        else:
            raise ConfigError(f"cannot parse argument {tok!r}: use --key value or key=value")
    return pairs


def apply_overrides(cfg: Any, argv: Sequence[str]) -> Any:
    for key, value in parse_overrides(argv):
        cfg = replace_path(cfg, key, value)
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (nested) config dataclass from :func:`to_dict` output; validates again."""
    hints = _field_types(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        typ = hints[f.name]
        val = data[f.name]
        if dataclasses.is_dataclass(typ):
            val = from_dict(typ, val)
        elif typing.get_origin(typ) is tuple and isinstance(val, list):
            val = tuple(val)
        kwargs[f.name] = val
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ConfigError(
            f"{getattr(cls, 'SECTION', cls.__name__)}: unknown keys {sorted(unknown)}"
        )
    return cls(**kwargs)


def save_json(cfg: Any, path: str) -> None:
    """Atomically write the config as JSON."""
    import os

    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(to_json(cfg))
    os.replace(tmp, path)
