"""Config of the language encoder (``vln_jax.model.bert``): :class:`LanguageConfig`.

A frozen dataclass checked in ``__post_init__``; a bad value raises :class:`ConfigError`
naming the dotted field (``language.<name>``) and the accepted range. Presets:

- ``paper``: Recurrent-VLN-BERT's instruction encoder: BERT-base embeddings + 9 layers,
  hidden 768, 12 heads, intermediate 3072, 30522 WordPiece tokens, 80-token instructions.
- ``minilm``: the shape of the shipped MiniLM-L6 (all-MiniLM-L6-v2; hidden 384, 12 heads,
  6 layers, intermediate 1536), used when the encoder is initialised from it
  (:func:`vln_jax.model.hf_import.load_minilm`).
- ``small``: CPU tests (hidden 64, 2 heads, 2 layers, intermediate 128, vocab 1000).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass

from vln_jax.config import ConfigError, _check_float, _check_int, pick_preset  # noqa: F401  (re-export)


@dataclass(frozen=True)
class LanguageConfig:
    """BERT instruction encoder: sizes, dropout and the instruction token budget."""

    SECTION: typing.ClassVar[str] = "language"
    vocab_size: int = 30522  # WordPiece entries (bert-base-uncased)
    hidden_size: int = 768  # H, width of every token state
    num_heads: int = 12  # attention heads; hidden_size must divide by it
    num_layers: int = 9  # BERT layers over the instruction (Recurrent-VLN-BERT uses 9)
    intermediate_size: int = 3072  # FFN width
    max_positions: int = 512  # rows of the position-embedding table
    type_vocab_size: int = 2  # rows of the token-type table
    max_len: int = 80  # L, instruction tokens incl. [CLS]/[SEP]; padded to exactly this
    layer_norm_eps: float = 1e-12  # BERT's LayerNorm epsilon
    hidden_dropout: float = 0.1  # dropout on embeddings, attention output and FFN output
    attention_dropout: float = 0.1  # dropout on the attention probabilities
    initializer_range: float = 0.02  # std of the truncated-normal init of matrices

    def __post_init__(self) -> None:
        _check_int(self, "vocab_size", 5, 1_000_000)  # at least the 5 special tokens
        _check_int(self, "hidden_size", 1, 16384)
        _check_int(self, "num_heads", 1, 256)
        if self.hidden_size % self.num_heads:
            raise ConfigError(
                f"language.hidden_size={self.hidden_size}: must be divisible by "
                f"language.num_heads={self.num_heads}"
            )
        _check_int(self, "num_layers", 1, 128)
        _check_int(self, "intermediate_size", 1, 65536)
        _check_int(self, "max_positions", 3, 65536)
        _check_int(self, "type_vocab_size", 1, 1024)
        _check_int(self, "max_len", 3, self.max_positions)
        _check_float(self, "layer_norm_eps", 0.0, 1e-2, lo_open=True)
        _check_float(self, "hidden_dropout", 0.0, 0.9)
        _check_float(self, "attention_dropout", 0.0, 0.9)
        _check_float(self, "initializer_range", 0.0, 1.0, lo_open=True)

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads


PRESETS: dict[str, LanguageConfig] = {
    "paper": LanguageConfig(),
    "minilm": LanguageConfig(hidden_size=384, num_heads=12, num_layers=6, intermediate_size=1536),
    "small": LanguageConfig(
        vocab_size=1000,
        hidden_size=64,
        num_heads=2,
        num_layers=2,
        intermediate_size=128,
        max_positions=128,
    ),
}


def preset(name: str) -> LanguageConfig:
    return pick_preset(PRESETS, name, "language preset")


def replace(cfg: LanguageConfig, **kw: typing.Any) -> LanguageConfig:
    """``dataclasses.replace`` (validates again)."""
    return dataclasses.replace(cfg, **kw)
