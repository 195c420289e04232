"""Step-by-step route instructions: segment tags from the semantic channel + a template grammar.

Following LH-VLN's NavGen: an expert trajectory is cut into turn / forward segments
(:mod:`vln_jax.nav.splitting`); each segment gets the (at most) 5 most frequent scene tags of
its frames (object categories and region names seen in the semantic channel; floor, wall and
ceiling dropped); a writer turns segments + tags + the target into one instruction, the target
always last. :class:`InstructionWriter` is the interface, so an LLM-backed writer can replace
:class:`TemplateWriter`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from vln_jax.nav.splitting import FORWARD, LEFT, RIGHT, Segment
from vln_jax.world.catalog import CAT_CEILING, CAT_FLOOR, CAT_VOID, CAT_WALL, CATEGORY_NAMES

TOP_K = 5
DROPPED = (CAT_VOID, CAT_FLOOR, CAT_WALL, CAT_CEILING)
MIN_PIXELS = 12  # a tag must cover this many pixels of a frame to count as seen there

_COLOURS = {
    "red": (0.8, 0.15, 0.15), "blue": (0.15, 0.35, 0.8), "yellow": (0.95, 0.8, 0.15),
    "green": (0.2, 0.6, 0.3), "purple": (0.55, 0.25, 0.65), "white": (0.92, 0.92, 0.9),
    "black": (0.12, 0.12, 0.12), "grey": (0.55, 0.55, 0.57), "brown": (0.5, 0.33, 0.2),
    "beige": (0.82, 0.72, 0.55),
}


def colour_name(rgb: Sequence[float]) -> str:
    """Nearest named colour of an rgb in [0, 1]."""
    c = np.asarray(rgb, np.float64)
    return min(_COLOURS, key=lambda k: float(np.sum((np.asarray(_COLOURS[k]) - c) ** 2)))


def frame_tags(semantic: np.ndarray, region_names: Sequence[str]) -> Counter:
    """Tags seen in one frame: semantic [H, W, 3] int (object, category, region) -> Counter of
    tag -> pixels. Object tags use the category name; region tags the room's name."""
    sem = np.asarray(semantic)
    tags: Counter = Counter()
    cats, counts = np.unique(sem[..., 1], return_counts=True)
    for c, n in zip(cats, counts):
        if int(c) not in DROPPED and 0 <= int(c) < len(CATEGORY_NAMES) and n >= MIN_PIXELS:
            tags[CATEGORY_NAMES[int(c)]] += int(n)
    regs, counts = np.unique(sem[..., 2], return_counts=True)
    for r, n in zip(regs, counts):
        if 0 <= int(r) < len(region_names) and n >= MIN_PIXELS:
            tags[region_names[int(r)]] += int(n)
    return tags


def segment_tags(semantic_frames: np.ndarray, segments: Sequence[Segment], region_names: Sequence[str],
                 top_k: int = TOP_K) -> list[list[str]]:
    """Per segment, its top_k tags by the number of its frames that show them (ties: pixels).

    semantic_frames [T, H, W, 3]: frame t is the observation after action t."""
    per_frame = [frame_tags(f, region_names) for f in semantic_frames]
    out = []
    for s in segments:
        frames = Counter()
        pixels = Counter()
        for t in range(s.start, min(s.end + 1, len(per_frame))):
            for tag, n in per_frame[t].items():
                frames[tag] += 1
                pixels[tag] += n
        ranked = sorted(frames, key=lambda k: (-frames[k], -pixels[k], k))
        out.append(ranked[:top_k])
    return out


@dataclass(frozen=True)
class Target:
    category: str  # e.g. "chair"
    region: str  # region name, e.g. "kitchen"
    rgb: tuple[float, float, float] | None = None


class InstructionWriter(Protocol):
    def write(self, segments: Sequence[Segment], tags: Sequence[Sequence[str]], start_region: str,
              target: Target, rng: np.random.Generator) -> str: ...


def _nice(tag: str) -> str:
    return tag.replace("_", " ")


def _region_type(name: str) -> str:
    """'living_room_3' -> 'living room'."""
    parts = name.split("_")
    if parts and parts[-1].isdigit():
        parts = parts[:-1]
    return " ".join(parts)


class TemplateWriter:
    """A varied template grammar; deterministic for a given rng state."""

    FORWARD_T = ("walk past the {o}", "go straight past the {o}", "continue forward towards the {o}",
                 "head on past the {o}")
    THROUGH_T = ("go through the {r}", "walk through the {r}", "cross the {r}")
    TURN_T = ("turn {d} at the {o}", "take a {d} by the {o}", "turn {d} near the {o}")
    TURN_BARE_T = ("turn {d}", "make a {d} turn")
    START_T = ("Walk out of the {r}", "Leave the {r}", "Start in the {r} and head out")
    END_T = ("stop by the {c}{o} in the {r}", "wait next to the {c}{o} in the {r}",
             "stop when you reach the {c}{o} in the {r}")

    def write(self, segments: Sequence[Segment], tags: Sequence[Sequence[str]], start_region: str,
              target: Target, rng: np.random.Generator) -> str:
        if len(segments) != len(tags):
            raise ValueError(f"{len(segments)} segments but {len(tags)} tag lists")
        pick = lambda opts: opts[int(rng.integers(len(opts)))]
        regions = {_region_type(start_region)}
        clauses = []
        for seg, tg in zip(segments, tags):
            objs = [t for t in tg if not any(t.startswith(r) for r in ("bedroom", "bathroom", "kitchen",
                    "living_room", "dining_room", "office", "hallway", "laundry_room"))]
            regs = [t for t in tg if t not in objs]
            new_regs = [r for r in regs if _region_type(r) not in regions]
            if seg.label in (LEFT, RIGHT):
                d = "left" if seg.label == LEFT else "right"
                clauses.append(pick(self.TURN_T).format(d=d, o=_nice(objs[0])) if objs
                               else pick(self.TURN_BARE_T).format(d=d))
            elif new_regs:
                r = _region_type(new_regs[0])
                regions.add(r)
                clauses.append(pick(self.THROUGH_T).format(r=r))
            elif objs:
                clauses.append(pick(self.FORWARD_T).format(o=_nice(objs[0])))
            else:
                clauses.append("walk forward")
        dedup = [c for i, c in enumerate(clauses) if i == 0 or c != clauses[i - 1]]
        colour = f"{colour_name(target.rgb)} " if target.rgb is not None else ""
        end = pick(self.END_T).format(c=colour, o=_nice(target.category), r=_region_type(target.region))
        start = pick(self.START_T).format(r=_region_type(start_region))
        body = ", ".join([start, *dedup[:6]])
        return f"{body} and {end}."


def write_instruction(actions: Sequence[str], semantic_frames: np.ndarray, region_names: Sequence[str],
                      start_region: str, target: Target, rng: np.random.Generator,
                      writer: InstructionWriter | None = None) -> tuple[str, list[Segment], list[list[str]]]:
    """Split, tag and write: returns (instruction, segments, tags)."""
    from vln_jax.nav.splitting import split_trajectory

    segs = split_trajectory(actions)
    tags = segment_tags(semantic_frames, segs, region_names)
    text = (writer or TemplateWriter()).write(segs, tags, start_region, target, rng)
    return text, segs, tags


__all__ = ["FORWARD", "InstructionWriter", "Target", "TemplateWriter", "colour_name", "frame_tags",
           "segment_tags", "write_instruction"]
