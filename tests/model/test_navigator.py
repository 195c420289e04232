"""The navigator (small preset): shapes, recurrence, causality, batching, and that it learns."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.model import navigator as nav
from vln_jax.train import losses, optim
from vln_jax.train.config import OptimConfig

CFG = nav.preset("small")
T = 4


@pytest.fixture(scope="module")
def model():
    params = jax.jit(nav.init, static_argnums=1)(jax.random.PRNGKey(0), CFG)
    apply = jax.jit(functools.partial(nav.apply, cfg=CFG, return_attention=True))
    return params, apply


def episode(seed, t=T):
    rng = np.random.default_rng(seed)
    vc = CFG.vision
    ids = np.zeros(CFG.language.max_len, np.int32)
    n = int(rng.integers(5, 20))
    ids[:n] = rng.integers(5, CFG.language.vocab_size, n)
    ids[0], ids[n - 1] = 2, 3
    mask = ids > 0
    rgb = rng.normal(size=(t, vc.image_height, vc.image_width, 3)).astype(np.float32)
    depth = rng.normal(size=(t, vc.depth_height, vc.depth_width, 1)).astype(np.float32)
    return jnp.asarray(ids), jnp.asarray(mask), jnp.asarray(rgb), jnp.asarray(depth)


def test_shapes_and_attention(model):
    params, apply = model
    out = apply(params, *episode(0))
    h = CFG.language.hidden_size
    assert out.logits.shape == (T, CFG.num_actions) and out.state.shape == (T, h)
    n, nh, L = CFG.lxrt_layers, CFG.language.num_heads, CFG.language.max_len
    assert out.lang_attention.shape == (T, n, nh, L) and out.visual_attention.shape == (T, n, nh, 2)
    np.testing.assert_allclose(np.asarray(out.lang_attention.sum(-1)), 1.0, atol=1e-5)
    ids, mask = episode(0)[:2]
    assert float(jnp.abs(out.lang_attention[..., ~np.asarray(mask)]).max()) < 1e-6, "padding got attention"


def test_scan_equals_manual_recurrence(model):
    params, apply = model
    ids, mask, rgb, depth = episode(1)
    out = apply(params, ids, mask, rgb, depth)
    lang = nav.encode_language(params, ids, mask, CFG)
    vis = nav.visual_tokens(params, rgb, depth, CFG)
    state = lang[0]
    for t in range(T):
        state, logits, _ = nav.step(params, state, vis[t], lang, mask)
        np.testing.assert_allclose(np.asarray(logits), np.asarray(out.logits[t]), rtol=1e-4, atol=1e-5)


def test_causal_future_frames_do_not_change_past_logits(model):
    params, apply = model
    ids, mask, rgb, depth = episode(2)
    a = apply(params, ids, mask, rgb, depth).logits
    b = apply(params, ids, mask, rgb.at[2:].set(0.0), depth.at[2:].set(5.0)).logits
    np.testing.assert_allclose(np.asarray(a[:2]), np.asarray(b[:2]), atol=1e-6)
    assert not np.allclose(np.asarray(a[2:]), np.asarray(b[2:]))


def test_batched_equals_single(model):
    params, apply = model
    eps = [episode(s) for s in (3, 4)]
    batch = [jnp.stack(x) for x in zip(*eps)]
    out = jax.vmap(lambda *e: apply(params, *e).logits)(*batch)
    for i, e in enumerate(eps):
        np.testing.assert_allclose(np.asarray(out[i]), np.asarray(apply(params, *e).logits), rtol=1e-4, atol=1e-5)


def test_it_learns_two_episodes():
    """Teacher forcing with masked CE + AdamW overfits two tiny episodes."""
    params = jax.jit(nav.init, static_argnums=1)(jax.random.PRNGKey(1), CFG)
    eps = [episode(s) for s in (5, 6)]
    batch = [jnp.stack(x) for x in zip(*eps)]
    targets = jnp.array([[0, 1, 2, 0], [2, 2, 1, 0]], jnp.int32)
    valid = jnp.array([[1, 1, 1, 1], [1, 1, 1, 0]], bool)  # second episode is padded at t=3
    ocfg = OptimConfig(lr=3e-3, schedule="constant", weight_decay=0.0)

    def loss_fn(p):
        logits = jax.vmap(lambda *e: nav.apply(p, *e, CFG).logits)(*batch)
        return losses.masked_cross_entropy(logits, targets, valid)["loss"]

    @jax.jit
    def train_step(p, s):
        loss, g = jax.value_and_grad(loss_fn)(p)
        p, s, _ = optim.update(g, s, p, ocfg)
        return p, s, loss

    state = optim.init(params, ocfg)
    first = None
    for _ in range(60):
        params, state, loss = train_step(params, state)
        first = float(loss) if first is None else first
    assert float(loss) < 0.3 * first, (first, float(loss))
