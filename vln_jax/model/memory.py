"""MGDM-style memory for the navigator: a short-term memory of history tokens with
entropy-guided forgetting, and a long-term memory bank of (observation feature, expert action)
pairs retrieved by cosine similarity. Pure functions over fixed-size buffers (jit / vmap safe).

Short-term memory (:class:`ShortTermMemory`)
--------------------------------------------
A buffer of the last ``N`` history tokens ``tokens [N, H]`` (oldest first) with the action
probabilities of the step that wrote each token, ``conf [N, A]``, and a fill ``count``. Rows
``>= count`` are zeros and masked out (:func:`short_mask`). :func:`short_push` appends a token;
when the buffer is full it first forgets one slot by **entropy-guided pooling**
(:func:`entropy_pool`), then writes the new token into the freed last row, so ``count`` stays N.

Entropy-guided pooling, exactly. For each index ``i in 0..N-1`` the candidate ``P_i`` turns the
N rows ``m_0..m_{N-1}`` into N-1 rows by averaging ``m_i`` into each of its neighbours and
dropping it (the ends have one neighbour, so they merge with it)::

    P_i[j] = m_j                      for j <  i-1
    P_i[j] = (m_{i-1} + m_i) / 2      for j == i-1   (i >= 1)
    P_i[j] = (m_i + m_{i+1}) / 2      for j == i     (i <= N-2)
    P_i[j] = m_{j+1}                  for j >  i

    i = 0:    [(m0+m1)/2, m2, ..., m_{N-1}]
    0<i<N-1:  [m0, ..., (m_{i-1}+m_i)/2, (m_i+m_{i+1})/2, ..., m_{N-1}]
    i = N-1:  [m0, ..., m_{N-3}, (m_{N-2}+m_{N-1})/2]

:func:`pool_matrices` gives these as constant matrices ``W [N, N-1, N]`` (``P_i = W[i] @ m``).
The confidences are pooled with the same ``W[i]`` (``C_i = W[i] @ conf``, [N-1, A]), normalised
over all their entries (``p = C_i / sum(C_i)``) and scored by the Shannon entropy
``E_i = -sum p log p`` (natural log, ``0 log 0 = 0``). The candidate with the minimum entropy is
kept (ties: the lowest index, as ``argmin``). Since each row of ``conf`` is a probability vector,
``sum(C_i) = N-1`` and ``E_i = log(N-1) + mean_j H(C_i[j])``: the kept pooling is the one whose
merged action distributions stay sharpest, i.e. the merge of neighbours the policy was equally
sure about (averaging disagreeing distributions raises their entropy).

Long-term memory (:class:`Bank`)
--------------------------------
A fixed bank of ``K`` (feature ``[H]``, expert action) pairs from the training set
(:func:`build_bank`, host-side; features stored L2-normalised, padded rows invalid). For the
current observation feature ``q`` the ``k`` most cosine-similar valid entries are retrieved
(:func:`retrieve`); their actions give the prior ``prior = mean one-hot(action) [A]`` over the
valid retrieved entries (all zeros if none), blended into the logits (:func:`blend_logits`)::

    logits' = logits + w * log(prior + eps)

``w = 0`` is the plain policy; a large ``w`` makes the retrieved majority action win. With an
empty bank the shift is the constant ``w log eps`` and the softmax is unchanged.

:func:`lxrt_apply` runs the navigator's LXRT layers (the same params as
:mod:`vln_jax.model.lxrt`) with extra key/value tokens: in each layer's self-attention the
queries ``[state; visual]`` attend to ``[state; visual; memory tokens]`` (memory masked by
count, never updated by the layers). With an empty memory it equals :func:`lxrt.apply`.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import xlogy

from vln_jax.config import ConfigError, _check_float, _check_int
from vln_jax.model import nn

Params = dict


@dataclass(frozen=True)
class MemoryConfig:
    """Sizes and weights of the navigator's memory variants (``NavigatorConfig.memory_cfg``)."""

    SECTION: typing.ClassVar[str] = "navigator.memory_cfg"
    short_size: int = 20  # N history tokens (MGDM's release: 20)
    long_topk: int = 5  # k retrieved bank entries
    long_weight: float = 1.0  # w in logits + w * log(prior + eps)
    long_eps: float = 1e-3  # eps in log(prior + eps)
    topo_capacity: int = 100  # C graph nodes
    topo_threshold: float = 0.8  # a node is added when cos(visual, last node) < threshold

    def __post_init__(self) -> None:
        _check_int(self, "short_size", 2, 1024)
        _check_int(self, "long_topk", 1, 1024)
        _check_float(self, "long_weight", 0.0, 100.0)
        _check_float(self, "long_eps", 0.0, 1.0, lo_open=True)
        _check_int(self, "topo_capacity", 1, 4096)
        _check_float(self, "topo_threshold", -1.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Short-term memory
# ---------------------------------------------------------------------------------------------


class ShortTermMemory(NamedTuple):
    tokens: jax.Array  # [N, H] float32 history tokens, oldest first; rows >= count are zeros
    conf: jax.Array  # [N, A] float32 action probabilities of the step that wrote each row
    count: jax.Array  # [] int32 filled rows, 0..N


def short_init(size: int, hidden: int, num_actions: int) -> ShortTermMemory:
    return ShortTermMemory(jnp.zeros((size, hidden), jnp.float32),
                           jnp.zeros((size, num_actions), jnp.float32), jnp.zeros((), jnp.int32))


def short_mask(mem: ShortTermMemory) -> jax.Array:
    """[N] bool: True at filled rows."""
    return jnp.arange(mem.tokens.shape[0]) < mem.count


def pool_matrices(n: int) -> np.ndarray:
    """``W [n, n-1, n]`` float32: candidate ``i`` is ``W[i] @ rows`` (see the module docstring)."""
    if n < 2:
        raise ValueError(f"pool_matrices: n={n}; entropy pooling needs n >= 2 rows")
    w = np.zeros((n, n - 1, n), np.float32)
    for i in range(n):
        for j in range(n - 1):
            if j < i - 1:
                w[i, j, j] = 1.0
            elif j == i - 1:
                w[i, j, i - 1] = w[i, j, i] = 0.5
            elif j == i:
                w[i, j, i] = w[i, j, i + 1] = 0.5
            else:
                w[i, j, j + 1] = 1.0
    return w


def candidate_entropy(conf: jax.Array) -> jax.Array:
    """conf [N, A] >= 0 -> [N] entropy (nats) of each candidate's normalised pooled confidences."""
    w = jnp.asarray(pool_matrices(conf.shape[0]))  # [N, N-1, N]
    c = jnp.einsum("ijn,na->ija", w, conf.astype(jnp.float32))  # [N, N-1, A]
    p = c / jnp.maximum(c.sum(axis=(1, 2), keepdims=True), 1e-30)  # [N, N-1, A]
    return -jnp.sum(xlogy(p, p), axis=(1, 2))  # [N]


def entropy_pool(tokens: jax.Array, conf: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """tokens [N, H], conf [N, A] -> (pooled tokens [N-1, H], pooled conf [N-1, A], the kept
    candidate index [] int32): the minimum-entropy candidate (lowest index on ties)."""
    w = jnp.asarray(pool_matrices(tokens.shape[0]))  # [N, N-1, N]
    choice = jnp.argmin(candidate_entropy(conf)).astype(jnp.int32)
    wi = w[choice]  # [N-1, N]
    return wi @ tokens, wi @ conf, choice


def short_push(mem: ShortTermMemory, token: jax.Array, probs: jax.Array) -> ShortTermMemory:
    """Append token [H] with its step's action probabilities probs [A]. Not full: write row
    ``count``. Full: entropy-pool N -> N-1 rows, then write the new token in the last row."""
    n = mem.tokens.shape[0]
    token = token.astype(jnp.float32)
    probs = probs.astype(jnp.float32)
    full = mem.count >= n
    pt, pc, _ = entropy_pool(mem.tokens, mem.conf)  # [N-1, H], [N-1, A]
    pooled_t = jnp.concatenate([pt, token[None]])  # [N, H]
    pooled_c = jnp.concatenate([pc, probs[None]])  # [N, A]
    idx = jnp.minimum(mem.count, n - 1)
    filled_t = mem.tokens.at[idx].set(token)
    filled_c = mem.conf.at[idx].set(probs)
    return ShortTermMemory(jnp.where(full, pooled_t, filled_t), jnp.where(full, pooled_c, filled_c),
                           jnp.minimum(mem.count + 1, n).astype(jnp.int32))


# ---------------------------------------------------------------------------------------------
# LXRT with memory tokens as extra keys / values of the self-attention
# ---------------------------------------------------------------------------------------------


def lxrt_layer(p: Params, x: jax.Array, lang: jax.Array, lang_mask: jax.Array, mem: jax.Array,
               mem_mask: jax.Array, eps: float = nn.BERT_LN_EPS, kv: tuple[jax.Array, jax.Array] | None = None
               ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """x [2, H], lang [L, H], mem [M, H], mem_mask [M] bool -> (x [2, H], (cross weights
    [nh, 2, L], self weights [nh, 2, 2+M] over [state, visual, memory])). ``kv``: this layer's
    projected language (k, v) [L, nh, dh] each (:func:`vln_jax.model.lxrt.language_kv`)."""
    c, w_cross = nn.attention(p["cross"], x, lang, lang_mask, return_attention=True, kv=kv)
    x = nn.layer_norm(p["cross_norm"], x + c, eps)
    mem_kv = jnp.concatenate([x, mem.astype(x.dtype)])  # [2+M, H]
    mem_kv_mask = jnp.concatenate([jnp.ones((x.shape[0],), bool), mem_mask])  # [2+M]
    s, w_self = nn.attention(p["self"], x, mem_kv, mem_kv_mask, return_attention=True)
    x = nn.layer_norm(p["self_norm"], x + s, eps)
    f = nn.dense(p["ffn_out"], nn.gelu(nn.dense(p["ffn_in"], x)))
    x = nn.layer_norm(p["ffn_norm"], x + f, eps)
    return x, (w_cross, w_self)


def lxrt_apply(params: Params, x: jax.Array, lang: jax.Array, lang_mask: jax.Array, mem: jax.Array,
               mem_mask: jax.Array, kv: tuple[jax.Array, jax.Array] | None = None
               ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """All (stacked) LXRT layers: x [2, H] -> x [2, H], weights ([N, nh, 2, L], [N, nh, 2, 2+M]).
    ``kv``: the stacked language (k, v) [N, L, nh, dh] of :func:`vln_jax.model.lxrt.language_kv`."""

    def body(h, p_kv):
        p, kv_layer = p_kv
        return lxrt_layer(p, h, lang, lang_mask, mem, mem_mask, kv=kv_layer)

    return jax.lax.scan(body, x, (params, kv))


# ---------------------------------------------------------------------------------------------
# Long-term memory
# ---------------------------------------------------------------------------------------------


class Bank(NamedTuple):
    features: jax.Array  # [K, H] float32 L2-normalised observation features (zeros where invalid)
    actions: jax.Array  # [K] int32 expert action (navigator index) at that observation
    valid: jax.Array  # [K] bool


def _unit(x: jax.Array, axis: int = -1) -> jax.Array:
    return x / jnp.maximum(jnp.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


def build_bank(features: typing.Any, actions: typing.Any, valid: typing.Any = None,
               capacity: int | None = None, num_actions: int | None = None) -> Bank:
    """Host-side builder from training-set features [M, H] (any leading dims, flattened) and
    their expert labels [M] int (``valid [M]`` bool drops padded steps).

    ``capacity``: the fixed bank size K (default: the number of valid rows). More valid rows
    than K: an evenly spaced subset (deterministic, keeps the data order's coverage); fewer:
    padded with invalid rows. ``num_actions``: if given, labels outside ``[0, num_actions)``
    are an error."""
    f = np.asarray(features, np.float32)
    a = np.asarray(actions)
    if f.ndim < 2 or f.shape[:-1] != a.shape:
        raise ValueError(f"build_bank: features {f.shape} and actions {a.shape}: expected "
                         "features [..., H] and actions [...] with the same leading shape")
    f = f.reshape(-1, f.shape[-1])
    a = a.reshape(-1).astype(np.int32)
    v = np.ones(a.shape, bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    if v.shape != a.shape:
        raise ValueError(f"build_bank: valid has {v.shape[0]} entries, actions {a.shape[0]}")
    f, a = f[v], a[v]
    if num_actions is not None and a.size and (a.min() < 0 or a.max() >= num_actions):
        raise ValueError(f"build_bank: actions must lie in [0, {num_actions}); got "
                         f"[{a.min()}, {a.max()}]")
    k = a.shape[0] if capacity is None else int(capacity)
    if k < 1:
        raise ConfigError(f"build_bank: capacity={k}: must be >= 1 (and the data non-empty)")
    if a.shape[0] > k:
        keep = np.round(np.linspace(0, a.shape[0] - 1, k)).astype(np.int64)
        f, a = f[keep], a[keep]
    m = a.shape[0]
    norm = np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
    feats = np.zeros((k, f.shape[-1]), np.float32)
    feats[:m] = f / norm
    acts = np.zeros((k,), np.int32)
    acts[:m] = a
    ok = np.zeros((k,), bool)
    ok[:m] = True
    return Bank(jnp.asarray(feats), jnp.asarray(acts), jnp.asarray(ok))


def retrieve(bank: Bank, query: jax.Array, k: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """query [H] -> (indices [k] int32, cosine similarities [k], valid [k] bool), most similar
    first (``k`` is clipped to the bank size). Invalid rows rank last and are marked invalid."""
    k = min(int(k), bank.features.shape[0])
    sim = bank.features @ _unit(query.astype(jnp.float32))  # [K]
    sim = jnp.where(bank.valid, sim, -jnp.inf)
    top, idx = jax.lax.top_k(sim, k)  # [k], [k]
    return idx.astype(jnp.int32), top, bank.valid[idx]


def action_prior(bank: Bank, query: jax.Array, k: int, num_actions: int) -> jax.Array:
    """[A] mean one-hot of the retrieved (valid) entries' actions; zeros if none is valid."""
    idx, _, ok = retrieve(bank, query, k)
    onehot = jax.nn.one_hot(bank.actions[idx], num_actions) * ok[:, None]  # [k, A]
    return onehot.sum(0) / jnp.maximum(ok.sum(), 1)


def blend_logits(logits: jax.Array, prior: jax.Array, weight: float, eps: float) -> jax.Array:
    """logits [A] + weight * log(prior [A] + eps)."""
    return logits + weight * jnp.log(prior.astype(logits.dtype) + eps)
