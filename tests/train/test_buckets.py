"""Length buckets: edges, bucketed batches (one bucket each, an epoch covers the data, resume),
batches padded to their bucket's edge, and a training run that uses them (CPU, small preset)."""

import json
import os

import numpy as np
import pytest

from vln_jax.train import data as data_mod


def _padded(lens, edges):
    return int(sum(edges[g] for g in data_mod.bucket_groups(lens, edges)))


def test_bucket_edges_minimise_the_padded_steps():
    lens = np.r_[np.full(50, 10), np.full(30, 30), np.full(20, 150)]
    assert data_mod.bucket_edges(lens, 1, 157) == [150]  # the longest episode
    e3 = data_mod.bucket_edges(lens, 3, 157)
    assert e3 == [16, 32, 150]  # each group at its rounded-up length
    assert data_mod.bucket_edges(np.full(9, 40), 4, 64) == [40]  # one length: one bucket
    assert np.bincount(data_mod.bucket_groups(lens, e3)).tolist() == [50, 30, 20]
    # brute force over every pair of candidate edges below the longest: nothing pads less
    rng = np.random.default_rng(3)
    lens = np.minimum(rng.gamma(3.0, 14.0, 400).astype(int) + 5, 157)
    top = int(lens.max())
    e = data_mod.bucket_edges(lens, 3, 157)
    assert len(e) == 3 and e[-1] == top and all(x % 8 == 0 for x in e[:-1])
    cands = range(8, top, 8)
    brute = min(_padded(lens, [a, b, top]) for a in cands for b in cands if a < b and a >= lens.min())
    assert _padded(lens, e) == brute < _padded(lens, [top])
    for bad in (0, 65, 2.5):
        with pytest.raises(ValueError, match="t_buckets="):
            data_mod.bucket_edges(lens, bad, 157)
    with pytest.raises(ValueError, match="<= t_max=100"):
        data_mod.bucket_edges(lens, 2, 100)


def test_bucketed_batcher_draws_within_buckets_covers_an_epoch_and_resumes():
    rng = np.random.default_rng(0)
    groups = rng.integers(0, 3, 53)  # 3 buckets of random sizes
    b = data_mod.Batcher(53, 4, seed=7, groups=groups)
    per_epoch = 53 // 4
    epochs = [[b.next() for _ in range(per_epoch)] for _ in range(3)]
    assert b.epoch == 2
    for batches in epochs:
        seen = np.concatenate(batches)
        assert len(set(seen.tolist())) == len(seen) == per_epoch * 4  # no repeats; < B dropped
        mixed = [x for x in batches if len(set(groups[x].tolist())) > 1]
        assert len(mixed) <= 2  # only the pooled leftovers of the 3 buckets can mix
    assert not all(np.array_equal(x, y) for x, y in zip(epochs[0], epochs[1], strict=True))
    # resume mid-epoch: the same batches follow; peek is the next batch
    c = data_mod.Batcher(53, 4, seed=7, groups=groups)
    for _ in range(5):
        c.next()
    d = data_mod.Batcher(53, 4, 7, **c.state(), groups=groups)
    assert np.array_equal(d.peek(), d.next())
    assert all(np.array_equal(x, y) for x, y in zip(epochs[0][6:], [d.next() for _ in range(7)], strict=True))
    # an episode of every bucket is trained on about as often as any other (the epoch's
    # dropped leftovers are a random pick, not always the last bucket's)
    groups = np.r_[np.zeros(40, int), np.ones(30, int), np.full(20, 2)]  # leftovers 8, 14, 4 at B=16
    e = data_mod.Batcher(90, 16, seed=1, groups=groups)
    seen = np.zeros(90)
    for _ in range(300 * (90 // 16)):
        seen[e.next()] += 1
    cover = [seen[groups == g].mean() / 300 for g in range(3)]
    assert min(cover) > 0.85 and max(cover) - min(cover) < 0.05, cover
    with pytest.raises(ValueError, match=r"groups must have shape \(53,\)"):
        data_mod.Batcher(53, 4, 7, groups=groups[:10])


def test_raw_batch_padded_to_a_bucket_edge_is_the_prefix():
    from vln_jax.model.vision_config import vision_preset

    lens = [2, 5, 3]
    rows = sum(lens)
    rng = np.random.default_rng(1)
    frames = data_mod.FrameRows(rng.integers(0, 256, (rows, 4, 4, 3), dtype=np.uint8),
                                rng.uniform(0, 5, (rows, 4, 4)).astype(np.float32))
    ids, lmask, actions, valid = data_mod.padded_labels(3, 9, 6)
    for i, n in enumerate(lens):
        valid[i, :n] = True
        actions[i, :n] = rng.integers(0, 3, n)
    arr = data_mod.EpisodeArrays(ids, lmask, actions, valid, np.cumsum([0] + lens[:-1]), frames,
                                 vision_preset("small"))
    assert arr.lengths.tolist() == lens
    full, cut = arr.raw_batch([0, 2]), arr.raw_batch([0, 2], t=3)
    assert cut["rgb_raw"].shape[:2] == (2, 3) and cut["valid"].shape == (2, 3)
    for k in ("actions", "valid", "rgb_raw", "depth_raw"):
        np.testing.assert_array_equal(cut[k], full[k][:, :3])
    with pytest.raises(ValueError, match=r"t=2 must be in \[3 \(the batch's longest episode\), 9"):
        arr.raw_batch([0, 2], t=2)


def test_training_with_buckets_pads_each_batch_to_its_edge(tmp_path):
    from vln_jax.data.go2_matterport import ACTION_STRINGS, write_episode
    from vln_jax.model.navigator import preset
    from vln_jax.train.config import OptimConfig
    from vln_jax.train.loop import train

    root = tmp_path / "go2"
    rng = np.random.default_rng(0)
    words = ["walk", "forward", "turn", "left", "right", "to", "the", "door"]
    for e, t in enumerate([2, 2, 3, 3, 4, 4, 5, 12, 14, 16]):  # mostly short, a few long
        acts = [ACTION_STRINGS[int(a)] for a in rng.integers(0, 3, t)]
        write_episode(str(root / f"ep_{e}"), " ".join(rng.choice(words, 5)), acts,
                      rng.integers(0, 256, (t, 64, 64, 3), dtype=np.uint8),
                      rng.uniform(0.2, 5.0, (t, 64, 64)).astype(np.float32))
    run = str(tmp_path / "run")
    out = train(preset("small"), str(root), run, iterations=4, batch_size=2, val_every=100,
                ckpt_every=100, seed=0, progress=False, optim_cfg=OptimConfig(lr=1e-3), t_buckets=2)
    cfg = json.load(open(os.path.join(run, "config.json")))["train"]
    edges = cfg["bucket_edges"]
    assert cfg["t_buckets"] == 2 and len(edges) == 2 and edges[-1] <= cfg["t_max"] == 16
    ts = [r["t"] for r in out["history"]]
    assert set(ts) <= set(edges) and min(ts) < edges[-1]  # some batch was padded short
    assert all(np.isfinite(r["loss"]) for r in out["history"])


def test_a_batch_cut_to_its_bucket_edge_gives_the_full_batch_loss_terms():
    """Padding a batch only to its bucket's edge (not to the dataset's T_max) changes nothing
    the optimiser sees: the recurrent step at t reads only steps <= t, and the cut steps are
    masked. Same loss terms to float32 rounding (small preset). The loss is then the same
    function of the params, so its gradient is too (a jax.grad check here cost ~60 s of
    compile in the suite: checked once by hand in session 22, max rel. diff < 1e-4).

    The batches go through ``loop.evaluate``'s layout (sharded over a 1-device data mesh,
    preprocessed by ``data.prepare_batch``, params replicated) at B = 2: the full batch (T = 16)
    is the validation step of the training test above, the cut one (T = 5) that of
    tests/train/test_native_train.py and test_loop.py, so both are compiled programs already."""
    import jax

    from vln_jax.model.navigator import init, preset
    from vln_jax.train import parallel
    from vln_jax.train.loop import eval_step

    cfg = preset("small")
    vc = cfg.vision
    lens, t_max = [5, 2], 16
    rows = sum(lens)
    rng = np.random.default_rng(4)
    frames = data_mod.FrameRows(
        rng.integers(0, 256, (rows, vc.image_height, vc.image_width, 3), dtype=np.uint8),
        rng.uniform(0.2, 5.0, (rows, vc.image_height, vc.image_width)).astype(np.float32))
    ids, lmask, actions, valid = data_mod.padded_labels(2, t_max, cfg.language.max_len)
    for i, n in enumerate(lens):
        ids[i, :6], lmask[i, :6] = rng.integers(5, 90, 6), True
        valid[i, :n] = True
        actions[i, :n] = rng.integers(0, 3, n)
    arr = data_mod.EpisodeArrays(ids, lmask, actions, valid, np.cumsum([0] + lens[:-1]), frames, vc)
    mesh = parallel.data_mesh(jax.devices()[:1])
    params = parallel.replicate(init(jax.random.key(0), cfg), mesh)

    def batch(t):  # noqa: ANN001, ANN202
        return data_mod.prepare_batch(parallel.shard_batch(arr.raw_batch([0, 1], t=t), mesh), vc)

    full, cut = batch(None), batch(5)  # T = 16; T = 5, the longest episode
    assert full["rgb"].shape[1] == t_max and cut["rgb"].shape[1] == 5
    o_full, o_cut = eval_step(params, full, cfg), eval_step(params, cut, cfg)
    assert int(o_full["n_valid"]) == int(o_cut["n_valid"]) == sum(lens)
    assert int(o_full["n_correct"]) == int(o_cut["n_correct"])
    np.testing.assert_allclose(float(o_cut["ce_sum"]), float(o_full["ce_sum"]), rtol=1e-5)
