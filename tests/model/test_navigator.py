"""The navigator (small preset): shapes, recurrence, causality, batching, and that it learns."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.model import lxrt
from vln_jax.model import navigator as nav
from vln_jax.train import optim
from vln_jax.train.config import OptimConfig

CFG = nav.preset("small")
T = 4


@pytest.fixture(scope="module")
def model():
    # eager init (typed key): op by op, the programs every file's eager small-preset init shares
    # in the compilation cache (a jitted init was a ~10 s compile of this file's own)
    params = nav.init(jax.random.key(0), CFG)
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


@jax.jit
def tokens(params, ids, mask, rgb, depth):  # noqa: ANN001, ANN201
    """The language and visual tokens, jitted (eager, op by op, they compiled ~6 s of small
    programs on CPU)."""
    return nav.encode_language(params, ids, mask, CFG), nav.visual_tokens(params, rgb, depth, CFG)


def test_scan_equals_manual_recurrence(model):
    params, apply = model
    ids, mask, rgb, depth = episode(1)
    out = apply(params, ids, mask, rgb, depth)
    lang, vis = tokens(params, ids, mask, rgb, depth)
    lang_kv = lxrt.language_kv(params["lxrt"], lang)  # apply projects the language K/V once
    state = lang[0]
    for t in range(T):
        with_kv = nav.step(params, state, vis[t], lang, mask, lang_kv)
        state, logits, w = nav.step(params, state, vis[t], lang, mask)  # projects them itself
        for got, want in zip(jax.tree.leaves(with_kv), jax.tree.leaves((state, logits, w)), strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(logits), np.asarray(out.logits[t]), rtol=1e-4, atol=1e-5)


def test_scan_unroll_is_the_same_function(model):
    """``NavigatorConfig.scan_unroll`` only changes how the loop is compiled (3 does not divide
    T = 4: the remainder step too)."""
    params, _ = model
    ids, mask, rgb, depth = episode(4)
    lang, vis = tokens(params, ids, mask, rgb, depth)
    ref = jax.jit(nav.scan_steps)(params, lang, mask, vis)
    got = jax.jit(functools.partial(nav.scan_steps, unroll=3))(params, lang, mask, vis)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="scan_unroll"):
        dataclasses.replace(CFG, scan_unroll=-1)
    auto = dataclasses.replace(CFG, scan_unroll=0)  # the default: per backend
    assert nav.resolved_scan_unroll(auto, "gpu") == nav.AUTO_SCAN_UNROLL["gpu"] > 1
    assert nav.resolved_scan_unroll(auto, "cpu") == 1 == nav.resolved_scan_unroll(auto)
    assert nav.resolved_scan_unroll(dataclasses.replace(CFG, scan_unroll=3), "gpu") == 3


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


T_TRAIN = 5  # tests/train/test_native_train.py's training batches: B = 2, T = 5 (its longest episode)


def two_episode_batch(seeds: tuple[int, int]) -> tuple:
    """A training batch as ``loop.train`` feeds ``loop.train_step``: two episodes of T_TRAIN
    steps, the second padded after 3 steps; raw uint8 frames and metre depths, sharded over a
    1-device data mesh and preprocessed by ``data.prepare_batch``. Both tests below use it with
    params replicated over that mesh and typed keys, as the loop does: small preset, B = 2,
    T = 5 and lr 1e-3 are test_native_train's steps too, so the fp32 train step is one compiled
    program for both files (a persistent-cache hit in whichever runs second)."""
    from vln_jax.train import data as data_mod
    from vln_jax.train import parallel

    vc = CFG.vision
    rng = np.random.default_rng(seeds[0])
    ids, mask = (np.stack(x) for x in zip(*(episode(s)[:2] for s in seeds)))
    raw = {"ids": ids, "lang_mask": mask,
           "actions": np.array([[0, 1, 2, 1, 0], [2, 2, 1, 0, 0]], np.int32),
           "valid": np.array([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]], bool),
           "rgb_raw": rng.integers(0, 256, (2, T_TRAIN, vc.image_height, vc.image_width, 3), dtype=np.uint8),
           "depth_raw": rng.uniform(0.2, 5.0, (2, T_TRAIN, vc.depth_height, vc.depth_width)).astype(np.float32)}
    mesh = parallel.data_mesh(jax.devices()[:1])
    return data_mod.prepare_batch(parallel.shard_batch(raw, mesh), vc), mesh


OCFG = OptimConfig(lr=1e-3)


def replicated_state(params, mesh) -> tuple:  # noqa: ANN001
    """(params, AdamW state) replicated over ``mesh`` (``loop.train``'s layout)."""
    from vln_jax.train import parallel

    return parallel.replicate((params, optim.init(params, OCFG)), mesh)


def test_it_learns_two_episodes():
    """The training loop's step (teacher forcing, masked CE, AdamW, dropout on) overfits two tiny
    episodes."""
    from vln_jax.train.loop import train_step

    params = nav.init(jax.random.key(1), CFG)
    b, mesh = two_episode_batch((5, 6))
    params, state = replicated_state(params, mesh)
    first = None
    for i in range(60):
        params, state, st = train_step(params, state, b, jax.random.fold_in(jax.random.key(100), i), CFG, OCFG)
        first = float(st["loss"]) if first is None else first
    assert float(st["loss"]) < 0.3 * first, (first, float(st["loss"]))


def test_bad_inputs_name_expected_shape_and_dtype(model):
    params, _ = model
    ids, mask, rgb, depth = episode(7)
    L, vc = CFG.language.max_len, CFG.vision
    cases = [
        ((ids[:40], mask, rgb, depth), r"ids has shape \(40,\) dtype int32; expected \[80\] int32"),
        ((ids.astype(jnp.float32), mask, rgb, depth), r"ids has shape \(80,\) dtype float32"),
        ((ids, mask[:10], rgb, depth), r"mask has shape \(10,\) .*expected \[80\] bool"),
        ((ids, mask, rgb[:, :32], depth), r"rgb has shape \(4, 32, 64, 3\) dtype float32; "
                                          r"expected \[T, 64, 64, 3\] float32"),
        ((ids, mask, (rgb * 0).astype(jnp.uint8), depth), r"rgb .* dtype uint8; .*resnet.preprocess"),
        ((ids, mask, rgb[None], depth), r"rgb has shape \(1, 4, 64, 64, 3\)"),
        ((ids, mask, rgb, depth[:3]), r"depth has shape \(3, 64, 64, 1\) dtype float32; "
                                      r"expected \[4, 64, 64, 1\] float32 \(the same T as rgb"),
        ((ids, mask, rgb, depth[..., 0]), r"depth has shape \(4, 64, 64\)"),
        ((ids, mask, rgb, depth.astype(jnp.int32)), r"depth .* dtype int32"),
    ]
    assert (L, vc.image_height) == (80, 64)
    for args, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            nav.apply(params, *args, CFG)
    with pytest.raises(ValueError, match="rgb has shape"):  # also under jit (shapes are static)
        jax.jit(functools.partial(nav.apply, cfg=CFG))(params, ids, mask, rgb[:, :, :10], depth)


def test_mixed_precision_bf16_close_to_fp32():
    """bf16 matmuls (f32 master weights): same train step, loss close to fp32, f32 params."""
    from vln_jax.train.loop import train_step

    cfg16 = dataclasses.replace(CFG, compute_dtype="bfloat16")
    params = nav.init(jax.random.key(3), CFG)
    b, mesh = two_episode_batch((8, 9))
    key = jax.random.key(4)
    p32, _, s32 = train_step(*replicated_state(params, mesh), b, key, CFG, OCFG)
    p16, o16, s16 = train_step(*replicated_state(params, mesh), b, key, cfg16, OCFG)
    assert abs(float(s16["loss"]) - float(s32["loss"])) < 2e-2 * float(s32["loss"]), (s16, s32)
    assert abs(float(s16["grad_norm"]) / float(s32["grad_norm"]) - 1) < 0.1
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(p16)), "master weights must stay f32"
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(o16.mu))
    # the forward really runs bf16 matmuls / convs, and only with compute_dtype="bfloat16"
    first = [b[k][0] for k in ("ids", "lang_mask", "rgb", "depth")]  # episode 8's inputs
    one = lambda c: str(jax.make_jaxpr(functools.partial(nav.apply, cfg=c))(params, *first))
    assert "bf16" in one(cfg16) and "bf16" not in one(CFG)
    with pytest.raises(Exception, match="navigator.compute_dtype"):
        dataclasses.replace(CFG, compute_dtype="float16")
