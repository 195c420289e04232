"""Trajectory Splitting Algorithm against hand-computed segmentations."""

import pytest

from vln_jax.nav.splitting import FORWARD as F
from vln_jax.nav.splitting import LEFT as L
from vln_jax.nav.splitting import RIGHT as R
from vln_jax.nav.splitting import STOP as S
from vln_jax.nav.splitting import Segment, split_trajectory


def segs(*triples):
    return [Segment(a, b, lab) for a, b, lab in triples]


def test_all_forward_is_one_segment():
    assert split_trajectory([F] * 6) == segs((0, 5, F))


def test_turn_in_the_middle():
    # F F F L L F F F F
    # windows with >= 2 lefts: [2,4] (F L L), [3,5] (L L F) -> merged [2,5]
    # gap before: steps 0-1 (2 steps, too short) -> joins the turn: [0,5] left
    # gap after: steps 6-8 (3 steps) -> forward
    assert split_trajectory([F, F, F, L, L, F, F, F, F]) == segs((0, 5, L), (6, 8, F))


def test_long_forward_then_turn_then_forward():
    # F F F F L F L F F F F
    # windows: [2,4] F F L (1 left) no; [3,5] F L F no; [4,6] L F L yes -> [4,6]; [5,7] F L F no
    # gap 0-3 (4 steps) forward; after 7-10 (4 steps) forward
    assert split_trajectory([F, F, F, F, L, F, L, F, F, F, F]) == segs((0, 3, F), (4, 6, L), (7, 10, F))


def test_same_label_segments_merge_within_3_steps():
    # R R F F F F R R F F F
    # turn windows: [0,2] R R F; then [5,7] F R R, [6,8] R R F -> [5,8]
    # [5,8] starts at 5 <= 2 + 3 -> merge into [0,8] right; after: 9-10 (2 steps) joins it
    assert split_trajectory([R, R, F, F, F, F, R, R, F, F, F]) == segs((0, 10, R))


def test_same_label_segments_far_apart_stay_separate_with_forward_between():
    # L L F F F F F F L L
    # windows: [0,2] L L F; [7,9] F L L -> 7 > 2 + 3: no merge
    # gap 3-6 (4 steps) -> forward
    assert split_trajectory([L, L, F, F, F, F, F, F, L, L]) == segs((0, 2, L), (3, 6, F), (7, 9, L))


def test_left_then_right_overlap_is_cut():
    # L L R R F F F
    # windows: [0,2] L L R -> left; [1,3] L R R -> right; [2,4] R R F -> right
    # merge: left [0,2]; right [1,3] overlaps -> cut to [3,3]; right [2,4] merges (same label,
    # 2 <= 3 + 3) -> right [3,4]; gap 5-6 (2 steps) joins it -> [3,6]
    assert split_trajectory([L, L, R, R, F, F, F]) == segs((0, 2, L), (3, 6, R))


def test_single_turns_do_not_make_segments_and_stop_is_forward():
    # F L F R F F S: no window has two equal turns -> one forward segment
    assert split_trajectory([F, L, F, R, F, F, S]) == segs((0, 6, F))


def test_short_and_empty_and_bad():
    assert split_trajectory([]) == []
    assert split_trajectory([L, L]) == segs((0, 1, F))  # no full window
    with pytest.raises(ValueError, match="unknown action"):
        split_trajectory([F, "jump"])


def test_segments_cover_every_step_once():
    import random

    rng = random.Random(0)
    for _ in range(200):
        acts = [rng.choice([F, F, F, L, R]) for _ in range(rng.randint(1, 40))]
        out = split_trajectory(acts)
        assert out[0].start == 0 and out[-1].end == len(acts) - 1
        for a, b in zip(out, out[1:]):
            assert b.start == a.end + 1
