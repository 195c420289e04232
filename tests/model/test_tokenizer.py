"""WordPiece tokenizer: train a vocab on synthetic instructions, round-trip, truncation, errors."""

import inspect

import numpy as np
import pytest

from vln_jax.model.tokenizer import SPECIAL_TOKENS, Tokenizer, train_vocab

ROOMS = ["bedroom", "kitchen", "bathroom", "hallway", "office", "living room", "dining room"]
OBJECTS = ["sofa", "bed", "table", "fridge", "desk", "plant", "lamp", "chair", "shelf", "sink"]
TURNS = ["turn left", "turn right", "go straight", "walk forward"]


def synthetic_instructions(n: int = 50) -> list[str]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        r1, r2 = rng.choice(ROOMS, 2, replace=False)
        o1, o2 = rng.choice(OBJECTS, 2, replace=False)
        t = rng.choice(TURNS)
        out.append(
            f"Walk out of the {r1}, {t} at the {o1} and enter the {r2}. Stop next to the {o2}."
        )
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    path = train_vocab(synthetic_instructions(), 300, tmp_path_factory.mktemp("tok") / "vocab.txt")
    return path, Tokenizer.from_vocab(path)


def test_vocab_file_layout(trained):
    path, tok = trained
    lines = path.read_text().splitlines()
    assert tuple(lines[:5]) == SPECIAL_TOKENS  # [PAD]=0 [UNK]=1 [CLS]=2 [SEP]=3 [MASK]=4
    assert tok.pad_id == 0 and tok.cls_id == 2 and tok.sep_id == 3
    assert len(lines) == len(set(lines)) == tok.vocab_size <= 300
    assert "bedroom" in tok.vocab and "sofa" in tok.vocab


def test_encode_round_trip(trained):
    _, tok = trained
    text = "Walk out of the Bedroom, turn left at the sofa and enter the kitchen."
    enc = tok.encode(text)
    assert enc.ids.shape == (80,) and enc.ids.dtype == np.int32
    assert enc.mask.shape == (80,) and enc.mask.dtype == bool and not enc.truncated
    n = int(enc.mask.sum())
    pieces = tok.tokenize(text)
    assert n == len(pieces) + 2
    assert enc.ids[0] == tok.cls_id and enc.ids[n - 1] == tok.sep_id
    assert (enc.ids[n:] == tok.pad_id).all() and not enc.mask[n:].any()
    assert tok.unk_id not in enc.ids[:n]  # every word was in the training corpus
    assert (
        tok.decode(enc.ids)
        == "walk out of the bedroom, turn left at the sofa and enter the kitchen."
    )
    # reloading the same file gives the same ids
    again = Tokenizer.from_vocab(trained[0]).encode(text)
    np.testing.assert_array_equal(again.ids, enc.ids)


def test_unknown_word_maps_to_unk(trained):
    _, tok = trained
    enc = tok.encode("walk to the 象")
    assert tok.unk_id in enc.ids


def test_truncation_is_counted_never_an_index_error(trained):
    _, tok = trained
    long = " ".join(synthetic_instructions(6))  # well over 78 word pieces
    assert len(tok.tokenize(long)) > 78
    enc = tok.encode(long, max_len=80)
    assert enc.truncated and enc.mask.all()
    assert enc.ids[0] == tok.cls_id and enc.ids[-1] == tok.sep_id
    np.testing.assert_array_equal(enc.ids[1:79], tok.encode(long, max_len=200).ids[1:79])
    # 78 word pieces + [CLS] + [SEP] fill 80 exactly; 79 pieces are truncated
    exact = tok.encode("left " * 78)
    assert not exact.truncated and exact.mask.all() and exact.ids[-1] == tok.sep_id
    assert tok.encode("left " * 79).truncated
    batch = tok.encode_batch(["turn left at the sofa", long, long, "stop"], max_len=80)
    assert batch.ids.shape == (4, 80) and batch.mask.shape == (4, 80)
    assert batch.num_truncated == 2
    np.testing.assert_array_equal(batch.truncated, [False, True, True, False])
    np.testing.assert_array_equal(batch.ids[1], enc.ids)
    np.testing.assert_array_equal(batch.ids[0], tok.encode("turn left at the sofa").ids)


def test_empty_instruction_errors(trained):
    _, tok = trained
    with pytest.raises(ValueError, match="empty instruction"):
        tok.encode("")
    with pytest.raises(ValueError, match="empty instruction"):
        tok.encode("   \n\t")
    with pytest.raises(ValueError, match=r"encode_batch\[1\]: empty instruction"):
        tok.encode_batch(["turn left", ""])
    with pytest.raises(ValueError, match="max_len"):
        tok.encode("turn left", max_len=2)


def test_bad_vocab_is_named(tmp_path):
    bad = tmp_path / "vocab.txt"
    bad.write_text("[PAD]\n[UNK]\nhello\n")
    with pytest.raises(ValueError, match=r"vocab.txt.*\[CLS\] is missing"):
        Tokenizer.from_vocab(bad)
    with pytest.raises(FileNotFoundError):
        Tokenizer.from_vocab(tmp_path / "nope.txt")
    with pytest.raises(ValueError, match="vocab_size"):
        train_vocab(["turn left"], 3, tmp_path / "v.txt")


def test_ids_match_transformers_on_trained_vocab(trained):
    import transformers  # test extra: a missing reference fails, never skips
    path, tok = trained
    cls = transformers.BertTokenizerFast
    # transformers 5 takes `vocab=` and silently ignores the old `vocab_file=` keyword
    kw = "vocab" if "vocab" in inspect.signature(cls.__init__).parameters else "vocab_file"
    hf = cls(**{kw: str(path)}, do_lower_case=True)
    texts = synthetic_instructions(5) + [" ".join(synthetic_instructions(6))]
    ref = hf(texts, padding="max_length", max_length=80, truncation=True)
    ours = tok.encode_batch(texts)
    np.testing.assert_array_equal(ours.ids, np.asarray(ref["input_ids"]))
    np.testing.assert_array_equal(ours.mask, np.asarray(ref["attention_mask"]).astype(bool))


def test_train_vocab_is_deterministic(tmp_path):
    """The same corpus gives the same vocab file (ids) every time."""
    from vln_jax.model.tokenizer import train_vocab

    texts = [f"walk past the {w} and turn left at the {v}" for w in ("sofa", "bed", "desk") for v in ("door", "lamp")]
    outs = {open(train_vocab(texts, 200, tmp_path / f"v{i}.txt")).read() for i in range(4)}
    assert len(outs) == 1
