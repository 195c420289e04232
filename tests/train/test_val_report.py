"""The validation summary beyond accuracy (majority-class floor, collapse), hand-computed."""

import numpy as np
import pytest

from vln_jax.train.val_report import collapse_warning, summarise_confusion

NAMES = ["forward", "left", "right"]


def test_collapsed_onto_forward():
    # true rows x predicted columns: every step predicted forward (session 28's small baseline)
    conf = [[475, 0, 0], [260, 0, 0], [265, 0, 0]]
    s = summarise_confusion(conf, NAMES)
    assert s["accuracy"] == pytest.approx(0.475) and s["majority_accuracy"] == pytest.approx(0.475)
    assert s["majority_action"] == "forward" and s["dominant_prediction"] == "forward"
    assert s["collapsed"] and s["predicted_share"] == {"forward": 1.0, "left": 0.0, "right": 0.0}
    w = collapse_warning(s)
    assert "collapsed onto 'forward'" in w and "100.0%" in w and "0.475" in w


def test_learned_run_is_not_flagged():
    conf = [[40, 5, 5], [5, 20, 5], [5, 5, 10]]  # 70 of 100 right; floor 50 / 100
    s = summarise_confusion(conf, NAMES)
    assert s["accuracy"] == pytest.approx(0.70) and s["majority_accuracy"] == pytest.approx(0.50)
    assert s["above_majority"] == pytest.approx(0.20)
    assert s["predicted_share"]["left"] == pytest.approx(0.30) and not s["collapsed"]
    assert collapse_warning(s) is None


def test_at_the_floor_without_collapse_is_flagged():
    conf = [[30, 10, 10], [15, 10, 5], [15, 5, 0]]  # accuracy 0.40 < floor 0.50, predictions spread
    s = summarise_confusion(conf, NAMES)
    assert not s["collapsed"] and s["above_majority"] == pytest.approx(-0.10)
    assert "not above the majority-class floor 0.500" in collapse_warning(s)


def test_share_threshold_and_empty():
    conf = np.zeros((3, 3), np.int64)
    conf[:, 0] = [50, 30, 18]
    conf[1, 1] = 2  # 98 of 100 predictions are forward: exactly the threshold
    assert summarise_confusion(conf)["collapsed"] and summarise_confusion(conf)["dominant_prediction"] == "0"
    conf[1, 1], conf[1, 0] = 3, 29  # 97%
    assert not summarise_confusion(conf)["collapsed"]
    empty = summarise_confusion(np.zeros((4, 4)))
    assert empty["accuracy"] == 0.0 and not empty["collapsed"]


@pytest.mark.parametrize("conf, names, msg", [
    ([[1, 2, 3]], None, "square"),
    ([[1, -1], [0, 1]], None, ">= 0"),
    ([[1, 0], [0, 1]], NAMES, "3 names for 2 actions"),
])
def test_bad_input(conf, names, msg):
    with pytest.raises(ValueError, match=msg):
        summarise_confusion(conf, names)
