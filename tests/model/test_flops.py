"""Analytic FLOP counts: hand-computed values and XLA's cost analysis of the same programs."""

import dataclasses

import jax
import jax.numpy as jnp

from vln_jax.model import bert, depth_cnn, flops, navigator, resnet

PAPER = navigator.preset("paper")
SMALL = navigator.preset("small")
S = jax.ShapeDtypeStruct


def xla_flops(fn, *args) -> float:
    ca = jax.jit(fn).lower(*args).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float(ca["flops"])


def test_hand_computed_paper_counts():
    # stem: 224 -> (224 + 6 - 7) // 2 + 1 = 112; max pool 112 -> 56
    assert flops.conv_out(224, 7, 2, 3) == 112 and flops.conv_out(112, 3, 2, 1) == 56
    # ResNet-18 at 224x224: 1.8136 G multiply-adds (the usual "1.8 GFLOPs" counts MACs)
    assert flops.resnet_flops(PAPER.vision) == 3_627_122_688
    # one BERT layer at L=80, H=768, I=3072:
    #   Q/K/V/O 4 * 80 * 768 * 768 * 2 = 377_487_360; scores + context 2 * 2 * 80 * 80 * 768
    #   = 19_660_800; FFN 2 * 2 * 80 * 768 * 3072 = 754_974_720 -> 1_152_122_880; x 9 layers
    assert flops.bert_flops(80, 768, 3072, 9) == 9 * 1_152_122_880
    # depth CNN at 224: 112^2*9*1*16*2 + 56^2*9*16*32*2 + 28^2*9*32*64*2 + 64*512*2
    assert flops.depth_flops(PAPER.vision) == (
        112 * 112 * 9 * 16 * 2 + 56 * 56 * 9 * 16 * 32 * 2 + 28 * 28 * 9 * 32 * 64 * 2 + 64 * 512 * 2)
    f = flops.navigator_flops(PAPER, 64)
    assert f["resnet"] == 64 * 3_627_122_688 and f["language"] == 9 * 1_152_122_880
    assert f["forward"] == f["language"] + f["resnet"] + f["depth"] + f["fusion"]
    assert f["train"] == 3 * f["forward"]
    # the language K/V of the 4 LXRT cross-attentions, once per episode: 4 * 2 * 80 * 768 * 768 * 2
    assert flops.lxrt_language_kv_flops(80, 768, 4) == 754_974_720
    # one LXRT step without them, per layer: cross Q/O 2 * 2 * 2 * 768^2 = 4_718_592, scores +
    # context 2 * 2 * 2 * 80 * 768 = 491_520; self Q/K/V/O 4 * 2 * 768^2 * 2 = 9_437_184, scores +
    # context 2 * 2 * 2 * 2 * 768 = 12_288; FFN 2 * 2 * 2 * 768 * 3072 = 18_874_368
    assert flops.lxrt_step_flops(80, 768, 3072, 4) == 4 * (4_718_592 + 491_520 + 9_437_184 + 12_288
                                                           + 18_874_368)
    # ResNet is ~9/10 of a paper-preset episode (projecting the language K/V at every step
    # instead would add 64 * 755 M, 19% of the forward)
    assert 0.88 < f["resnet"] / f["forward"] < 0.92


def test_matches_xla_cost_analysis_small():
    p = jax.eval_shape(lambda: navigator.init(jax.random.key(0), SMALL))
    vc, lc = SMALL.vision, SMALL.language
    # depth CNN: within 3% (XLA adds norms / activations, skips conv taps on the padding)
    got = xla_flops(lambda q, x: depth_cnn.apply(q, x, vc), p["depth"], S((64, 64, 1), jnp.float32))
    assert abs(got / flops.depth_flops(vc) - 1) < 0.03, got
    # one BERT layer (XLA counts a scan body once, so compare a single layer): within 10%
    lc1 = dataclasses.replace(lc, num_layers=1)
    p1 = jax.eval_shape(lambda: bert.init(jax.random.key(0), lc1))
    got = xla_flops(lambda q, i, m: bert.apply(q, i, None, m, cfg=lc1), p1,
                    S((80,), jnp.int32), S((80,), jnp.bool_))
    want = flops.bert_flops(80, lc.hidden_size, lc.intermediate_size, 1)
    assert abs(got / want - 1) < 0.1, (got, want)
    # ResNet at 64x64: XLA skips the taps that fall on zero padding (most of them in the 2x2
    # last stage), so it counts less: between 75% and 100% of the analytic count
    got = xla_flops(lambda q, x: resnet.apply(q, x, vc), p["resnet"], S((64, 64, 3), jnp.float32))
    assert 0.75 < got / flops.resnet_flops(vc) <= 1.0, got


def test_jaxpr_flops_hand_counted():
    """jaxpr_flops on hand-counted programs: a matmul, a batched matmul, a grouped strided conv
    (padded taps counted), a scan (times its length) and a cond (its costliest branch)."""
    jaxpr_flops = flops.jaxpr_flops
    a, b = jnp.ones((3, 4)), jnp.ones((4, 5))
    assert jaxpr_flops(lambda x, y: x @ y, a, b) == 2 * 3 * 5 * 4
    assert jaxpr_flops(lambda x, y: jnp.einsum("bij,bjk->bik", x, y), jnp.ones((2, 3, 4)), jnp.ones((2, 4, 5))) == 2 * 2 * 3 * 5 * 4
    img, ker = jnp.ones((1, 8, 8, 4)), jnp.ones((3, 3, 2, 6))  # HWIO, 2 groups of 2 input features
    conv = lambda x, k: jax.lax.conv_general_dilated(  # noqa: E731
        x, k, (2, 2), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=2)
    assert jaxpr_flops(conv, img, ker) == 2 * (1 * 4 * 4 * 6) * 9 * 2
    scanned = lambda x, y: jax.lax.scan(lambda c, _: (c @ y, None), x, None, length=7)[0]  # noqa: E731
    assert jaxpr_flops(scanned, jnp.ones((4, 4)), jnp.ones((4, 4))) == 7 * 2 * 16 * 4
    cond = lambda p, x: jax.lax.cond(p, lambda x: x @ x @ x, lambda x: x @ x, x)  # noqa: E731
    assert jaxpr_flops(cond, True, jnp.ones((4, 4))) == 2 * (2 * 16 * 4)
    assert jaxpr_flops(jax.jit(lambda x, y: x @ y), a, b) == 120  # inside a pjit
