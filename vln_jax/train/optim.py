"""AdamW with decoupled weight decay on matrices only, global-norm clipping and an lr schedule.

Pure functions over pytrees; the config is static (hashable), the state a NamedTuple::

    state = init(params, cfg)
    step = jax.jit(update, static_argnames="cfg")
    params, state, stats = step(grads, state, params, cfg=cfg)

One update, with ``t = state.step`` updates already applied and ``lr = learning_rate(t, cfg)``:

1. ``grad_norm = sqrt(sum_i ||g_i||^2)`` over every leaf (pre-clip, logged);
   ``g <- g * clip_norm / grad_norm`` if ``grad_norm > clip_norm`` (optax
   ``clip_by_global_norm``; PyTorch's ``clip_grad_norm_`` divides by ``grad_norm + 1e-6``
   instead, a relative difference below ``1e-6 / grad_norm``).
2. ``m <- b1 m + (1 - b1) g``, ``v <- b2 v + (1 - b2) g^2``,
   ``m_hat = m / (1 - b1^(t+1))``, ``v_hat = v / (1 - b2^(t+1))``.
3. ``p <- p - lr * (m_hat / (sqrt(v_hat) + eps) + wd * p)`` for matrices (``ndim >= 2``),
   ``p <- p - lr * m_hat / (sqrt(v_hat) + eps)`` otherwise (biases, LayerNorm/GroupNorm scales).

This is PyTorch ``torch.optim.AdamW`` (``p *= 1 - lr * wd`` then the bias-corrected Adam step,
eps outside the root) and optax ``chain(clip_by_global_norm, adamw(..., mask=decay_mask))``.
The moments are kept in float32 whatever the parameter dtype; new parameters keep their dtype.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.train.config import OptimConfig
from vln_jax.train.schedules import learning_rate

PyTree = Any


class OptState(NamedTuple):
    step: jax.Array  # [] int32, number of updates applied so far
    mu: PyTree  # like params, float32: first moment (EMA of gradients)
    nu: PyTree  # like params, float32: second moment (EMA of squared gradients)


def decay_mask(params: PyTree) -> PyTree:
    """Pytree of Python bools like ``params``: True where weight decay applies (ndim >= 2)."""
    return jax.tree.map(lambda p: bool(np.ndim(p) >= 2), params)


def param_counts(params: PyTree, mask: PyTree | None = None) -> dict[str, int]:
    """Elements and tensors with / without weight decay (log these at the start of training).

    Returns ``{"decayed", "not_decayed"}`` (element counts) and
    ``{"decayed_tensors", "not_decayed_tensors"}`` (leaf counts).
    """
    mask = decay_mask(params) if mask is None else mask
    counts = {"decayed": 0, "not_decayed": 0, "decayed_tensors": 0, "not_decayed_tensors": 0}
    for p, m in zip(jax.tree.leaves(params), jax.tree.leaves(mask), strict=True):
        key = "decayed" if m else "not_decayed"
        counts[key] += int(np.size(p))
        counts[f"{key}_tensors"] += 1
    return counts


def global_norm(tree: PyTree) -> jax.Array:
    """``sqrt(sum of squares of every element)``, float32 scalar."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def init(params: PyTree, cfg: OptimConfig) -> OptState:
    """Zero moments like ``params`` (float32) and step 0."""
    del cfg  # the state does not depend on the config; kept for a uniform signature
    zeros = jax.tree.map(lambda p: jnp.zeros(jnp.shape(p), jnp.float32), params)
    return OptState(step=jnp.zeros((), jnp.int32), mu=zeros, nu=jax.tree.map(jnp.copy, zeros))


def update(
    grads: PyTree,
    state: OptState,
    params: PyTree,
    cfg: OptimConfig,
    mask: PyTree | None = None,
) -> tuple[PyTree, OptState, dict[str, jax.Array]]:
    """One AdamW step. Returns ``(new_params, new_state, stats)``.

    ``stats``: ``grad_norm`` (before clipping), ``clip_scale`` (1 when not clipped), ``lr``
    (the lr used by this update), ``update_norm`` (||lr * (adam + wd * p)||, the step taken), ``param_norm``
    (||new_params||). ``mask`` defaults to :func:`decay_mask` (Python bools, resolved at trace
    time); a custom mask may hold Python bools (close over it, e.g. ``functools.partial``) or
    [] bool arrays (may be traced). Jit with ``cfg`` static.
    """
    mask = decay_mask(params) if mask is None else mask
    b1, b2 = cfg.betas
    lr = learning_rate(state.step, cfg)  # [] float32, lr of the update number state.step

    grad_norm = global_norm(grads)  # [] pre-clip
    if cfg.clip_norm is None:
        clip_scale = jnp.ones((), jnp.float32)
    else:
        safe = jnp.maximum(grad_norm, jnp.finfo(jnp.float32).tiny)
        clip_scale = jnp.where(grad_norm > cfg.clip_norm, cfg.clip_norm / safe, 1.0)
    g = jax.tree.map(lambda x: x.astype(jnp.float32) * clip_scale, grads)

    t = state.step + 1  # [] int32, this update's number (1-based) for bias correction
    bc1 = 1.0 - jnp.asarray(b1, jnp.float32) ** t
    bc2 = 1.0 - jnp.asarray(b2, jnp.float32) ** t
    mu = jax.tree.map(lambda m, x: (1.0 - b1) * x + b1 * m, state.mu, g)
    nu = jax.tree.map(lambda v, x: (1.0 - b2) * jnp.square(x) + b2 * v, state.nu, g)

    def leaf_step(p, m, v, decay):  # -> [*p.shape] float32, lr * (adam + wd * p)
        step = (m / bc1) / (jnp.sqrt(v / bc2) + cfg.eps)
        if cfg.weight_decay > 0.0:
            wd = cfg.weight_decay * p.astype(jnp.float32)
            if isinstance(decay, (bool, np.bool_)):  # static mask (the default)
                step = step + wd if decay else step
            else:  # traced mask leaf (a [] bool array)
                step = step + jnp.where(decay, wd, 0.0)
        return lr * step

    steps = jax.tree.map(leaf_step, params, mu, nu, mask)
    new_params = jax.tree.map(
        lambda p, d: (p.astype(jnp.float32) - d).astype(p.dtype), params, steps
    )
    stats = {
        "grad_norm": grad_norm,
        "clip_scale": clip_scale,
        "lr": lr,
        "update_norm": global_norm(steps),
        "param_norm": global_norm(new_params),
    }
    return new_params, OptState(step=t, mu=mu, nu=nu), stats
