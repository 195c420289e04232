"""Evaluation bookkeeping with hand-computed values: long-horizon subtask NE / GT / TAR from a
trajectory, the LH-VLN summary over it, R2R rows, breakdowns, batches padding, the markdown."""

import math

import numpy as np
import pytest

from vln_jax.eval import episodes as E
from vln_jax.eval import report as R


def lh_trajectory():
    """3 subtasks. Decisions: fwd (d 5 -> 4), fwd (0.5), stop (subtask 0 ends at 0.5 m: success;
    now 6.0 m from goal 1), fwd (5.0), stop (subtask 1 ends at 5.0 m: failure; now 3.0 m from
    goal 2), fwd (2.5), then the budget ends (subtask 2 reached, never stopped)."""
    res = {"dist": np.array([5.0, 4.0, 0.5, 6.0, 5.0, 3.0, 2.5, 2.5]),
           "xy": np.array([[0, 0], [1, 0], [2, 0], [2, 0], [2, 1], [2, 1], [2, 2], [2, 2]], float),
           "valid": np.array([True] * 7 + [False]), "actions": np.array([1, 1, 0, 1, 0, 1]),
           "fell": False, "collisions": 1, "n_subtasks": 3,
           "subtask_success": np.array([True, False, False, False]),
           "subtask_ne": np.array([0.5, 5.0, np.inf, np.inf], np.float32), "gt_length": 5.0}
    subtask = np.array([0, 0, 0, 1, 1, 2, 2, 2])
    return res, subtask


def test_long_horizon_row_hand_computed():
    res, sub = lh_trajectory()
    r = R.lh_row(res, sub, np.array([2.0, 3.0, 5.0]), d_s=1.0)
    assert r["subtask_success"] == [1.0, 0.0, 0.0] and r["success"] == 0.0
    assert r["subtask_ne"] == [0.5, 5.0, 2.5]  # the last: distance at the end (reached, not stopped)
    assert r["subtask_gt"] == [5.0, 6.0, 3.0]  # where each subtask started
    # TAR = 1 - max(NE - 1, 0) / max(NE, GT): 1 - 0 = 1; 1 - 4/6; 1 - 1.5/3
    assert r["subtask_tar"] == pytest.approx([1.0, 1 - 4 / 6, 0.5])
    assert r["path_length"] == pytest.approx(4.0) and r["decisions"] == 6.0 and r["collisions"] == 1.0
    s = R.lh_summary([dict(r, mount="head")], d_s=1.0)
    # CSR: terms s_i (1 + (N-1) s_{i-1}) = [1 * 3, 0, 0] -> 3 / 9; CGT: weights [.2, .3, .5] -> .2 * 3 / 3
    assert s["sr"] == 0.0 and s["isr"] == pytest.approx(1 / 3)
    assert s["csr"] == pytest.approx(1 / 3) and s["cgt"] == pytest.approx(0.2)
    assert s["tar"] == pytest.approx((1.0 + 1 - 4 / 6 + 0.5) / 3)
    assert s["ne"] == pytest.approx((0.5 + 5.0 + 2.5) / 3)  # mean final NE of the subtasks reached
    # actions [1, 1, 0, 1, 0, 1]: 4 forward moves, 2 Stops
    assert r["action_counts"] == {"stop": 2, "move forward": 4, "turn left": 0, "turn right": 0}
    assert s["action_share"] == pytest.approx({"stop": 1 / 3, "move forward": 2 / 3, "turn left": 0.0,
                                               "turn right": 0.0})
    assert r["turn_pairs"] == {"turn_after_turn": 0, "reversed": 0} and s["turn_reversal_share"] is None


def test_action_shares_show_an_agent_spinning_in_place():
    """Two episodes: one spins (10 left turns), one walks (3 forward, 1 right, a Stop): shares are
    over all 15 decisions, not a mean of per-episode shares; a bad id names the field."""
    spin = {"action_counts": R.action_counts(np.full(10, 2))}
    walk = {"action_counts": R.action_counts([1, 1, 3, 1, 0])}
    assert spin["action_counts"]["turn left"] == 10 and walk["action_counts"]["stop"] == 1
    assert R.action_shares([spin, walk]) == pytest.approx(
        {"stop": 1 / 15, "move forward": 3 / 15, "turn left": 10 / 15, "turn right": 1 / 15})
    assert R.action_shares([{"action_counts": R.action_counts([])}])["stop"] == 0.0
    with pytest.raises(ValueError, match=r"actions: ids must be in \[0, 3\], got 0..4"):
        R.action_counts([0, 4])


def test_turn_pairs_tell_a_sweep_from_a_dither():
    """Env ids (stop 0, forward 1, left 2, right 3): a sweep (left, left, left) reverses nothing, a
    dither (left, right, left, right) reverses every turn after a turn; a forward move between two
    opposite turns is no reversal; the share is over all rows' pairs."""
    sweep = {"turn_pairs": R.turn_pairs([2, 2, 2, 1])}
    dither = {"turn_pairs": R.turn_pairs([2, 3, 2, 3])}
    assert sweep["turn_pairs"] == {"turn_after_turn": 2, "reversed": 0}
    assert dither["turn_pairs"] == {"turn_after_turn": 3, "reversed": 3}
    assert R.turn_pairs([2, 1, 3, 0, 2]) == {"turn_after_turn": 0, "reversed": 0}
    assert R.turn_pairs([]) == {"turn_after_turn": 0, "reversed": 0}
    assert R.turn_reversal_share([sweep, dither]) == pytest.approx(3 / 5)
    assert R.turn_reversal_share([{"turn_pairs": R.turn_pairs([1, 1])}]) is None


def test_unreached_subtasks_are_failures_with_tar_zero():
    res, sub = lh_trajectory()
    res = dict(res, n_subtasks=4)  # a fourth subtask the agent never reached
    r = R.lh_row(res, sub, np.array([2.0, 3.0, 5.0, 10.0]), d_s=1.0)
    assert r["subtask_ne"][3] is None and r["subtask_gt"][3] is None and r["subtask_tar"][3] == 0.0
    s = R.lh_summary([r], d_s=1.0)
    assert s["isr"] == pytest.approx(1 / 4) and s["tar"] == pytest.approx((1.0 + 1 - 4 / 6 + 0.5 + 0.0) / 4)
    assert s["ne"] == pytest.approx((0.5 + 5.0 + 2.5) / 3)  # the unreached subtask has no NE


def test_r2r_rows_summary_breakdown_and_markdown(tmp_path):
    # walks 3 m straight to 0.5 m from the goal: success, SPL = l_gt / max(l_gt, 3) = 2.5 / 3
    ok = {"dist": np.array([3.0, 2.0, 1.5, 0.5]), "xy": np.array([[0, 0], [1, 0], [2, 0], [3, 0]], float),
          "valid": np.ones(4, bool), "actions": np.ones(3, int), "fell": False, "collisions": 0, "gt_length": 2.5}
    # stays: failure, progress (d0 - d + 1) / d0 = 1 / 4
    stay = dict(ok, dist=np.array([4.0, 4.0, 4.0, 4.0]), xy=np.zeros((4, 2)), fell=True)
    rows = [dict(R.r2r_row(ok, 1.0), mount="head"), dict(R.r2r_row(stay, 1.0), mount="mast")]
    assert rows[0]["spl"] == pytest.approx(2.5 / 3) and rows[0]["progress"] == 1.0
    assert rows[1]["progress"] == pytest.approx(0.25) and rows[1]["fell"] == 1.0
    s = R.summarize(rows, long_horizon=False, d_s=1.0)
    assert s["overall"]["success"] == 0.5 and s["overall"]["episodes"] == 2
    assert rows[0]["turn_pairs"] == {"turn_after_turn": 0, "reversed": 0} and s["overall"]["turn_reversal_share"] is None
    assert s["overall"]["action_share"]["move forward"] == 1.0 and s["by_mount"]["mast"]["action_share"]["stop"] == 0.0
    assert s["by_mount"]["head"]["success"] == 1.0 and s["by_mount"]["mast"]["ne"] == 4.0
    assert R.finite(s) and not R.finite({"a": [1.0, math.nan]})
    res = {"agent": "oracle", "split": "unseen", "long_horizon": False, "summary": s, "expert_recorded": s["overall"],
           "houses": {"eval": [1, 2], "train_known": None}, "data": "/d", "episodes": 2, "available": 9,
           "dataset_hash": "ab" * 32, "success_distance": 1.0, "decisions": 160, "policy": "standing",
           "notes": ["a note"], "timing": {"episodes_per_s": 3.0, "rollout_s": 1.0, "first_batch_s": 0.5}}
    md = open(R.write_markdown(str(tmp_path / "r.md"), res)).read()
    assert "| oracle | unseen | all | 2 | 0.500 | 0.500 |" in md and "| oracle | unseen | mount=mast | 1 |" in md
    assert "expert (dataset, recorded)" in md and "- a note" in md


def test_batches_pad_the_last_batch():
    b = E.batches(5, 2)
    assert [real for _, real in b] == [2, 2, 1]
    assert [i.tolist() for i, _ in b] == [[0, 1], [2, 3], [4, 4]]
    assert [i.tolist() for i, _ in E.batches(2, 4)] == [[0, 1, 1, 1]]


def test_render_poses_pads_to_a_length_bucket_and_equals_one_by_one():
    """Video frames: 3 and 5 poses both run the 8-pose program (one compile), padding is cut
    off, and each frame equals ``render.render`` at that pose's camera (to float32 rounding: a
    separate program, fused differently; RGB within 1 of 255). Generated house 2 at 16x16 (the
    test datasets' camera): the 8-pose program is the one tests/eval/test_evaluate_lh.py's
    videos compile and the reference tests/nav/test_env.py's mount render, so in the suite both
    come from the persistent compilation cache."""
    import jax.numpy as jnp

    from tests import helpers
    from vln_jax.config import CameraConfig
    from vln_jax.sim_jit import sim_jit
    from vln_jax.world import camera, render

    cam = CameraConfig(width=16, height=16)
    g = helpers.goal_house(2)
    house = g.scene
    R._RENDER.pop(cam, None)
    # the reference: render.render at one camera pose, jitted on its own (one compile for the 8
    # frames; eager op-by-op rendering took ~40 s on CPU)
    single = sim_jit(render.render, static_argnums=3)
    cells = np.argwhere(g.clear)  # open floor (tests/helpers.py)
    xy = g.centers[tuple(cells[np.linspace(0, len(cells) - 1, 5).astype(int)].T)]  # [5, 2]
    pos = np.concatenate([xy, np.full((5, 1), 0.3)], 1).astype(np.float32)  # [5, 3]
    yaw = np.linspace(0.0, 2.0, 5)
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1).astype(np.float32)  # [5, 4]
    for t in (3, 5):
        rgb, depth = R.render_poses(house, pos[:t], quat[:t], cam)
        assert rgb.shape == (t, 16, 16, 3) and rgb.dtype == np.uint8 and depth.shape == (t, 16, 16)
        for i in range(t):
            fr = single(house, *camera.camera_pose(jnp.asarray(pos[i]), jnp.asarray(quat[i]), cam.mount), cam)
            np.testing.assert_allclose(rgb[i].astype(np.int16), np.asarray(fr.rgb).astype(np.int16), atol=1)
            np.testing.assert_allclose(depth[i], np.asarray(fr.depth), rtol=1e-5, atol=1e-6)
    assert R._RENDER[cam]._cache_size() == 1  # 3 and 5 poses: one program
