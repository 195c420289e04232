"""Masked cross-entropy over padded episode batches, with action-accuracy terms.

Episodes of different lengths are padded to one length ``T`` (fixed budget, compile once) and a
``mask`` marks the real steps. Every padded step is ignored: its logits and target may hold
anything (NaN logits, -1 / -100 targets) and contribute neither to the values nor to gradients.

The loss is the mean over valid steps of the whole batch (token-level mean, as
``torch.nn.functional.cross_entropy(..., ignore_index=pad)`` on the flattened batch), and 0
(no NaN, zero gradient) when no step is valid. With ``class_weights`` it is PyTorch's weighted
mean ``sum_i w[y_i] ce_i / sum_i w[y_i]`` (for the forward-heavy action imbalance).

Targets at valid steps must lie in ``[0, A)``; that is not checked inside jit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def class_weight_array(weights: tuple[float, ...] | None) -> jax.Array | None:
    """``OptimConfig.class_weights`` as the ``[A]`` float32 array :func:`masked_cross_entropy` takes."""
    return None if weights is None else jnp.asarray(weights, jnp.float32)


def masked_cross_entropy(
    logits: jax.Array,  # [B, T, A] float, unnormalised action scores
    targets: jax.Array,  # [B, T] int, expert actions in [0, A) at valid steps
    mask: jax.Array,  # [B, T] bool, True at real (non-padded) steps
    class_weights: jax.Array | None = None,  # [A] float >= 0, optional per-action weights
) -> dict[str, jax.Array]:
    """Named loss and accuracy terms (all jittable, float32 unless noted).

    - ``loss`` []: (weighted) mean CE over valid steps; 0 if there are none.
    - ``ce_sum`` []: unweighted sum of CE over valid steps.
    - ``n_valid`` [] int32: number of valid steps.
    - ``accuracy`` []: fraction of valid steps with ``argmax(logits) == target`` (0 if none).
    - ``n_correct`` [] int32.
    - ``confusion`` [A, A] int32: ``confusion[true, predicted]`` counts over valid steps.
    - ``per_action_count`` [A] int32: valid steps per true action (row sums of confusion).
    - ``per_action_accuracy`` [A]: recall per true action (0 where the action never occurs).
    """
    mask = mask.astype(bool)
    n_actions = logits.shape[-1]
    # Sanitise padded steps so NaN/inf there can reach neither values nor gradients.
    safe_logits = jnp.where(mask[..., None], logits.astype(jnp.float32), 0.0)  # [B, T, A]
    safe_targets = jnp.where(mask, targets, 0).astype(jnp.int32)  # [B, T]
    safe_targets = jnp.clip(safe_targets, 0, n_actions - 1)

    logp = jax.nn.log_softmax(safe_logits, axis=-1)  # [B, T, A]
    nll = -jnp.take_along_axis(logp, safe_targets[..., None], axis=-1)[..., 0]  # [B, T]
    valid = mask.astype(jnp.float32)  # [B, T]
    ce_sum = jnp.sum(nll * valid)
    n_valid = jnp.sum(mask.astype(jnp.int32))

    if class_weights is None:
        w = valid  # [B, T]
    else:
        w = class_weights.astype(jnp.float32)[safe_targets] * valid  # [B, T]
    w_sum = jnp.sum(w)
    loss = jnp.sum(nll * w) / jnp.where(w_sum > 0, w_sum, 1.0)

    pred = jnp.argmax(safe_logits, axis=-1).astype(jnp.int32)  # [B, T]
    correct = (pred == safe_targets) & mask  # [B, T]
    n_correct = jnp.sum(correct.astype(jnp.int32))
    accuracy = n_correct.astype(jnp.float32) / jnp.maximum(n_valid, 1).astype(jnp.float32)

    true_1h = jax.nn.one_hot(safe_targets, n_actions) * valid[..., None]  # [B, T, A]
    pred_1h = jax.nn.one_hot(pred, n_actions)  # [B, T, A]
    # float32 matmul of 0/1 values is exact up to 2^24 counts; avoids integer dots on GPU
    confusion = jnp.einsum(
        "bti,btj->ij", true_1h, pred_1h, precision=jax.lax.Precision.HIGHEST
    ).astype(jnp.int32)  # [A, A]
    per_count = jnp.sum(confusion, axis=1)  # [A]
    per_acc = jnp.diagonal(confusion).astype(jnp.float32) / jnp.maximum(per_count, 1).astype(
        jnp.float32
    )
    return {
        "loss": loss,
        "ce_sum": ce_sum,
        "n_valid": n_valid,
        "accuracy": accuracy,
        "n_correct": n_correct,
        "confusion": confusion,
        "per_action_count": per_count,
        "per_action_accuracy": per_acc,
    }
