"""bench.turn_probe's summary arithmetic (the rollout itself is bench.locomotion's, tested there)."""

import numpy as np
import pytest

from bench import turn_probe as T


def test_summary_rates_errors_and_worst_command():
    envs, seconds = 2, 4.0
    table = np.array([[0.6, 0, 0], [0, 0, 0.5], [0, 0, -0.5], [0, 0, 0]], np.float32)
    # per env: yaw turned (rad) and forward distance (m) over the 4 s
    turned = np.array([0.0, 0.0, 1.8, 2.0, -1.6, -1.6, 0.0, 0.0])  # left 0.475, right -0.4 rad/s
    fwd = np.array([2.4, 2.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # forward 0.625 m/s
    fell = np.array([False, False, False, False, False, True, False, False])
    s = T.summarize(turned, fwd, fell, table, envs, seconds)
    assert s["forward"]["forward"] == pytest.approx(0.625)
    assert s["forward"]["err"] == pytest.approx(0.025 / 0.6)
    assert s["turn_left"]["yaw_rate"] == pytest.approx(0.475)
    assert s["turn_left"]["err"] == pytest.approx(0.05)
    assert s["turn_right"]["err"] == pytest.approx(0.2)
    assert s["turn_right"]["fell"] == 0.5
    assert "err" not in s["stand"]
    assert s["worst_err"] == pytest.approx(0.2)
