"""LXRT cross-modal layers of Recurrent-VLN-BERT: [state; visual] attend to the language.

One layer, on the two-token sequence x = [state; visual] [2, H] and the language tokens
lang [L, H] (never updated):
  x = LN(x + CrossAttn(x -> lang, lang_mask))
  x = LN(x + SelfAttn(x -> x))
  x = LN(x + W2 gelu(W1 x))
Layers are stacked along a leading axis and run with ``lax.scan``.

The cross-attention keys / values depend only on the language tokens and the layer's params, so
a teacher-forced episode projects them once (:func:`language_kv`) instead of at every step
(4 x 2 x L x H x H multiply-adds per step, about 17% of a paper-preset step's FLOPs).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vln_jax.model import nn

Params = dict


def layer_init(key: jax.Array, hidden: int, heads: int, intermediate: int) -> Params:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return {
        "cross": nn.attention_init(k1, hidden, heads),
        "cross_norm": nn.layer_norm_init(hidden),
        "self": nn.attention_init(k2, hidden, heads),
        "self_norm": nn.layer_norm_init(hidden),
        "ffn_in": nn.dense_init(k3, hidden, intermediate),
        "ffn_out": nn.dense_init(k4, intermediate, hidden),
        "ffn_norm": nn.layer_norm_init(hidden),
    }


def init(key: jax.Array, n_layers: int, hidden: int, heads: int, intermediate: int) -> Params:
    """Stacked params: every leaf has a leading [n_layers] axis."""
    keys = jax.random.split(key, n_layers)
    return jax.vmap(lambda k: layer_init(k, hidden, heads, intermediate))(keys)


def layer(p: Params, x: jax.Array, lang: jax.Array, lang_mask: jax.Array, eps: float = nn.BERT_LN_EPS,
          kv: tuple[jax.Array, jax.Array] | None = None) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """x [2, H], lang [L, H], lang_mask [L] bool -> (x [2, H], (cross weights [nh, 2, L],
    self weights [nh, 2, 2])). ``kv``: this layer's projected language (k, v) [L, nh, dh] each."""
    c, w_cross = nn.attention(p["cross"], x, lang, lang_mask, return_attention=True, kv=kv)
    x = nn.layer_norm(p["cross_norm"], x + c, eps)
    s, w_self = nn.attention(p["self"], x, x, None, return_attention=True)
    x = nn.layer_norm(p["self_norm"], x + s, eps)
    f = nn.dense(p["ffn_out"], nn.gelu(nn.dense(p["ffn_in"], x)))
    x = nn.layer_norm(p["ffn_norm"], x + f, eps)
    return x, (w_cross, w_self)


def language_kv(params: Params, lang: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Stacked params, lang [L, H] -> every layer's cross-attention (k, v), each [N, L, nh, dh]."""
    return jax.vmap(nn.project_kv, in_axes=(0, None))(params["cross"], lang)


def apply(params: Params, x: jax.Array, lang: jax.Array, lang_mask: jax.Array,
          kv: tuple[jax.Array, jax.Array] | None = None) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """All layers: x [2, H] -> x [2, H] and per-layer weights ([N, nh, 2, L], [N, nh, 2, 2]).
    ``kv``: :func:`language_kv` of ``lang`` (None: each layer projects ``lang`` itself)."""

    def body(h, p_kv):
        p, kv_layer = p_kv
        return layer(p, h, lang, lang_mask, kv=kv_layer)

    return jax.lax.scan(body, x, (params, kv))


def num_layers(params: Params) -> int:
    return int(jnp.shape(params["ffn_norm"]["scale"])[0])
