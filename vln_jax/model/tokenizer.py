"""WordPiece tokenizer for instructions (through the ``tokenizers`` library).

- :func:`train_vocab` builds a BERT-style vocab from the corpus, deterministically (special
  tokens ``[PAD]=0, [UNK]=1, [CLS]=2, [SEP]=3, [MASK]=4``, every character and ``##`` character,
  then whole words by frequency, with the same BERT normaliser and pre-tokeniser that encoding
  uses; the ``tokenizers`` trainer was dropped because it gave a different vocab for the same
  corpus from run to run) and writes it as ``vocab.txt`` (one token a line, the line number is
  the id), atomically.
- :meth:`Tokenizer.from_vocab` loads any BERT ``vocab.txt`` (bert-base-uncased, MiniLM, ours);
  ids follow ``transformers.BertTokenizerFast`` on the same file.
- :meth:`Tokenizer.encode` -> ``[CLS] w1 ... wn [SEP] [PAD] ...`` padded to exactly
  ``max_len`` (80 by default); a longer instruction keeps its first ``max_len - 2`` word
  pieces and is flagged as truncated (never an index error). Empty instructions raise.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tokenizers import BertWordPieceTokenizer

PAD, UNK, CLS, SEP, MASK = "[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"
SPECIAL_TOKENS: tuple[str, ...] = (PAD, UNK, CLS, SEP, MASK)
DEFAULT_MAX_LEN = 80


class Encoded(NamedTuple):
    ids: np.ndarray  # [max_len] int32, [CLS] ... [SEP] then [PAD]
    mask: np.ndarray  # [max_len] bool, True for real tokens ([CLS] and [SEP] included)
    truncated: bool  # the instruction had more than max_len - 2 word pieces


class EncodedBatch(NamedTuple):
    ids: np.ndarray  # [B, max_len] int32
    mask: np.ndarray  # [B, max_len] bool
    truncated: np.ndarray  # [B] bool
    num_truncated: int  # how many instructions were cut to max_len


def _check_max_len(max_len: int) -> None:
    if isinstance(max_len, bool) or not isinstance(max_len, int) or max_len < 3:
        raise ValueError(f"max_len={max_len!r}: must be an integer >= 3 ([CLS], a token, [SEP])")


def train_vocab(
    texts: Iterable[str],
    vocab_size: int,
    out_path: str | os.PathLike[str],
    *,
    min_frequency: int = 1,
    lowercase: bool = True,
) -> Path:
    """Train a WordPiece vocab on ``texts`` and write it to ``out_path`` (a ``vocab.txt``).

    ``vocab_size`` is an upper bound: a small corpus gives fewer entries. Returns the path.
    """
    if isinstance(vocab_size, bool) or not isinstance(vocab_size, int) or vocab_size < 6:
        raise ValueError(f"vocab_size={vocab_size!r}: must be an integer >= 6 (5 special tokens)")
    texts = [t for t in texts if isinstance(t, str) and t.strip()]
    if not texts:
        raise ValueError("train_vocab: texts holds no non-empty instruction")
    # Deterministic WordPiece vocab: the tokenizers trainer breaks ties between equally
    # frequent merges differently from run to run (a different vocab for the same corpus), so the
    # vocab is built here from the same normaliser / pre-tokeniser that encoding uses: every
    # character (word-initial and "##" continuation) and then whole words by frequency (ties
    # alphabetical); unseen words fall back to word pieces / characters when encoding.
    from tokenizers.normalizers import BertNormalizer
    from tokenizers.pre_tokenizers import BertPreTokenizer

    norm = BertNormalizer(clean_text=True, handle_chinese_chars=True, strip_accents=None, lowercase=lowercase)
    pre = BertPreTokenizer()
    counts: dict[str, int] = {}
    for t in texts:
        for w, _ in pre.pre_tokenize_str(norm.normalize_str(t)):
            counts[w] = counts.get(w, 0) + 1
    chars = sorted({c for w in counts for c in w})
    base = list(SPECIAL_TOKENS) + chars + [f"##{c}" for c in chars]
    if len(base) > vocab_size:
        raise ValueError(f"vocab_size={vocab_size}: the corpus needs {len(base)} entries for its characters alone")
    words = sorted((w for w, n in counts.items() if n >= min_frequency and w not in base), key=lambda w: (-counts[w], w))
    tokens = base + words[: vocab_size - len(base)]
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("".join(f"{t}\n" for t in tokens), encoding="utf-8")
    os.replace(tmp, out)
    return out


class Tokenizer:
    """A BERT WordPiece tokenizer over a ``vocab.txt``."""

    def __init__(self, vocab: dict[str, int], *, lowercase: bool = True) -> None:
        for name in (PAD, UNK, CLS, SEP):
            if name not in vocab:
                raise ValueError(f"vocab: special token {name} is missing")
        self.vocab = dict(vocab)  # token -> id
        self.lowercase = lowercase
        self._tok = BertWordPieceTokenizer(
            vocab=self.vocab,
            unk_token=UNK,
            sep_token=SEP,
            cls_token=CLS,
            pad_token=PAD,
            mask_token=MASK,
            lowercase=lowercase,
        )
        self.pad_id = self.vocab[PAD]
        self.unk_id = self.vocab[UNK]
        self.cls_id = self.vocab[CLS]
        self.sep_id = self.vocab[SEP]

    @classmethod
    def from_vocab(cls, path: str | os.PathLike[str], *, lowercase: bool = True) -> Tokenizer:
        """Load a BERT ``vocab.txt`` (line number = id; as ``BertTokenizer``'s ``load_vocab``,
        a repeated token keeps its last line)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: vocab file not found")
        lines = path.read_text(encoding="utf-8").split("\n")
        if lines and lines[-1] == "":
            lines = lines[:-1]
        vocab = {tok: i for i, tok in enumerate(lines)}
        if not vocab:
            raise ValueError(f"{path}: empty vocab file")
        try:
            return cls(vocab, lowercase=lowercase)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    @property
    def vocab_size(self) -> int:
        """Number of ids (one more than the largest id), i.e. rows the embedding needs."""
        return max(self.vocab.values()) + 1

    def tokenize(self, text: str) -> list[str]:
        """Word pieces of ``text`` without [CLS] / [SEP]."""
        return self._tok.encode(text, add_special_tokens=False).tokens

    def _pack(self, pieces: Sequence[int], max_len: int) -> Encoded:
        body = list(pieces[: max_len - 2])
        ids = np.full((max_len,), self.pad_id, np.int32)  # [max_len]
        n = len(body) + 2
        ids[:n] = [self.cls_id, *body, self.sep_id]
        mask = np.zeros((max_len,), bool)  # [max_len]
        mask[:n] = True
        return Encoded(ids, mask, len(pieces) > max_len - 2)

    @staticmethod
    def _check_text(text: object, where: str) -> None:
        if not isinstance(text, str):
            raise TypeError(f"{where}: instruction must be a str, got {type(text).__name__}")
        if not text.strip():
            raise ValueError(f"{where}: empty instruction {text!r} (nothing to tokenize)")

    def encode(self, text: str, max_len: int = DEFAULT_MAX_LEN) -> Encoded:
        """``text`` -> ``(ids [max_len] int32, mask [max_len] bool, truncated)``."""
        _check_max_len(max_len)
        self._check_text(text, "encode")
        pieces = self._tok.encode(text, add_special_tokens=False).ids
        if not pieces:
            raise ValueError(f"encode: instruction {text!r} yields no tokens")
        return self._pack(pieces, max_len)

    def encode_batch(self, texts: Sequence[str], max_len: int = DEFAULT_MAX_LEN) -> EncodedBatch:
        """Many instructions -> ``ids [B, max_len]``, ``mask [B, max_len]``, ``truncated [B]``
        and ``num_truncated`` (log it: truncated instructions lose their ending)."""
        _check_max_len(max_len)
        texts = list(texts)
        if not texts:
            raise ValueError("encode_batch: no instructions given")
        for i, t in enumerate(texts):
            self._check_text(t, f"encode_batch[{i}]")
        encs = self._tok.encode_batch(texts, add_special_tokens=False)
        rows = []
        for i, (t, e) in enumerate(zip(texts, encs)):
            if not e.ids:
                raise ValueError(f"encode_batch[{i}]: instruction {t!r} yields no tokens")
            rows.append(self._pack(e.ids, max_len))
        ids = np.stack([r.ids for r in rows])  # [B, max_len]
        mask = np.stack([r.mask for r in rows])  # [B, max_len]
        trunc = np.array([r.truncated for r in rows], bool)  # [B]
        return EncodedBatch(ids, mask, trunc, int(trunc.sum()))

    def decode(self, ids: Sequence[int] | np.ndarray) -> str:
        """Ids -> text, dropping special tokens and padding."""
        return self._tok.decode([int(i) for i in ids], skip_special_tokens=True)
