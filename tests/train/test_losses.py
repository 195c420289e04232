"""Masked cross-entropy over padded episodes: by hand, against torch, empty batches, jit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.train.losses import masked_cross_entropy

NAN = float("nan")
_ce = jax.jit(masked_cross_entropy)  # one compile per shape keeps the tests fast
_ce_grad = jax.jit(jax.grad(lambda lg, t, m: masked_cross_entropy(lg, t, m)["loss"]))


def _hand_batch():
    # B = 2 episodes, T = 3 padded steps, A = 3 actions. Padded steps hold NaN logits and -100.
    logits = jnp.array(
        [
            [[0.0, 0.0, 0.0], [math.log(2.0), 0.0, 0.0], [NAN, NAN, NAN]],
            [[0.0, math.log(3.0), 0.0], [NAN, NAN, NAN], [NAN, NAN, NAN]],
        ]
    )  # [2, 3, 3]
    targets = jnp.array([[1, 0, -100], [2, -100, -100]])  # [2, 3]
    mask = jnp.array([[True, True, False], [True, False, False]])  # [2, 3]
    return logits, targets, mask


def test_hand_computed_example():
    logits, targets, mask = _hand_batch()
    out = _ce(logits, targets, mask)
    # Valid steps:
    #   ep 0 t 0: softmax [1/3, 1/3, 1/3], target 1 -> ce = ln 3;   argmax 0 (first tie) wrong
    #   ep 0 t 1: softmax [2/4, 1/4, 1/4], target 0 -> ce = ln 2;   argmax 0 right
    #   ep 1 t 0: softmax [1/5, 3/5, 1/5], target 2 -> ce = ln 5;   argmax 1 wrong
    # loss = (ln 3 + ln 2 + ln 5) / 3 = ln(30) / 3 = 1.1337324
    np.testing.assert_allclose(out["loss"], math.log(30.0) / 3, rtol=1e-6)
    np.testing.assert_allclose(out["ce_sum"], math.log(30.0), rtol=1e-6)
    assert int(out["n_valid"]) == 3 and int(out["n_correct"]) == 1
    np.testing.assert_allclose(out["accuracy"], 1 / 3, rtol=1e-6)
    # confusion[true, predicted]: (1 -> 0), (0 -> 0), (2 -> 1)
    np.testing.assert_array_equal(out["confusion"], [[1, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(out["per_action_count"], [1, 1, 1])
    np.testing.assert_allclose(out["per_action_accuracy"], [1.0, 0.0, 0.0])
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in out.values())


def test_gradients_ignore_padding():
    logits, targets, mask = _hand_batch()
    g = _ce_grad(logits, targets, mask)
    assert bool(jnp.all(jnp.isfinite(g))), "NaN logits at padded steps leaked into the gradient"
    np.testing.assert_array_equal(g[~mask], 0.0)
    # d loss / d logits at a valid step = (softmax - onehot(target)) / n_valid
    np.testing.assert_allclose(g[0, 1], (np.array([0.5, 0.25, 0.25]) - [1, 0, 0]) / 3, rtol=1e-6)


def test_no_valid_steps_is_zero_without_nan():
    logits = jnp.full((2, 4, 3), NAN)
    targets = jnp.full((2, 4), -1)
    mask = jnp.zeros((2, 4), bool)
    out = _ce(logits, targets, mask)
    assert float(out["loss"]) == 0.0 and float(out["accuracy"]) == 0.0
    assert int(out["n_valid"]) == 0
    np.testing.assert_array_equal(out["confusion"], 0)
    np.testing.assert_array_equal(out["per_action_accuracy"], 0.0)
    g = _ce_grad(logits, targets, mask)
    np.testing.assert_array_equal(g, 0.0)
    w = _ce(logits, targets, mask, class_weights=jnp.ones(3))
    assert float(w["loss"]) == 0.0


@pytest.mark.parametrize("weighted", [False, True])
def test_matches_torch_cross_entropy_on_valid_entries(weighted):
    import torch  # test extra: a missing reference fails, never skips
    rng = np.random.default_rng(0)
    B, T, A = 4, 7, 4
    logits = rng.normal(size=(B, T, A)).astype(np.float32) * 3
    targets = rng.integers(0, A, size=(B, T))
    lengths = np.array([7, 3, 1, 5])
    mask = np.arange(T)[None] < lengths[:, None]  # [B, T]
    targets_pad = np.where(mask, targets, -100)
    weights = np.array([0.2, 1.0, 2.5, 0.7], np.float32) if weighted else None
    ref = torch.nn.functional.cross_entropy(
        torch.tensor(logits).reshape(-1, A),
        torch.tensor(targets_pad).reshape(-1),
        weight=None if weights is None else torch.tensor(weights),
        ignore_index=-100,
    )
    out = _ce(
        jnp.asarray(logits),
        jnp.asarray(targets_pad),
        jnp.asarray(mask),
        class_weights=None if weights is None else jnp.asarray(weights),
    )
    np.testing.assert_allclose(out["loss"], ref.item(), rtol=1e-6, err_msg="vs torch CE")
    # Accuracy and confusion against numpy on the valid entries.
    pred = logits.argmax(-1)
    np.testing.assert_allclose(out["accuracy"], (pred == targets)[mask].mean(), rtol=1e-6)
    conf = np.zeros((A, A), int)
    np.add.at(conf, (targets[mask], pred[mask]), 1)
    np.testing.assert_array_equal(out["confusion"], conf)


def test_jit_matches_eager():
    logits, targets, mask = _hand_batch()
    eager = masked_cross_entropy(logits, targets, mask)
    jitted = _ce(logits, targets, mask)
    assert eager.keys() == jitted.keys()
    for k in eager:
        np.testing.assert_allclose(jitted[k], eager[k], rtol=1e-6, err_msg=k)
    # vmap over a leading axis of batches == per-batch results.
    stacked = jax.tree.map(lambda x: jnp.stack([x, x[::-1]]), (logits, targets, mask))
    vm = jax.vmap(masked_cross_entropy)(*stacked)
    one = _ce(logits[::-1], targets[::-1], mask[::-1])
    np.testing.assert_allclose(vm["loss"][1], one["loss"], rtol=1e-6)
    np.testing.assert_array_equal(vm["confusion"][1], one["confusion"])
