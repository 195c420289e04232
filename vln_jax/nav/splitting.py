"""LH-VLN's Trajectory Splitting Algorithm: an expert action sequence -> turn / forward segments.

1. Every window of 3 consecutive actions that holds >= 2 equal turns (two "turn left" or two
   "turn right") is a turn segment [i, i + 2] with that turn's label.
2. Segments of the same label merge when the next one starts at most 3 steps after the previous
   one ends (start <= end + 3). Where two segments of different labels overlap, the later one is
   cut to start after the earlier one ends (and dropped if nothing is left).
3. Gaps between segments (and before the first / after the last) longer than 2 steps become
   "move forward" segments; shorter gaps join the segment before them (or the first segment).
The segments then cover every step exactly once, in order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

FORWARD, LEFT, RIGHT, STOP = "move forward", "turn left", "turn right", "stop"
ACTIONS: tuple[str, ...] = (STOP, FORWARD, LEFT, RIGHT)  # ids 0..3 in long-horizon mode
WINDOW = 3
MERGE_GAP = 3
MIN_FILL = 3  # a gap of > 2 steps becomes a forward segment


@dataclass(frozen=True)
class Segment:
    start: int  # first step (inclusive)
    end: int  # last step (inclusive)
    label: str  # FORWARD, LEFT or RIGHT


def _turn_windows(actions: Sequence[str]) -> list[Segment]:
    out = []
    for i in range(len(actions) - WINDOW + 1):
        win = actions[i : i + WINDOW]
        for turn in (LEFT, RIGHT):
            if sum(a == turn for a in win) >= 2:
                out.append(Segment(i, i + WINDOW - 1, turn))
    return out


def _merge(segs: list[Segment]) -> list[Segment]:
    merged: list[Segment] = []
    for s in sorted(segs, key=lambda s: (s.start, s.end)):
        same = [k for k, m in enumerate(merged) if m.label == s.label]
        if same and s.start <= merged[same[-1]].end + MERGE_GAP and same[-1] == len(merged) - 1:
            m = merged[-1]
            merged[-1] = Segment(m.start, max(m.end, s.end), m.label)
            continue
        if merged and s.start <= merged[-1].end:  # overlaps a segment of the other label
            s = Segment(merged[-1].end + 1, s.end, s.label)
            if s.start > s.end:
                continue
        merged.append(s)
    return merged


def split_trajectory(actions: Sequence[str]) -> list[Segment]:
    """Segments covering ``actions`` (strings from ACTIONS; a final stop counts as forward)."""
    for a in actions:
        if a not in ACTIONS:
            raise ValueError(f"unknown action {a!r}; accepted: {list(ACTIONS)}")
    n = len(actions)
    if n == 0:
        return []
    turns = _merge(_turn_windows(actions))
    out: list[Segment] = []
    cursor = 0
    for s in turns + [Segment(n, n - 1, FORWARD)]:  # sentinel closes the last gap
        gap = s.start - cursor
        if gap >= MIN_FILL:
            out.append(Segment(cursor, s.start - 1, FORWARD))
        elif gap > 0:
            if out:
                p = out[-1]
                out[-1] = Segment(p.start, s.start - 1, p.label)
            elif s.start < n:
                s = Segment(cursor, s.end, s.label)
            else:  # the whole trajectory is shorter than a fill: one forward segment
                out.append(Segment(cursor, n - 1, FORWARD))
        if s.start < n:
            out.append(s)
            cursor = s.end + 1
    return out
