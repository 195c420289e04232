"""VLN-Go2-Matterport folders (export / import, numeric frame order, malformed folders) and
VLN-CE JSON export."""

import os

import numpy as np
import pytest

from vln_jax.data import go2_matterport as g2
from vln_jax.data import vlnce


def _episode(n=12, seed=0):
    rng = np.random.default_rng(seed)
    rgbs = rng.integers(0, 256, size=(n, 8, 10, 3), dtype=np.uint8)
    depths = rng.uniform(0, 10, size=(n, 8, 10)).astype(np.float32)
    acts = [g2.ACTION_STRINGS[i % 3] for i in range(n)]
    return acts, rgbs, depths


def test_round_trip_orders_frames_by_number(tmp_path):
    acts, rgbs, depths = _episode(12)  # frames 0..11: text order would put rgb_10 before rgb_2
    p = g2.write_episode(str(tmp_path / "ep_0"), "Walk to the sofa.", acts, rgbs, depths)
    ep = g2.read_episode(p)
    assert ep.instruction == "Walk to the sofa." and ep.actions == tuple(acts)
    np.testing.assert_array_equal(ep.rgbs, rgbs)
    np.testing.assert_array_equal(ep.depths, depths)
    assert ep.depths.dtype == np.float32


def test_reads_source_layout_written_by_hand(tmp_path):
    """A folder as the source pipeline writes it (no helper involved)."""
    import cv2

    d = tmp_path / "source_ep"
    (d / "rgbs").mkdir(parents=True)
    (d / "depths").mkdir()
    (d / "instructions.txt").write_text("Go forward then turn left.\n")
    (d / "actions.txt").write_text("Move forward\nTurn left\n")
    for t in range(2):
        cv2.imwrite(str(d / "rgbs" / f"rgb_{t}.png"), np.full((4, 4, 3), 10 * t, np.uint8))
        np.save(d / "depths" / f"depth_{t}.npy", np.full((4, 4), float(t), np.float32))
    ep = g2.read_episode(str(d))
    assert ep.actions == ("Move forward", "Turn left") and ep.depths[1, 0, 0] == 1.0


@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda d: os.remove(os.path.join(d, "actions.txt")), "missing actions.txt"),
        (lambda d: open(os.path.join(d, "actions.txt"), "a").write("Jump\n"), "unknown action 'Jump'"),
        (lambda d: os.remove(os.path.join(d, "rgbs", "rgb_3.png")), "rgb frames are not numbered"),
        (lambda d: open(os.path.join(d, "actions.txt"), "a").write("Turn left\n"), "actions but"),
        (lambda d: open(os.path.join(d, "depths", "depth_2.npy"), "wb").write(b"garbage"), "not a readable .npy"),
        (lambda d: open(os.path.join(d, "rgbs", "rgb_1.png"), "wb").write(b"\x89PNG broken"), "not a readable PNG"),
    ],
)
def test_malformed_folder_named_and_rest_still_loads(tmp_path, damage, reason):
    root = tmp_path / "ds"
    for k in range(3):
        g2.write_episode(str(root / f"ep_{k}"), f"Instruction {k}.", *_episode(5, seed=k))
    damage(str(root / "ep_1"))
    eps, errors = g2.read_dataset(str(root))
    assert [os.path.basename(e.path) for e in eps] == ["ep_0", "ep_2"]
    assert len(errors) == 1 and "ep_1" in errors[0] and reason in errors[0], errors


def test_write_rejects_bad_input(tmp_path):
    acts, rgbs, depths = _episode(3)
    with pytest.raises(ValueError, match="unknown action"):
        g2.write_episode(str(tmp_path / "x"), "ok", ["Fly"] * 3, rgbs, depths)
    with pytest.raises(ValueError, match="3 actions, 2 rgb"):
        g2.write_episode(str(tmp_path / "x"), "ok", acts, rgbs[:2], depths)
    with pytest.raises(ValueError, match="one non-empty line"):
        g2.write_episode(str(tmp_path / "x"), "  ", acts, rgbs, depths)
    assert not os.path.exists(tmp_path / "x")


def test_dataset_sorted_numerically(tmp_path):
    for k in (10, 2, 1):
        g2.write_episode(str(tmp_path / f"ep_{k}"), "i.", *_episode(2, seed=k))
    eps, errors = g2.read_dataset(str(tmp_path))
    assert [os.path.basename(e.path) for e in eps] == ["ep_1", "ep_2", "ep_10"] and not errors


def test_vlnce_export(tmp_path):
    ep = vlnce.VlnceEpisode(3, "house_17", (1.0, 2.0, 0.0), (1.0, 0.0, 0.0, 0.0), "Go to the sofa.",
                            [(1.0, 2.0, 0.0), (3.0, 2.0, 0.0)], (3.5, 2.0, 0.4), 1.0, [(1.0, 2.0, 0.0)])
    p = vlnce.write(str(tmp_path / "val.json.gz"), [ep])
    (doc,) = vlnce.read(p)
    assert doc["episode_id"] == 3 and doc["instruction"]["instruction_text"] == "Go to the sofa."
    assert doc["goals"] == [{"position": [3.5, 2.0, 0.4], "radius": 1.0}]
    assert doc["start_rotation"] == [1.0, 0.0, 0.0, 0.0] and len(doc["reference_path"]) == 2
    for key in ("scene_id", "start_position", "gt_locations"):
        assert key in doc
