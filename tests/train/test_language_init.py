"""Training from the pretrained MiniLM-L6 language encoder (``train(language_init="minilm")``,
``train_navigator --language-init minilm``): the checkpoint starts from MiniLM's weights, uses
its vocab and config, native shards are re-encoded with that vocab, and a checkpoint of the
other kind is refused on resume (CPU; small vision, one LXRT layer at MiniLM's width)."""

import dataclasses
import json
import os
import types

import jax
import numpy as np
import pytest

from vln_jax.model import hf_import
from vln_jax.model.tokenizer import Tokenizer
from vln_jax.train import checkpoint, loop


def _episode(instruction: str, ids: np.ndarray, mask: np.ndarray):  # noqa: ANN202
    return types.SimpleNamespace(index=0, shard="shard_00000", instruction=instruction,
                                 fields={"tokens": ids[None], "token_mask": mask[None]})


def test_native_tokens_are_reencoded_with_the_pretrained_vocab():
    """``episode_tokens(reencode=True)`` ignores the shard's ids (another vocab's) and encodes
    the text with the given tokenizer; without it the shard's ids are kept."""
    from vln_jax.train.shard_data import episode_tokens

    tok = Tokenizer.from_vocab(hf_import.minilm_dir() / "vocab.txt")
    text = "Walk past the sofa and turn left at the kitchen door"
    shard_ids = np.zeros(80, np.int64)
    shard_ids[:5] = [1, 7, 8, 9, 2]  # what the dataset's own 1000-token vocab wrote
    mask = shard_ids > 0
    ids, m, truncated = episode_tokens(_episode(text, shard_ids, mask), tok, 80, reencode=True)
    want = tok.encode(text, max_len=80)
    np.testing.assert_array_equal(ids, want.ids)
    np.testing.assert_array_equal(m, want.mask)
    assert not truncated and ids[0] == tok.vocab["[CLS]"] and tok.vocab["sofa"] in ids
    kept, _, _ = episode_tokens(_episode(text, shard_ids, mask), tok, 80)
    np.testing.assert_array_equal(kept, shard_ids)


def test_bad_language_init_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"language_init='bert-large'.*\['minilm'\]"):
        loop.pretrained_language("bert-large", 80)
    params = {"bert": {"a": np.zeros((2, 3)), "b": np.zeros(4)}}
    with pytest.raises(checkpoint.CheckpointError, match=r"bert\['a'\] has shape \(3, 3\).*\(2, 3\)"):
        loop.with_pretrained_language(params, {"a": np.zeros((3, 3)), "b": np.zeros(4)})
    with pytest.raises(checkpoint.CheckpointError, match=r"no leaf bert\['b'\]"):
        loop.with_pretrained_language(params, {"a": np.zeros((2, 3))})


def test_training_starts_from_minilm(tmp_path):
    """One teacher-forced step from MiniLM: the run's config is MiniLM's language config, its
    vocab.txt is MiniLM's, the checkpoint's BERT is MiniLM's weights moved by one AdamW step
    (lr 1e-5: at most ~1e-5 per element, far from a random init), the closed-loop loader reads
    it back with that vocab, and the dataset-vocab path (train_dagger --init) and a resume
    without --language-init are refused."""
    from experiments import train_navigator
    from vln_jax.data.go2_matterport import ACTION_STRINGS, write_episode

    root = tmp_path / "go2"
    rng = np.random.default_rng(0)
    words = ["walk", "forward", "turn", "left", "right", "to", "the", "door", "sofa"]
    for e, t in enumerate([2, 3, 3, 2, 3]):
        acts = [ACTION_STRINGS[int(a)] for a in rng.integers(0, 3, t)]
        write_episode(str(root / f"ep_{e}"), " ".join(rng.choice(words, 6)), acts,
                      rng.integers(0, 256, (t, 64, 64, 3), dtype=np.uint8),
                      rng.uniform(0.2, 5.0, (t, 64, 64)).astype(np.float32))
    run = str(tmp_path / "run")
    argv = ["--data", str(root), "--out", run, "--preset", "small", "--iterations", "1",
            "--batch-size", "2", "--no-progress", "--language-init", "minilm"]
    assert train_navigator.main(argv) == 0

    cfg = json.load(open(os.path.join(run, "config.json")))
    pre, lcfg, vocab, source = loop.pretrained_language("minilm", 80)
    assert cfg["navigator"]["language"] == dataclasses.asdict(lcfg)
    assert lcfg.hidden_size == 384 and lcfg.num_layers == 6
    assert cfg["train"]["language_init"] == "minilm" and cfg["train"]["language_init_source"] == source
    assert open(os.path.join(run, "vocab.txt"), "rb").read() == open(vocab, "rb").read()

    ckpt = checkpoint.latest(os.path.join(run, "checkpoints"))
    params, tok = loop.load_navigator(ckpt)  # its own config and the run's vocab
    assert tok.vocab_size == 30522
    moved = jax.tree.map(lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))), params["bert"], pre)
    worst = max(jax.tree.leaves(moved))
    assert 0 < worst < 2e-5, worst  # one AdamW step of lr 1e-5 from MiniLM's weights

    with pytest.raises(checkpoint.CheckpointError, match="vocab"):
        loop.load_navigator(ckpt, vocab_path=_dataset_like_vocab(tmp_path))
    with pytest.raises(checkpoint.CheckpointError, match=r"language_init='minilm', now None"):
        train_navigator.main(argv[:-2] + ["--iterations", "2"])  # resume without --language-init


def _dataset_like_vocab(tmp_path) -> str:  # noqa: ANN001
    """A vocab of another size, as a generated dataset's (what train_dagger --init passes)."""
    path = tmp_path / "dataset_vocab.txt"
    path.write_text("\n".join(["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "walk", "left"]) + "\n")
    return str(path)
