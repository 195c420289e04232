"""Neural-network primitives as pure functions over plain-dict pytrees (no flax, no optax).

Each primitive has an ``*_init(key, ...) -> params`` and a pure apply function. Conventions:

- ``dense``: ``{"kernel": [in, out], "bias": [out]}``; ``y = x @ kernel + bias``.
- Mixed precision: every matmul casts its operands to the kernel's dtype and accumulates and
  returns float32 (``preferred_element_type``). With float32 kernels (the default) nothing
  changes; with bfloat16 kernels (see :func:`cast_matrices`) the matmuls run in bf16 while
  LayerNorm, softmax, residuals and the float32 master weights stay float32.
- ``layer_norm``: ``{"scale": [D], "bias": [D]}``; eps 1e-12 as BERT.
- ``embedding``: ``{"table": [N, D]}``.
- ``attention``: per-head kernels so the head count is read from the shapes (static under jit)
  and never passed around: ``query``/``key``/``value`` ``{"kernel": [D_in, nh, dh],
  "bias": [nh * dh]}``, ``output`` ``{"kernel": [nh, dh, D_out], "bias": [D_out]}``.
  Biases stay flat so that, unstacked, every matrix has ndim >= 2 and every bias ndim 1.
  Stacked layers (a leading layer axis) break that ndim rule: use :func:`decay_mask`.
- Initialisers follow BERT: truncated normal (+-2 std) with std 0.02 for matrices and
  embedding tables, zeros for biases, ones / zeros for LayerNorm scale / bias.

All functions take any leading batch dims (``...``) unless stated otherwise.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

Params = dict[str, Any]

BERT_LN_EPS = 1e-12
BERT_INIT_STD = 0.02

# ---------------------------------------------------------------------------------------------
# Initialisers
# ---------------------------------------------------------------------------------------------


def truncated_normal(
    key: jax.Array, shape: tuple[int, ...], std: float = BERT_INIT_STD, dtype: Any = jnp.float32
) -> jax.Array:
    """Normal(0, std) truncated at +-2 std (TF / BERT ``truncated_normal_initializer``)."""
    return std * jax.random.truncated_normal(key, -2.0, 2.0, shape, dtype)  # shape


# ---------------------------------------------------------------------------------------------
# Dense, LayerNorm, GELU, embedding, dropout
# ---------------------------------------------------------------------------------------------


def dense_init(key: jax.Array, d_in: int, d_out: int, std: float = BERT_INIT_STD) -> Params:
    return {
        "kernel": truncated_normal(key, (d_in, d_out), std),  # [in, out]
        "bias": jnp.zeros((d_out,), jnp.float32),  # [out]
    }


def _acc(dtype: Any) -> Any:
    """Accumulation / result dtype of a matmul with operands of ``dtype`` (>= float32)."""
    return jnp.promote_types(dtype, jnp.float32)


def matmul_einsum(spec: str, a: jax.Array, b: jax.Array, dtype: Any) -> jax.Array:
    """``einsum(spec, a, b)`` with both operands cast to ``dtype``, accumulated in >= float32."""
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype), preferred_element_type=_acc(dtype))


def dense(params: Params, x: jax.Array) -> jax.Array:
    """``x [..., in] -> [..., out]`` (the matmul in the kernel's dtype, float32 result)."""
    k = params["kernel"]  # [in, out]
    return matmul_einsum("...i,io->...o", x, k, k.dtype) + params["bias"]  # [..., out]


def cast_matrices(params: Params, dtype: Any) -> Params:
    """Copy of ``params`` with every leaf named ``kernel`` (dense / attention / conv weights)
    cast to ``dtype``; embedding tables, biases and norm parameters are left as they are.
    Differentiable: gradients flow back to the float32 master weights in their dtype."""

    def leaf(path: tuple[Any, ...], x: Any) -> Any:
        last = path[-1]
        name = getattr(last, "key", getattr(last, "name", None))
        return x.astype(dtype) if name == "kernel" else x

    return jax.tree_util.tree_map_with_path(leaf, params)


def layer_norm_init(dim: int) -> Params:
    return {
        "scale": jnp.ones((dim,), jnp.float32),  # [D]
        "bias": jnp.zeros((dim,), jnp.float32),  # [D]
    }


def layer_norm(params: Params, x: jax.Array, eps: float = BERT_LN_EPS) -> jax.Array:
    """LayerNorm over the last axis, biased variance (as torch / BERT). ``x [..., D]``."""
    mean = jnp.mean(x, axis=-1, keepdims=True)  # [..., 1]
    centred = x - mean  # [..., D]
    var = jnp.mean(jnp.square(centred), axis=-1, keepdims=True)  # [..., 1]
    y = centred * jax.lax.rsqrt(var + eps)  # [..., D]
    return y * params["scale"] + params["bias"]  # [..., D]


def gelu(x: jax.Array) -> jax.Array:
    """Exact GELU, ``0.5 x (1 + erf(x / sqrt 2))`` (BERT's ``hidden_act="gelu"``)."""
    return 0.5 * x * (1.0 + jax.lax.erf(x * (1.0 / math.sqrt(2.0))))  # same shape as x


def embedding_init(key: jax.Array, num: int, dim: int, std: float = BERT_INIT_STD) -> Params:
    return {"table": truncated_normal(key, (num, dim), std)}  # [N, D]


def embed(params: Params, ids: jax.Array) -> jax.Array:
    """``ids [...] int -> [..., D]``. Out-of-range ids give NaN rows (loud, never a silent
    clamp): a tokenizer whose vocab is larger than the table shows up at once."""
    return jnp.take(params["table"], ids, axis=0, mode="fill", fill_value=jnp.nan)  # [..., D]


def dropout(key: jax.Array | None, x: jax.Array, rate: float, deterministic: bool) -> jax.Array:
    """Inverted dropout: zero with probability ``rate``, scale the rest by ``1 / (1 - rate)``.

    ``rate`` and ``deterministic`` are static Python values; ``key`` is required only when
    dropout is active (``not deterministic and rate > 0``).
    """
    if deterministic or rate == 0.0:
        return x
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout rate={rate!r}: must be in [0, 1)")
    if key is None:
        raise ValueError("dropout: key is required when deterministic=False and rate > 0")
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)  # same shape as x, bool
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


# ---------------------------------------------------------------------------------------------
# Multi-head attention
# ---------------------------------------------------------------------------------------------


def attention_init(
    key: jax.Array,
    d_q: int,
    num_heads: int,
    head_dim: int | None = None,
    d_kv: int | None = None,
    d_out: int | None = None,
    std: float = BERT_INIT_STD,
) -> Params:
    """Q/K/V/O projections. ``head_dim`` defaults to ``d_q // num_heads``, ``d_kv`` and
    ``d_out`` to ``d_q``."""
    if head_dim is None:
        if d_q % num_heads:
            raise ValueError(f"attention_init: d_q={d_q} is not divisible by num_heads={num_heads}")
        head_dim = d_q // num_heads
    d_kv = d_q if d_kv is None else d_kv
    d_out = d_q if d_out is None else d_out
    kq, kk, kv, ko = jax.random.split(key, 4)
    inner = num_heads * head_dim

    def proj(k: jax.Array, d_in: int) -> Params:
        return {
            "kernel": truncated_normal(k, (d_in, num_heads, head_dim), std),  # [D_in, nh, dh]
            "bias": jnp.zeros((inner,), jnp.float32),  # [nh * dh]
        }

    return {
        "query": proj(kq, d_q),
        "key": proj(kk, d_kv),
        "value": proj(kv, d_kv),
        "output": {
            "kernel": truncated_normal(ko, (num_heads, head_dim, d_out), std),  # [nh, dh, D_out]
            "bias": jnp.zeros((d_out,), jnp.float32),  # [D_out]
        },
    }


def additive_mask(key_mask: jax.Array, dtype: Any = jnp.float32) -> jax.Array:
    """``key_mask [..., Lk] bool`` (True = attend) -> ``[..., 1, 1, Lk]`` (0 or dtype min),
    broadcastable against scores ``[..., nh, Lq, Lk]``. A fully masked row gives uniform
    weights (as Hugging Face BERT), never NaN."""
    neg = jnp.asarray(jnp.finfo(dtype).min, dtype)
    add = jnp.where(key_mask.astype(bool), jnp.zeros((), dtype), neg)  # [..., Lk]
    return add[..., None, None, :]  # [..., 1, 1, Lk]


def _project(p: Params, x: jax.Array) -> jax.Array:
    """``x [..., L, D_in] -> [..., L, nh, dh]``."""
    kernel = p["kernel"]  # [D_in, nh, dh]
    bias = p["bias"].reshape(kernel.shape[-2:])  # [nh, dh]
    return matmul_einsum("...ld,dhk->...lhk", x, kernel, kernel.dtype) + bias  # [..., L, nh, dh]


def project_kv(params: Params, x_kv: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The key / value projections of :func:`attention`: ``x_kv [..., Lk, D_kv]`` -> ``(k, v)``,
    each ``[..., Lk, nh, dh]``. Keys / values that do not change between calls (the navigator's
    language tokens) are projected once and passed to :func:`attention` as ``kv``."""
    return _project(params["key"], x_kv), _project(params["value"], x_kv)


def attention(
    params: Params,
    x_q: jax.Array,
    x_kv: jax.Array | None,
    key_mask: jax.Array | None = None,
    *,
    dropout_rate: float = 0.0,
    deterministic: bool = True,
    key: jax.Array | None = None,
    return_attention: bool = False,
    kv: tuple[jax.Array, jax.Array] | None = None,
) -> jax.Array | tuple[jax.Array, jax.Array]:
    """Scaled dot-product multi-head attention (BERT / ``torch.nn.MultiheadAttention``).

    Args:
      x_q: ``[..., Lq, D_q]`` queries (self-attention: ``x_kv = x_q``).
      x_kv: ``[..., Lk, D_kv]`` keys and values (None when ``kv`` is given).
      key_mask: ``[..., Lk]`` bool, True = attend; None = attend everywhere.
      dropout_rate: dropout on the attention probabilities (BERT's attention_probs_dropout).
      kv: ``(k, v)`` already projected (:func:`project_kv` of ``x_kv``), each
        ``[..., Lk, nh, dh]``; the same result without projecting again.
    Returns:
      ``out [..., Lq, D_out]`` and, if ``return_attention``, the post-softmax (pre-dropout)
      weights ``[..., nh, Lq, Lk]``.
    """
    cdt = params["query"]["kernel"].dtype  # matmul dtype (float32, or bfloat16 when mixed)
    q = _project(params["query"], x_q)  # [..., Lq, nh, dh]
    k, v = project_kv(params, x_kv) if kv is None else kv  # [..., Lk, nh, dh] each
    head_dim = q.shape[-1]
    scores = matmul_einsum("...qhd,...khd->...hqk", q, k, cdt) / math.sqrt(head_dim)  # [..., nh, Lq, Lk]
    if key_mask is not None:
        scores = scores + additive_mask(key_mask, scores.dtype)  # [..., nh, Lq, Lk]
    weights = jax.nn.softmax(scores, axis=-1)  # [..., nh, Lq, Lk]
    probs = dropout(key, weights, dropout_rate, deterministic)  # [..., nh, Lq, Lk]
    ctx = matmul_einsum("...hqk,...khd->...qhd", probs, v, cdt)  # [..., Lq, nh, dh]
    ko = params["output"]["kernel"]  # [nh, dh, D_out]
    out = matmul_einsum("...qhd,hdo->...qo", ctx, ko, ko.dtype) + params["output"]["bias"]  # [..., Lq, D_out]
    if return_attention:
        return out, weights
    return out


# ---------------------------------------------------------------------------------------------
# Pytree helpers
# ---------------------------------------------------------------------------------------------

DECAYED_LEAVES: tuple[str, ...] = ("kernel", "table")


def decay_mask(params: Params) -> Any:
    """Pytree of bools, True for leaves named ``kernel`` or ``table`` (matrices and embedding
    tables), False for biases and LayerNorm scale / bias. Use this rather than ``ndim >= 2``
    for stacked layer params, whose biases carry a leading layer axis."""

    def leaf(path: tuple[Any, ...], _x: Any) -> bool:
        last = path[-1]
        name = getattr(last, "key", getattr(last, "name", None))
        return name in DECAYED_LEAVES

    return jax.tree_util.tree_map_with_path(leaf, params)


def count_params(params: Params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
