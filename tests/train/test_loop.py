"""Navigator training loop: artefacts, and resume == uninterrupted run (CPU, small preset)."""

import json
import os
import shutil

import jax
import numpy as np
import pytest

from vln_jax.data.go2_matterport import ACTION_STRINGS, write_episode
from vln_jax.model.navigator import preset
from vln_jax.model.vision_config import vision_preset
from vln_jax.train import data as data_mod
from vln_jax.train.config import OptimConfig
from vln_jax.train.loop import train

WORDS = ["walk", "forward", "turn", "left", "right", "stop", "at", "the", "door", "table"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("go2"))
    vc = vision_preset("small")
    h, w = vc.image_height, vc.image_width
    assert (h, w) == (64, 64)
    rng = np.random.default_rng(0)
    for e in range(6):
        t = int(rng.integers(3, 6))
        acts = [ACTION_STRINGS[int(a)] for a in rng.integers(0, 3, t)]
        rgbs = rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8)
        depths = rng.uniform(0.2, 5.0, (t, h, w)).astype(np.float32)
        instr = " ".join(rng.choice(WORDS, 6))
        write_episode(os.path.join(root, f"ep_{e}"), instr, acts, rgbs, depths)
    return root


def test_split_and_batcher():
    tr, va = data_mod.split(6, seed=0)
    assert len(tr) == 5 and len(va) == 1 and not set(tr) & set(va)
    assert np.array_equal(data_mod.split(6, seed=0)[1], va)
    a = data_mod.Batcher(5, 2, seed=3)
    full = [a.next() for _ in range(5)]
    b = data_mod.Batcher(5, 2, seed=3)
    b.next(), b.next()
    c = data_mod.Batcher(5, 2, 3, **b.state())
    assert all(np.array_equal(x, y) for x, y in zip(full[2:], [c.next() for _ in range(3)]))
    assert a.epoch == 2  # 2 batches per epoch of 5 (tail dropped)


CFG = preset("small")
OCFG = OptimConfig(lr=1e-3)
KW = dict(batch_size=2, val_every=100, ckpt_every=2, seed=0, progress=False, optim_cfg=OCFG)


def test_resume_matches_uninterrupted(dataset, tmp_path):
    full_dir, part_dir = str(tmp_path / "full"), str(tmp_path / "part")
    # one vocab for both runs: the tokenizers trainer may order equal-frequency pieces
    # differently from run to run (a resumed run reuses its own out_dir/vocab.txt)
    from vln_jax.data.go2_matterport import read_dataset
    from vln_jax.model.tokenizer import train_vocab

    eps, _ = read_dataset(dataset)
    vocab = train_vocab([e.instruction for e in eps], CFG.language.vocab_size, str(tmp_path / "vocab.txt"))
    for d in (full_dir, part_dir):
        os.makedirs(d)
        shutil.copy(vocab, os.path.join(d, "vocab.txt"))
    full = train(CFG, dataset, full_dir, iterations=4, **KW)
    train(CFG, dataset, part_dir, iterations=2, **KW)  # "killed" after iteration 2's checkpoint
    resumed = train(CFG, dataset, part_dir, iterations=4, **KW)

    for a, b in zip(jax.tree.leaves(full["params"]), jax.tree.leaves(resumed["params"]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, rtol=0)
    lf = [r["loss"] for r in full["history"]]
    lr = [r["loss"] for r in resumed["history"]]
    assert [r["iter"] for r in resumed["history"]] == [1, 2, 3, 4]
    np.testing.assert_allclose(lf, lr, atol=1e-6, rtol=0)
    assert all(np.isfinite(lf))

    for d in (full_dir, part_dir):
        for f in ("config.json", "log.jsonl", "loss.png", "confusion.json", "vocab.txt"):
            assert os.path.getsize(os.path.join(d, f)) > 0, f
        ck = sorted(os.listdir(os.path.join(d, "checkpoints")))
        assert "best" in ck and "ckpt_00000004" in ck and "ckpt_00000002" in ck
    conf = json.load(open(os.path.join(full_dir, "confusion.json")))
    assert np.asarray(conf["confusion_true_by_pred"]).shape == (3, 3)
    assert len(conf["per_action_accuracy"]) == 3
    with open(os.path.join(part_dir, "log.jsonl")) as f:
        logged = [json.loads(ln) for ln in f]
    np.testing.assert_allclose([r["loss"] for r in logged if r["kind"] == "train"], lf, atol=1e-6)
