"""Training data: unseen-house split, scene ids from episode folders, instruction truncation
and empty instructions, action counts."""

import json
import os

import numpy as np
import pytest

from vln_jax.data.go2_matterport import Go2Episode
from vln_jax.model.tokenizer import Tokenizer, train_vocab
from vln_jax.model.vision_config import vision_preset
from vln_jax.train import data as data_mod


def test_split_by_scene_hand_example():
    # 10 episodes in 4 houses: a x2, b x3, c x1, d x4; 20% -> at least 2 validation episodes
    scenes = ["a", "a", "b", "b", "b", "c", "d", "d", "d", "d"]
    for seed in range(6):
        tr, va = data_mod.split_by_scene(scenes, seed=seed)
        assert len(tr) + len(va) == 10 and not set(tr) & set(va)
        val_houses = {scenes[i] for i in va}
        assert not val_houses & {scenes[i] for i in tr}, "a validation house is seen in training"
        assert len(va) >= 2 and len(tr) >= 1
        assert all(scenes[i] in val_houses for i in range(10) if i in set(va))
        assert np.array_equal(va, np.sort(va))
        tr2, va2 = data_mod.split_by_scene(scenes, seed=seed)
        assert np.array_equal(va, va2) and np.array_equal(tr, tr2), "not deterministic"
    picks = {tuple(data_mod.split_by_scene(scenes, seed=s)[1]) for s in range(20)}
    assert len(picks) > 1, "the seed does not change the split"
    # two houses: one each way, whatever the fraction
    tr, va = data_mod.split_by_scene(["x", "y", "y"], seed=0, val_fraction=0.9)
    assert len({("x", "y", "y")[i] for i in va}) == 1 and len(tr) >= 1
    with pytest.raises(ValueError, match="at least 2 houses"):
        data_mod.split_by_scene(["a", "a", "a"])


def test_scene_ids_from_episode_folders(tmp_path):
    dirs = []
    for k in range(4):
        d = tmp_path / f"ep_{k}"
        d.mkdir()
        dirs.append(str(d))
    (tmp_path / "ep_0" / "scene.txt").write_text("\nhouse_1017\n")
    (tmp_path / "ep_1" / "meta.json").write_text(json.dumps({"house_seed": 1018}))
    (tmp_path / "ep_2" / "episode.json").write_text(json.dumps({"scene_id": "kitchen_world"}))
    assert [data_mod.read_scene_id(d) for d in dirs] == ["house_1017", "house_1018", "kitchen_world", None]
    eps = [Go2Episode(d, "go", ("Move forward",), np.zeros((1, 4, 4, 3), np.uint8),
                      np.zeros((1, 4, 4), np.float32)) for d in dirs]
    assert data_mod.scene_ids(eps[:3]) == ["house_1017", "house_1018", "kitchen_world"]
    with pytest.raises(ValueError, match=r"1 of 4 episode folders carry none .*ep_3.*scene.txt"):
        data_mod.scene_ids(eps)
    (tmp_path / "ep_3" / "scene.txt").write_text("  \n")
    with pytest.raises(ValueError, match="scene.txt: empty"):
        data_mod.read_scene_id(dirs[3])
    (tmp_path / "ep_3" / "scene.txt").unlink()
    (tmp_path / "ep_3" / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="meta.json: not valid JSON"):
        data_mod.read_scene_id(dirs[3])


def _episode(path, instruction, t=2):
    rng = np.random.default_rng(0)
    return Go2Episode(path, instruction, ("Move forward", "Turn left", "Turn right")[:t],
                      rng.integers(0, 256, (t, 16, 16, 3), dtype=np.uint8),
                      rng.uniform(0.5, 3.0, (t, 16, 16)).astype(np.float32))


@pytest.fixture(scope="module")
def tok(tmp_path_factory):
    path = tmp_path_factory.mktemp("vocab") / "vocab.txt"
    return Tokenizer.from_vocab(train_vocab(["walk to the door and turn left"], 200, path))


def test_long_instruction_truncated_with_warning_count(tok):
    vc = vision_preset("small")
    long = " ".join(["walk to the door"] * 30)  # 120 word pieces > 78
    eps = [_episode("/d/ep_0", long), _episode("/d/ep_1", "turn left", t=3),
           _episode("/d/ep_2", long + " and turn left")]
    with pytest.warns(UserWarning, match=r"2 of 3 instructions have more than 78 word pieces and "
                                         r"were truncated to max_len=80"):
        arr = data_mod.encode_episodes(eps, tok, vc, max_len=80)
    assert arr.num_truncated == 2
    assert arr.ids.shape == (3, 80) and arr.lang_mask[0].all() and arr.lang_mask[1].sum() == 4
    assert arr.ids[0, -1] == tok.sep_id and arr.ids[0, 0] == tok.cls_id
    assert arr.valid.sum(1).tolist() == [2, 3, 2] and arr.t_max == 3 and len(arr.frames) == 7
    assert arr.take([1]).ids.shape == (1, 80)


def test_batches_hold_raw_rows_and_preprocess_like_the_evaluator(tok):
    """Frames are kept raw and unpadded (7 bytes a pixel); a batch pads them to [B, T] and
    preprocesses each real step exactly as one frame at a time would be, zeros elsewhere."""
    vc = vision_preset("small")
    eps = [_episode("/d/ep_0", "go", t=2), _episode("/d/ep_1", "turn left", t=3), _episode("/d/ep_2", "go")]
    eps[2] = Go2Episode("/d/ep_2", "go", eps[2].actions, eps[2].rgbs[::-1].copy(), eps[2].depths[::-1] + 1.0)
    arr = data_mod.encode_episodes(eps, tok, vc, max_len=80)
    assert arr.row_start.tolist() == [0, 2, 5] and arr.frames.nbytes == 7 * 16 * 16 * 7
    raw = arr.raw_batch([2, 1])
    assert raw["rgb_raw"].shape == (2, 3, 16, 16, 3) and raw["rgb_raw"].dtype == np.uint8
    np.testing.assert_array_equal(raw["rgb_raw"][0, :2], eps[2].rgbs)
    np.testing.assert_array_equal(raw["depth_raw"][1], eps[1].depths)
    assert not raw["rgb_raw"][0, 2].any() and not raw["depth_raw"][0, 2].any()
    b = arr.batch([2, 1])
    one = data_mod.preprocess_fn(vc)
    for k, (i, n) in enumerate(((2, 2), (1, 3))):
        r, d = one(eps[i].rgbs[:n], eps[i].depths[:n])
        np.testing.assert_array_equal(b["rgb"][k, :n], np.asarray(r))
        np.testing.assert_array_equal(b["depth"][k, :n], np.asarray(d))
    assert b["rgb"].shape == (2, 3, vc.image_height, vc.image_width, 3)
    assert not b["rgb"][0, 2].any() and not b["depth"][0, 2].any(), "padding is not zero"
    assert b["actions"].tolist() == [[0, 1, 0], [0, 1, 2]] and b["valid"].sum(1).tolist() == [2, 3]
    sub = arr.take([2])
    assert sub.frames is arr.frames
    np.testing.assert_array_equal(sub.batch([0])["rgb"][0], b["rgb"][0])


def test_empty_instruction_names_the_episode(tok):
    vc = vision_preset("small")
    for text, msg in (("   ", "empty instruction"), ("\u200b", "yields no tokens|empty instruction")):
        with pytest.raises(ValueError, match=rf"episode '/d/ep_7': .*({msg})"):
            data_mod.encode_episodes([_episode("/d/ep_0", "go"), _episode("/d/ep_7", text)], tok, vc, 80)


def test_action_counts():
    actions = np.array([[0, 0, 1, 2], [2, 2, 0, 0]])
    valid = np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)
    # valid steps: 0, 0, 1 | 2, 2 -> forward 2, left 1, right 2
    assert data_mod.action_counts(actions, valid, 3).tolist() == [2, 1, 2]
    assert data_mod.action_counts(actions, valid, 4).tolist() == [2, 1, 2, 0]


def test_folder_without_scene_is_not_an_error_for_episode_split(tmp_path):
    os.makedirs(tmp_path / "ep")
    assert data_mod.read_scene_id(str(tmp_path / "ep")) is None


def test_prefetcher_returns_the_asked_batch_and_peek_does_not_advance():
    calls = []

    def fetch(idx):
        calls.append(tuple(int(i) for i in idx))
        return {"idx": np.asarray(idx).copy()}

    b = data_mod.Batcher(10, 3, seed=1)
    ref = data_mod.Batcher(10, 3, seed=1)
    pre = data_mod.Prefetcher(fetch)
    for _ in range(7):  # crosses two epochs (the incomplete tail is dropped)
        idx = b.next()
        np.testing.assert_array_equal(b.peek(), ref.__class__(10, 3, 1, **b.state()).next())
        out = pre.get(idx, b.peek())
        np.testing.assert_array_equal(out["idx"], ref.next())
    # a prefetched batch that is not asked for is dropped and the asked one fetched
    out = pre.get(np.array([9, 8, 7]))
    assert out["idx"].tolist() == [9, 8, 7] and calls[-1] == (9, 8, 7)
    pre.close()
    assert len(calls) == 7 + 1 + 1  # 7 asked (1 fetched now, 6 prefetched), 1 wasted, 1 fetched now

    def broken(idx):
        if 1 in idx:
            raise ValueError("episode 1: bad frame")
        return idx

    pre = data_mod.Prefetcher(broken)
    assert pre.get(np.array([0]), np.array([1])).tolist() == [0]  # [1] fails in the background
    with pytest.raises(ValueError, match="episode 1: bad frame"):  # and surfaces when asked for
        pre.get(np.array([1]))
    pre.close()
