"""Export episodes as VLN-CE-style JSON (.json.gz)."""

from __future__ import annotations

import gzip
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class VlnceEpisode:
    episode_id: int
    scene_id: str  # e.g. "house_17"
    start_position: tuple[float, float, float]  # metres, world frame
    start_rotation: tuple[float, float, float, float]  # quaternion w x y z
    instruction_text: str
    reference_path: Sequence[tuple[float, float, float]]
    goal_position: tuple[float, float, float]
    goal_radius: float
    gt_locations: Sequence[tuple[float, float, float]]  # the expert's positions per step


def to_json(ep: VlnceEpisode) -> dict:
    return {
        "episode_id": ep.episode_id,
        "scene_id": ep.scene_id,
        "start_position": list(ep.start_position),
        "start_rotation": list(ep.start_rotation),
        "instruction": {"instruction_text": ep.instruction_text},
        "reference_path": [list(p) for p in ep.reference_path],
        "goals": [{"position": list(ep.goal_position), "radius": ep.goal_radius}],
        "gt_locations": [list(p) for p in ep.gt_locations],
        "info": {"geodesic_distance_note": "metres; rotation is w x y z"},
    }


def write(path: str, episodes: Sequence[VlnceEpisode]) -> str:
    """Atomically write ``{"episodes": [...]}`` as gzip JSON."""
    doc = {"episodes": [to_json(e) for e in episodes]}
    tmp = path + ".tmp"
    with gzip.open(tmp, "wt") as f:
        json.dump(doc, f)
    os.replace(tmp, path)
    return path


def read(path: str) -> list[dict]:
    with gzip.open(path, "rt") as f:
        return json.load(f)["episodes"]
