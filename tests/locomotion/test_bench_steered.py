"""The locomotion benchmark's ``forward_steered`` mode (bench/locomotion.py) on hand-made
inputs: the wall probe ``obstacle_ahead`` (reach, heading, lateral offsets, probe height, mask)
and the row arithmetic of ``summarize`` for a steered row. The end-to-end rollout runs in the
benchmark itself (``--commands forward,forward_steered``); it costs a ~1-min compile on CPU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bench import locomotion as L
from vln_jax.world import physics


def _boxes(centers, halves, mask=None) -> physics.CollisionBoxes:
    c = jnp.asarray(centers, jnp.float32)  # [NP, 3]
    h = jnp.asarray(halves, jnp.float32)  # [NP, 3]
    m = jnp.ones(c.shape[0], bool) if mask is None else jnp.asarray(mask)
    return physics.CollisionBoxes(c, h, m)


WALL = _boxes([[1.0, 0.0, 0.5]], [[0.2, 1.0, 0.5]])  # x in [0.8, 1.2], 1 m tall


def _ahead(xy, yaw, boxes, reach) -> bool:
    return bool(
        L.obstacle_ahead(jnp.asarray(xy, jnp.float32), jnp.float32(yaw), boxes, jnp.float32(reach))
    )


def test_probe_sees_a_wall_only_within_reach_and_ahead():
    assert not _ahead([0, 0], 0.0, WALL, 0.5)  # probe points at x = 0.25, 0.5
    assert _ahead([0, 0], 0.0, WALL, 0.9)  # x = 0.9 is inside
    assert _ahead([0, 0], 0.0, WALL, 1.8)  # x = 0.9 (half-way) is inside, 1.8 is past it
    assert not _ahead([0, 0], np.pi, WALL, 0.9)  # facing away
    assert not _ahead([0, 0], np.pi / 2, WALL, 0.9)  # facing along the wall
    assert _ahead([1.0, -2.0], np.pi / 2, WALL, 1.0)  # walking up into its end (y = -1)
    masked = _boxes([[1.0, 0.0, 0.5]], [[0.2, 1.0, 0.5]], mask=[False])
    assert not _ahead([0, 0], 0.0, masked, 0.9)


def test_probe_lateral_offsets_and_height():
    # a thin post at y = 0.15..0.25: missed by the centre line, hit by the left probe (+0.15 m)
    post = _boxes([[0.5, 0.2, 0.5]], [[0.05, 0.05, 0.5]])
    assert _ahead([0, 0], 0.0, post, 0.5)
    far_post = _boxes([[0.5, 0.3, 0.5]], [[0.05, 0.05, 0.5]])  # y = 0.25..0.35: clear
    assert not _ahead([0, 0], 0.0, far_post, 0.5)
    low = _boxes([[0.5, 0.0, 0.05]], [[0.2, 0.5, 0.05]])  # 10 cm high: below the probe height
    assert not _ahead([0, 0], 0.0, low, 0.5)
    two = _boxes([[5.0, 5.0, 0.5], [0.5, 0.0, 0.5]], [[0.1, 0.1, 0.5], [0.1, 0.5, 0.5]])
    assert _ahead([0, 0], 0.0, two, 0.5)


def test_probe_vmaps_like_single_calls():
    xy = jnp.asarray([[0, 0], [0, 0], [1.0, -2.0]], jnp.float32)  # [3, 2]
    yaw = jnp.asarray([0.0, np.pi, np.pi / 2], jnp.float32)  # [3]
    reach = jnp.asarray([0.9, 0.9, 1.0], jnp.float32)  # [3]
    boxes = jax.tree.map(lambda x: jnp.stack([x] * 3), WALL)  # [3, 1, ...]
    got = jax.jit(jax.vmap(L.obstacle_ahead))(xy, yaw, boxes, reach)
    assert got.tolist() == [True, False, True]


def test_trunk_yaw_of_a_z_rotation():
    a = 0.7
    q = jnp.asarray([0, 0, 0.3, np.cos(a / 2), 0, 0, np.sin(a / 2)], jnp.float32)  # [7]
    assert float(L.trunk_yaw(q)) == pytest.approx(a, abs=1e-6)


def test_summarize_steered_row():
    table = np.asarray([[0.6, 0, 0], [0, 0, 0.5], [0, 0, -0.5], [0, 0, 0]], np.float32)
    n = np.asarray([80.0, 20.0, 0.0, 0.0])
    z = np.zeros(4)
    stats = L.Stats(
        n=n,
        vx=np.asarray([80 * 0.54, 0, 0, 0]),  # forward: 0.54 of 0.6 -> 10% error
        vy_abs=np.asarray([80 * 0.02, 20 * 0.02, 0, 0]),
        wz=np.asarray([0, 20 * 0.4, 0, 0]),  # turning: 0.4 of 0.5 -> 20% error
        speed=z,
        wz_abs=z,
        step_err=np.asarray([80 * 0.2, 20 * 0.3, 0, 0]),
        blocked=np.asarray([5.0, 0, 0, 0]),
    )
    row = L.summarize(stats, np.zeros(4, bool), np.zeros(4, bool), "forward_steered", table)
    assert row["forward_tracking_err"] == pytest.approx(0.1)
    assert row["turning_frac"] == pytest.approx(0.2)
    assert row["tracking_err"] == pytest.approx(0.8 * 0.1 + 0.2 * 0.2)  # weighted by steps
    assert row["drift_m_s"] == pytest.approx(0.02)
    assert row["blocked_frac"] == pytest.approx(5 / 105)
    assert row["pass_tracking"] is False and row["pass"] is False  # 12% > 10%
    assert "mean_vx_m_s" not in row


def test_summarize_reports_the_contact_only_rule_beside_the_recovery_rule():
    """``tracking_err`` leaves out the recovery window after a touch; the contact-only error
    (the rule before session 26) and the share of recovering steps are reported beside it."""
    table = np.asarray([[0.6, 0, 0], [0, 0, 0.5], [0, 0, -0.5], [0, 0, 0]], np.float32)
    z = np.zeros(4)
    stats = L.Stats(
        n=np.asarray([90.0, 0, 0, 0]), vx=np.asarray([90 * 0.6, 0, 0, 0]),  # free steps: exact
        vy_abs=z, wz=z, speed=z, wz_abs=z, step_err=z, blocked=np.asarray([60.0, 0, 0, 0]),
        recovering=np.asarray([30.0, 0, 0, 0]),
        n_contact_only=np.asarray([120.0, 0, 0, 0]),
        vx_contact_only=np.asarray([90 * 0.6 + 30 * 0.06, 0, 0, 0]),  # + 30 rebounding steps
        wz_contact_only=z,
    )
    row = L.summarize(stats, np.zeros(4, bool), np.zeros(4, bool), "forward", table)
    assert row["tracking_err"] == pytest.approx(0.0, abs=1e-6) and row["pass_tracking"]
    assert row["tracking_err_contact_only"] == pytest.approx(1 - (54 + 1.8) / 120 / 0.6)
    assert row["recovering_frac"] == pytest.approx(30 / 180)  # of every counted step
    assert row["blocked_frac"] == pytest.approx(60 / 180)


def test_contact_window_counts_steps_since_the_last_touch():
    """Touching at steps 1 and 5 with a 2-step recovery window: steps 2-3 and 6 are recovering,
    a robot that never touched stays at NEVER_TOUCHED, and recover=0 is the contact-only rule."""
    touches = [False, True, False, False, False, True, False]
    for recover, want in ((2, [0, 0, 1, 1, 0, 0, 1]), (0, [0] * 7)):
        since = jnp.full(2, L.NEVER_TOUCHED, jnp.int32)
        got, sinces = [], []
        for b in touches:
            since, rec = L.contact_window(jnp.asarray([b, False]), since, recover)
            got.append(int(rec[0]))
            sinces.append(int(since[0]))
            assert int(since[1]) == L.NEVER_TOUCHED and not bool(rec[1])
        assert got == want, (recover, got)
    assert sinces == [L.NEVER_TOUCHED, 0, 1, 2, 3, 0, 1]
