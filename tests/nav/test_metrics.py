"""Metrics against hand-computed values (the arithmetic is in the comments)."""

import numpy as np
import pytest

from vln_jax.nav.metrics import aggregate, breakdown, episode_metrics, long_horizon_metrics, tar


def test_successful_episode():
    # start 5 m from the goal, ends 0.5 m away: success, progress 1
    # path: (0,0) -> (3,0) -> (3,4): length 3 + 4 = 7; gt 5.6 -> SPL = 5.6 / 7 = 0.8
    m = episode_metrics([5.0, 3.0, 0.5], [[0, 0], [3, 0], [3, 4]], [True, True, True], 5.6)
    assert m["success"] == 1 and m["oracle_success"] == 1
    assert m["ne"] == 0.5 and m["path_length"] == pytest.approx(7.0)
    assert m["spl"] == pytest.approx(0.8) and m["progress"] == 1.0


def test_failed_episode_progress_and_oracle():
    # d0 = 8, passes 0.9 m from the goal (oracle success), ends at 3 m: progress (8 - 3 + 1) / 8
    # = 0.75, SPL 0; the padded 4th step is ignored
    m = episode_metrics([8.0, 0.9, 3.0, 99.0], [[0, 0], [1, 0], [2, 0], [50, 0]], [1, 1, 1, 0], 8.0)
    assert m["success"] == 0 and m["oracle_success"] == 1 and m["spl"] == 0
    assert m["progress"] == pytest.approx(0.75) and m["ne"] == 3.0 and m["path_length"] == 2.0


def test_spl_shorter_path_than_gt_is_capped_at_one():
    m = episode_metrics([2.0, 0.2], [[0, 0], [1.5, 0]], [1, 1], 2.0)  # 2 / max(2, 1.5) = 1
    assert m["spl"] == 1.0


def test_aggregate_and_breakdown():
    rows = [{"success": 1.0, "ne": 0.5, "len": 2}, {"success": 0.0, "ne": 3.5, "len": 3},
            {"success": 1.0, "ne": 0.0, "len": 2}]
    agg = aggregate([{k: r[k] for k in ("success", "ne")} for r in rows])
    assert agg["success"] == pytest.approx(2 / 3) and agg["ne"] == pytest.approx(4 / 3)
    by = breakdown(rows, "len", lambda rs: len(rs))
    assert by == {"2": 2, "3": 1}


def test_long_horizon_hand_computed():
    # task A: N = 2, s = (1, 1): CSR = [1*(1+1*1) + 1*(1+1*1)] / 4 = 1; CGT = (0.5*2 + 0.5*2)/2 = 1
    # task B: N = 3, s = (1, 0, 1), gt steps (10, 20, 10):
    #   terms: s0 (1 + 2*1) = 3, s1 = 0, s2 (1 + 2*s1) = 1 -> CSR = 4 / 9
    #   CGT = (0.25*3 + 0.5*0 + 0.25*1) / 3 = 1 / 3
    # task C: N = 2, s = (0, 1): terms 0, 1*(1 + 1*0) = 1 -> CSR = 1/4; CGT with gt (1, 3):
    #   (0.75 * 1) / 2 = 0.375
    # SR = (1 + 0 + 0)/3; ISR = 5 / 7; CSR = (1 + 4/9 + 1/4)/3; CGT = (1 + 1/3 + 0.375)/3
    # TAR: A: NE 0.5 (<1) -> 1, 1; B: NE 0.2 -> 1; NE 4 with GT 6 -> 1 - 3/6 = 0.5; NE 0 GT 0 -> 1
    #      C: never reached -> 0; NE 0.9 -> 1  => mean = (1+1+1+0.5+1+0+1)/7 = 5.5/7
    m = long_horizon_metrics(
        successes=[[1, 1], [1, 0, 1], [0, 1]],
        gt_steps=[[5, 5], [10, 20, 10], [1, 3]],
        ne=[[0.5, 0.5], [0.2, 4.0, 0.0], [None, 0.9]],
        gt_dist=[[3.0, 4.0], [5.0, 6.0, 0.0], [None, 2.0]],
    )
    assert m["sr"] == pytest.approx(1 / 3)
    assert m["isr"] == pytest.approx(5 / 7)
    assert m["csr"] == pytest.approx((1 + 4 / 9 + 1 / 4) / 3)
    assert m["cgt"] == pytest.approx((1 + 1 / 3 + 0.375) / 3)
    assert m["tar"] == pytest.approx(5.5 / 7)


def test_tar_edge_cases():
    assert tar(0.0, 0.0) == 1.0
    assert tar(2.0, 0.0) == 0.0
    assert tar(10.0, 4.0) == pytest.approx(1 - 9 / 10)
    assert tar(0.5, 4.0) == 1.0


def test_bad_input():
    with pytest.raises(ValueError, match="mismatched"):
        long_horizon_metrics([[1, 0]], [[1]], [[0.1, 0.2]], [[1.0, 1.0]])
    with pytest.raises(ValueError, match="start step"):
        episode_metrics([1.0], [[0, 0]], [False], 1.0)
    assert np.isfinite(episode_metrics([0.0], [[0, 0]], [True], 0.0)["spl"])
