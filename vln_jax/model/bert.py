"""BERT instruction encoder (embeddings + N post-LN transformer layers), pure JAX.

Written for one sequence; vmap for batches (:func:`apply_batch` does it, splitting the
dropout key per example). The N layers are stacked along a leading axis and run with
``lax.scan``; attention is einsum over heads (``vln_jax.model.nn.attention``).

Params pytree (``N`` layers, ``H`` hidden, ``I`` intermediate, ``nh`` heads, ``dh = H / nh``)::

    embeddings:
      word:        {table [V, H]}
      position:    {table [P, H]}
      token_type:  {table [T, H]}
      layer_norm:  {scale [H], bias [H]}
    layers:                                   # every leaf has a leading [N] layer axis
      attention:   query/key/value {kernel [N, H, nh, dh], bias [N, H]},
                   output {kernel [N, nh, dh, H], bias [N, H]}
      attention_norm: {scale [N, H], bias [N, H]}
      intermediate:   {kernel [N, H, I], bias [N, I]}
      output:         {kernel [N, I, H], bias [N, H]}
      output_norm:    {scale [N, H], bias [N, H]}

The layout matches Hugging Face ``BertModel`` one to one (``vln_jax.model.hf_import``).
For weight decay use ``nn.decay_mask`` (by leaf name), not ``ndim >= 2``: stacked biases
have ndim 2.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from vln_jax.model import nn
from vln_jax.model.config import LanguageConfig

Params = dict[str, Any]


def _layer_init(key: jax.Array, cfg: LanguageConfig) -> Params:
    ka, ki, ko = jax.random.split(key, 3)
    std = cfg.initializer_range
    return {
        "attention": nn.attention_init(ka, cfg.hidden_size, cfg.num_heads, std=std),
        "attention_norm": nn.layer_norm_init(cfg.hidden_size),
        "intermediate": nn.dense_init(ki, cfg.hidden_size, cfg.intermediate_size, std),
        "output": nn.dense_init(ko, cfg.intermediate_size, cfg.hidden_size, std),
        "output_norm": nn.layer_norm_init(cfg.hidden_size),
    }


def init(key: jax.Array, cfg: LanguageConfig) -> Params:
    """Random BERT init: truncated normal (std ``cfg.initializer_range``) for matrices and
    tables, zeros for biases, ones / zeros for LayerNorm. Jitted (``cfg`` static)."""
    return _init_jit(key, cfg)


@partial(jax.jit, static_argnums=1)
def _init_jit(key: jax.Array, cfg: LanguageConfig) -> Params:
    kw, kp, kt, kl = jax.random.split(key, 4)
    std = cfg.initializer_range
    layer_keys = jax.random.split(kl, cfg.num_layers)  # [N] keys
    return {
        "embeddings": {
            "word": nn.embedding_init(kw, cfg.vocab_size, cfg.hidden_size, std),
            "position": nn.embedding_init(kp, cfg.max_positions, cfg.hidden_size, std),
            "token_type": nn.embedding_init(kt, cfg.type_vocab_size, cfg.hidden_size, std),
            "layer_norm": nn.layer_norm_init(cfg.hidden_size),
        },
        "layers": jax.vmap(lambda k: _layer_init(k, cfg))(layer_keys),
    }


def num_layers(params: Params) -> int:
    return int(params["layers"]["output_norm"]["scale"].shape[0])


def apply(
    params: Params,
    token_ids: jax.Array,
    type_ids: jax.Array | None,
    mask: jax.Array,
    *,
    cfg: LanguageConfig | None = None,
    deterministic: bool = True,
    key: jax.Array | None = None,
    return_attention: bool = False,
) -> jax.Array | tuple[jax.Array, jax.Array]:
    """Encode one instruction.

    Args:
      token_ids: ``[L]`` int WordPiece ids (``[CLS] ... [SEP] [PAD]...``).
      type_ids: ``[L]`` int token-type ids, or None for all zeros.
      mask: ``[L]`` bool, True for real tokens (keys at False positions get no attention).
      cfg: static config (LayerNorm eps, dropout rates). None = BERT defaults
        (eps 1e-12, dropout 0.1 / 0.1). Sizes and head count are read from the params' shapes.
      deterministic: no dropout when True; otherwise ``key`` is required.
      return_attention: also return the attention weights.
    Returns:
      ``hidden [L, H]`` (the last layer's states, as ``BertModel.last_hidden_state``) and, if
      ``return_attention``, ``weights [N, nh, L, L]`` (post-softmax, pre-dropout).
    """
    cfg = LanguageConfig() if cfg is None else cfg
    eps = cfg.layer_norm_eps
    emb = params["embeddings"]
    (seq_len,) = token_ids.shape
    n_pos = emb["position"]["table"].shape[0]
    if seq_len > n_pos:
        raise ValueError(f"bert.apply: sequence length {seq_len} > max positions {n_pos}")
    if mask.shape != (seq_len,):
        raise ValueError(f"bert.apply: mask shape {mask.shape} != token_ids shape {(seq_len,)}")
    active = not deterministic and (cfg.hidden_dropout > 0 or cfg.attention_dropout > 0)
    if active and key is None:
        raise ValueError("bert.apply: key is required when deterministic=False")
    if type_ids is None:
        type_ids = jnp.zeros_like(token_ids)  # [L]
    mask = mask.astype(bool)  # [L]

    x = (
        nn.embed(emb["word"], token_ids)
        + emb["position"]["table"][:seq_len]
        + nn.embed(emb["token_type"], type_ids)
    )  # [L, H]
    x = nn.layer_norm(emb["layer_norm"], x, eps)  # [L, H]
    if active:
        k_emb, k_layers = jax.random.split(key)
        x = nn.dropout(k_emb, x, cfg.hidden_dropout, False)  # [L, H]
        layer_keys = jax.random.split(k_layers, num_layers(params))  # [N] keys
    else:
        layer_keys = None

    def layer(h: jax.Array, xs: tuple[Params, jax.Array | None]) -> tuple[jax.Array, Any]:
        lp, lk = xs  # one layer's params; its key (None when deterministic)
        k1 = k2 = k3 = None
        if lk is not None:
            k1, k2, k3 = jax.random.split(lk, 3)
        a, w = nn.attention(
            lp["attention"],
            h,
            h,
            mask,
            dropout_rate=cfg.attention_dropout,
            deterministic=not active,
            key=k1,
            return_attention=True,
        )  # [L, H], [nh, L, L]
        a = nn.dropout(k2, a, cfg.hidden_dropout, not active)  # [L, H]
        h = nn.layer_norm(lp["attention_norm"], h + a, eps)  # [L, H]
        f = nn.gelu(nn.dense(lp["intermediate"], h))  # [L, I]
        f = nn.dropout(k3, nn.dense(lp["output"], f), cfg.hidden_dropout, not active)  # [L, H]
        h = nn.layer_norm(lp["output_norm"], h + f, eps)  # [L, H]
        return h, (w if return_attention else None)

    x, weights = jax.lax.scan(layer, x, (params["layers"], layer_keys))  # [L, H], [N, nh, L, L]
    if return_attention:
        return x, weights
    return x


def apply_batch(
    params: Params,
    token_ids: jax.Array,
    type_ids: jax.Array | None,
    mask: jax.Array,
    *,
    cfg: LanguageConfig | None = None,
    deterministic: bool = True,
    key: jax.Array | None = None,
    return_attention: bool = False,
) -> jax.Array | tuple[jax.Array, jax.Array]:
    """:func:`apply` vmapped over a leading batch axis: ``token_ids/type_ids/mask [B, L]`` ->
    ``hidden [B, L, H]`` (and ``weights [B, N, nh, L, L]``). One dropout key per example."""
    batch = token_ids.shape[0]
    if type_ids is None:
        type_ids = jnp.zeros_like(token_ids)  # [B, L]
    keys = None if key is None else jax.random.split(key, batch)  # [B] keys

    def one(ids: jax.Array, tids: jax.Array, m: jax.Array, k: jax.Array | None) -> Any:
        return apply(
            params,
            ids,
            tids,
            m,
            cfg=cfg,
            deterministic=deterministic,
            key=k,
            return_attention=return_attention,
        )

    return jax.vmap(one)(token_ids, type_ids, mask, keys)
