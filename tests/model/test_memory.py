"""MGDM-style memory: entropy-guided pooling and retrieval against hand-computed examples,
jit / vmap consistency, and the navigator's memory variants (stepwise == teacher-forced apply,
default params unchanged, the closed-loop agent)."""

import dataclasses
import functools
import math
from types import SimpleNamespace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import ConfigError
from vln_jax.eval import closed_loop as cl
from vln_jax.model import memory
from vln_jax.model import navigator as nav

L2, L3, L4, L6, L12 = (math.log(x) for x in (2, 3, 4, 6, 12))

# N = 4 tokens m_k = [k, k^2] and confidences (A = 2) of their steps
M4 = np.array([[0, 0], [1, 1], [2, 4], [3, 9]], np.float32)
C4 = np.array([[1, 0], [1, 0], [0, 1], [0.5, 0.5]], np.float32)
# Candidates (pooled confidences, then / 3 = their sum, then -sum p log p):
#  i=0: [(c0+c1)/2, c2, c3] = [1,0],[0,1],[.5,.5] -> 1/3,1/3,1/6,1/6  -> log3 + log2/3   = 1.3297
#  i=1: [(c0+c1)/2, (c1+c2)/2, c3] = [1,0],[.5,.5],[.5,.5] -> 1/3, 4 x 1/6
#                                                        -> log3/3 + 4/6 log6 = log3 + 2/3 log2 = 1.5607
#  i=2: [c0, (c1+c2)/2, (c2+c3)/2] = [1,0],[.5,.5],[.25,.75] -> 1/3, 1/6, 1/6, 1/12, 1/4
#                                       -> log3/3 + log6/3 + log12/12 + log4/4 = 1.5171
#  i=3: [c0, c1, (c2+c3)/2] = [1,0],[1,0],[.25,.75] -> 1/3, 1/3, 1/12, 1/4
#                                       -> 2/3 log3 + log12/12 + log4/4 = 1.2861   <- minimum
E4 = [L3 + L2 / 3, L3 + 2 * L2 / 3, L3 / 3 + L6 / 3 + L12 / 12 + L4 / 4, 2 * L3 / 3 + L12 / 12 + L4 / 4]


def test_pool_matrices_are_the_documented_merges():
    w = memory.pool_matrices(4)
    assert w.shape == (4, 3, 4)
    h = 0.5
    want = [
        [[h, h, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],  # i=0: [(m0+m1)/2, m2, m3]
        [[h, h, 0, 0], [0, h, h, 0], [0, 0, 0, 1]],  # i=1: [(m0+m1)/2, (m1+m2)/2, m3]
        [[1, 0, 0, 0], [0, h, h, 0], [0, 0, h, h]],  # i=2: [m0, (m1+m2)/2, (m2+m3)/2]
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, h, h]],  # i=3: [m0, m1, (m2+m3)/2]
    ]
    np.testing.assert_array_equal(w, np.array(want, np.float32))
    np.testing.assert_allclose(w.sum(-1), 1.0)  # every pooled row is an average


def test_entropy_choice_hand_computed_end_merge():
    np.testing.assert_allclose(np.asarray(memory.candidate_entropy(jnp.asarray(C4))), E4, rtol=1e-5)
    np.testing.assert_allclose(E4, [1.3297, 1.5607, 1.5171, 1.2861], atol=1e-4)
    tokens, conf, choice = memory.entropy_pool(jnp.asarray(M4), jnp.asarray(C4))
    assert int(choice) == 3
    np.testing.assert_allclose(np.asarray(tokens), [[0, 0], [1, 1], [2.5, 6.5]])
    np.testing.assert_allclose(np.asarray(conf), [[1, 0], [1, 0], [0.25, 0.75]])


def test_entropy_choice_hand_computed_interior_merge():
    # N = 5: c = [0,1],[1,0],[1,0],[1,0],[0,1]. Candidate 2 merges three equal rows:
    #   [c0, (c1+c2)/2, (c2+c3)/2, c4] = [0,1],[1,0],[1,0],[0,1] -> 4 x 1/4 -> log 4 = 1.3863.
    # Every other candidate averages a [0,1] with a [1,0] into one [.5,.5] row, e.g.
    #   i=0: [.5,.5],[1,0],[1,0],[0,1] -> 1/8,1/8,1/4,1/4,1/4 -> 2 (1/8) log 8 + 3 (1/4) log 4
    #                                                          = 9/4 log 2 = 1.5596 (i = 1, 3, 4 too)
    c = jnp.array([[0, 1], [1, 0], [1, 0], [1, 0], [0, 1]], jnp.float32)
    m = jnp.array([[k, k * k] for k in range(5)], jnp.float32)
    np.testing.assert_allclose(np.asarray(memory.candidate_entropy(c)),
                               [2.25 * L2, 2.25 * L2, L4, 2.25 * L2, 2.25 * L2], rtol=1e-5)
    tokens, conf, choice = memory.entropy_pool(m, c)
    assert int(choice) == 2
    np.testing.assert_allclose(np.asarray(tokens), [[0, 0], [1.5, 2.5], [2.5, 6.5], [4, 16]])
    np.testing.assert_allclose(np.asarray(conf), [[0, 1], [1, 0], [1, 0], [0, 1]])


def test_ties_keep_the_lowest_index():
    c = jnp.full((4, 3), 1 / 3, jnp.float32)  # all candidates equal
    assert int(memory.entropy_pool(jnp.zeros((4, 2)), c)[2]) == 0


def _push_all(mem, tokens, probs):
    def body(m, x):
        m = memory.short_push(m, *x)
        return m, (m.count, memory.short_mask(m))

    return jax.lax.scan(body, mem, (tokens, probs))


def test_short_push_fills_then_forgets_by_entropy_pooling():
    mem = memory.short_init(4, 2, 2)
    assert int(mem.count) == 0 and not bool(memory.short_mask(mem).any())
    for k in range(4):
        mem = memory.short_push(mem, jnp.asarray(M4[k]), jnp.asarray(C4[k]))
        assert int(mem.count) == k + 1
        np.testing.assert_array_equal(np.asarray(memory.short_mask(mem)), np.arange(4) <= k)
    np.testing.assert_array_equal(np.asarray(mem.tokens), M4)
    # full: pool by candidate 3 (see E4), then the new token goes in the last row
    mem = memory.short_push(mem, jnp.array([7.0, 7.0]), jnp.array([0.9, 0.1]))
    assert int(mem.count) == 4
    np.testing.assert_allclose(np.asarray(mem.tokens), [[0, 0], [1, 1], [2.5, 6.5], [7, 7]])
    np.testing.assert_allclose(np.asarray(mem.conf), [[1, 0], [1, 0], [0.25, 0.75], [0.9, 0.1]])


def test_short_push_jit_and_vmap_consistent():
    rng = np.random.default_rng(0)
    toks = jnp.asarray(rng.normal(size=(3, 9, 5)), jnp.float32)  # [B, T, H], T > N: pools 5 times
    probs = jax.nn.softmax(jnp.asarray(rng.normal(size=(3, 9, 3)) * 3, jnp.float32))  # [B, T, A]
    mem0 = memory.short_init(4, 5, 3)
    eager = [_push_all(mem0, toks[b], probs[b]) for b in range(3)]
    jitted = jax.jit(_push_all)(mem0, toks[0], probs[0])
    batched = jax.jit(jax.vmap(_push_all, in_axes=(None, 0, 0)))(mem0, toks, probs)
    for a, b in zip(jax.tree.leaves(eager[0]), jax.tree.leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    for i in range(3):
        for a, b in zip(jax.tree.leaves(eager[i]), jax.tree.leaves(batched)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=1e-6, atol=1e-6)
    assert int(batched[0].count[0]) == 4


# hand-built bank (H = 3); query q = [1, 0.2, 0], |q| = 1.0198:
#   0: [0, 0, 2]  a=2  cos 0
#   1: [3, 0, 0]  a=0  cos 1 / 1.0198            = 0.9806
#   2: [1, 1, 0]  a=0  cos 1.2 / (1.0198 * 1.4142) = 0.8321
#   3: [0, 1, 0]  a=2  cos 0.2 / 1.0198           = 0.1961
#   4: [-1, 0, 0] a=1  cos -0.9806
#   5: [1, 0.2, 0] a=1 cos 1, but marked invalid (a padded step): never retrieved
FEATS = np.array([[0, 0, 2], [3, 0, 0], [1, 1, 0], [0, 1, 0], [-1, 0, 0], [1, 0.2, 0]], np.float32)
ACTS = np.array([2, 0, 0, 2, 1, 1])
VALID = np.array([1, 1, 1, 1, 1, 0], bool)
Q = jnp.array([1.0, 0.2, 0.0])


def test_retrieval_picks_the_cosine_nearest_valid_entries():
    bank = memory.build_bank(FEATS, ACTS, VALID, capacity=8)
    assert bank.features.shape == (8, 3) and int(bank.valid.sum()) == 5  # 5 kept + 3 padding
    idx, sim, ok = memory.retrieve(bank, Q, 3)
    np.testing.assert_array_equal(np.asarray(idx), [1, 2, 3])  # rows after dropping the invalid one
    np.testing.assert_allclose(np.asarray(sim), [0.9806, 0.8321, 0.1961], atol=1e-4)
    assert bool(ok.all())
    idx, _, ok = memory.retrieve(bank, Q, 7)  # more than the valid entries: padding ranks last
    np.testing.assert_array_equal(np.asarray(idx[:5]), [1, 2, 3, 0, 4])
    np.testing.assert_array_equal(np.asarray(ok), [1, 1, 1, 1, 1, 0, 0])
    # jit and vmap over queries agree
    qs = jnp.stack([Q, jnp.array([0.0, 0.0, 1.0])])
    vi = jax.jit(jax.vmap(lambda q: memory.retrieve(bank, q, 2)[0]))(qs)
    np.testing.assert_array_equal(np.asarray(vi), [[1, 2], [0, 1]])


def test_build_bank_subsamples_evenly_and_checks_labels():
    f = np.eye(10, dtype=np.float32)
    bank = memory.build_bank(f, np.arange(10) % 3, capacity=4)
    # round(linspace(0, 9, 4)) = [0, 3, 6, 9]
    np.testing.assert_array_equal(np.argmax(np.asarray(bank.features), -1), [0, 3, 6, 9])
    np.testing.assert_array_equal(np.asarray(bank.actions), [0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 3\)"):
        memory.build_bank(f, np.arange(10), num_actions=3)
    with pytest.raises(ValueError, match="same leading shape"):
        memory.build_bank(f, np.arange(9))


def test_blend_changes_the_argmax_when_the_weight_is_large():
    bank = memory.build_bank(FEATS, ACTS, VALID)
    prior = memory.action_prior(bank, Q, 2, 3)  # entries 1 and 2, both action 0
    np.testing.assert_allclose(np.asarray(prior), [1, 0, 0])
    logits = jnp.array([0.0, 2.0, 0.0])
    # w = 0.1: [0.1 log 1.001, 2 + 0.1 log 1e-3, 0.1 log 1e-3] = [0.0001, 1.309, -0.691] -> 1
    # w = 5:   [5 log 1.001,   2 + 5 log 1e-3,   5 log 1e-3]   = [0.005, -32.54, -34.54] -> 0
    np.testing.assert_allclose(np.asarray(memory.blend_logits(logits, prior, 5.0, 1e-3)),
                               [0.005, -32.5388, -34.5388], atol=1e-3)
    assert int(jnp.argmax(memory.blend_logits(logits, prior, 0.1, 1e-3))) == 1
    assert int(jnp.argmax(memory.blend_logits(logits, prior, 5.0, 1e-3))) == 0
    np.testing.assert_array_equal(np.asarray(memory.blend_logits(logits, prior, 0.0, 1e-3)), logits)
    # a bank with nothing valid: zero prior, a constant shift, the same softmax
    empty = memory.Bank(bank.features, bank.actions, jnp.zeros_like(bank.valid))
    p0 = memory.action_prior(empty, Q, 2, 3)
    np.testing.assert_array_equal(np.asarray(p0), [0, 0, 0])
    np.testing.assert_allclose(np.asarray(jax.nn.softmax(memory.blend_logits(logits, p0, 5.0, 1e-3))),
                               np.asarray(jax.nn.softmax(logits)), rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# Navigator integration (small preset, tiny memories so pooling and graph growth happen)
# ----------------------------------------------------------------------------------------------

BASE = nav.preset("small")
MCFG = memory.MemoryConfig(short_size=3, long_topk=2, long_weight=2.0, topo_capacity=4,
                           topo_threshold=0.999)
T = 5


def cfg_for(kind):
    return dataclasses.replace(BASE, memory=kind, memory_cfg=MCFG)


@functools.cache
def japply(cfg, return_attention=False):
    return jax.jit(functools.partial(nav.apply, cfg=cfg, return_attention=return_attention))


def episode(seed, t=T):
    rng = np.random.default_rng(seed)
    vc = BASE.vision
    ids = np.zeros(BASE.language.max_len, np.int32)
    ids[:6] = [2, 11, 12, 13, 14, 3]
    rgb = rng.normal(size=(t, vc.image_height, vc.image_width, 3)).astype(np.float32)
    depth = rng.normal(size=(t, vc.depth_height, vc.depth_width, 1)).astype(np.float32)
    return jnp.asarray(ids), jnp.asarray(ids > 0), jnp.asarray(rgb), jnp.asarray(depth)


@pytest.fixture(scope="module")
def both_params():
    """(plain small-preset params, combined-memory params) from the same key, initialised eagerly:
    op by op, the programs of every file's eager small-preset init in the compilation cache (a
    jitted init of both was a ~12 s compile of this file's own)."""
    return nav.init(jax.random.key(0), BASE), nav.init(jax.random.key(0), cfg_for("combined"))


@pytest.fixture(scope="module")
def params(both_params):
    return both_params[1]


@pytest.fixture(scope="module")
def bank(params):
    eps = [episode(s, t=3) for s in (10, 11)]
    rgb = np.stack([e[2] for e in eps])
    depth = np.stack([e[3] for e in eps])
    acts = np.array([[0, 1, 2], [2, 2, 0]])
    valid = np.array([[1, 1, 1], [1, 1, 0]], bool)
    return nav.bank_from_episodes(params, rgb, depth, acts, valid, cfg_for("short_long"), capacity=8)


@functools.cache
def jrecur(cfg):
    return jax.jit(functools.partial(nav.recur, cfg=cfg))


@pytest.fixture(scope="module")
def tokens(params):
    """(mask, lang [L, H], vis [T, H]) of two episodes, for the tests of the recurrence alone."""
    out = []
    for seed in (0, 2):
        ids, mask, rgb, depth = episode(seed)
        lang = jax.jit(nav.encode_language, static_argnums=3)(params, ids, mask, BASE)
        vis = jax.jit(nav.visual_tokens, static_argnums=3)(params, rgb, depth, BASE)
        out.append((mask, lang, vis))
    return out


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match=r"navigator\.memory='lstm': must be one of \['none', "
                                          r"'short_long', 'topological', 'combined'\]"):
        dataclasses.replace(BASE, memory="lstm")
    with pytest.raises(ConfigError, match=r"navigator\.memory_cfg\.short_size=1"):
        memory.MemoryConfig(short_size=1)
    with pytest.raises(ConfigError, match=r"navigator\.memory_cfg\.topo_threshold"):
        memory.MemoryConfig(topo_threshold=1.5)
    with pytest.raises(ConfigError, match=r"navigator\.memory_cfg="):
        dataclasses.replace(BASE, memory_cfg={"short_size": 3})


def test_default_param_tree_unchanged_and_shared(both_params):
    plain, params = both_params
    p0 = jax.eval_shape(lambda: nav.init(jax.random.PRNGKey(0), BASE))
    assert sorted(p0) == ["bert", "depth", "head", "lxrt", "pooler", "resnet", "vis_norm", "vis_proj"]
    assert BASE.memory == "none"
    short = jax.eval_shape(lambda: nav.init(jax.random.PRNGKey(0), cfg_for("short_long")))
    assert jax.tree.structure(short) == jax.tree.structure(p0), "short_long adds no params"
    assert sorted(params) == sorted([*p0, "topo"])
    assert jax.tree.structure(plain) == jax.tree.structure(p0)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves({k: params[k] for k in p0})):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # same key -> same shared params


def test_empty_memory_first_step_equals_plain_model(params, tokens):
    mask, lang, vis = tokens[0]
    plain = jrecur(BASE)(params, lang, mask, vis).logits
    short = jrecur(cfg_for("short_long"))(params, lang, mask, vis).logits
    np.testing.assert_allclose(np.asarray(short[0]), np.asarray(plain[0]), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(short[1:]), np.asarray(plain[1:]), atol=1e-4), \
        "the memory tokens change later steps"


@pytest.mark.parametrize("kind", ["none", "short_long", "topological", "combined"])
def test_stepwise_equals_teacher_forced_apply(params, bank, kind):
    cfg = cfg_for(kind)
    b = bank if cfg.uses_short else None
    ids, mask, rgb, depth = episode(1)
    out = japply(cfg, True)(params, ids, mask, rgb, depth, bank=b)
    lang = jax.jit(nav.encode_language, static_argnums=3)(params, ids, mask, cfg)
    vis = jax.jit(nav.visual_tokens, static_argnums=3)(params, rgb, depth, cfg)
    step = jax.jit(functools.partial(nav.memory_step, cfg=cfg))
    carry = nav.init_carry(lang, cfg)
    for t in range(T):
        carry, logits, (w_lang, w_vis) = step(params, carry, vis[t], lang, mask, bank=b)
        np.testing.assert_allclose(np.asarray(logits), np.asarray(out.logits[t]), rtol=1e-4, atol=1e-5,
                                   err_msg=f"{kind}: logits at t={t}")
        np.testing.assert_allclose(np.asarray(w_vis), np.asarray(out.visual_attention[t]), rtol=1e-4,
                                   atol=1e-6, err_msg=f"{kind}: visual attention at t={t}")
    n_vis = 2 + MCFG.short_size if cfg.uses_short else 2
    assert out.visual_attention.shape == (T, cfg.lxrt_layers, cfg.language.num_heads, n_vis)
    if cfg.uses_short:
        assert int(carry.short.count) == MCFG.short_size  # T = 5 > 3: pooled twice
    if cfg.uses_topo:
        assert 1 <= int(carry.topo.count) <= MCFG.topo_capacity
    if kind == "none":
        plain = japply(BASE, True)(params, ids, mask, rgb, depth)
        for a, b in zip(out, plain):  # the same function: equal up to compilation
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_combined_variant_is_differentiable(params, tokens):
    """Teacher-forced training through the memories (the recurrence on fixed tokens): finite
    gradients, reaching the graph read's params (the pooling choice and node insertion are
    discrete, the tokens are not)."""
    cfg = cfg_for("combined")
    mask, lang, vis = tokens[1]

    def loss(p):
        logits = nav.recur(p, lang, mask, vis, cfg).logits
        return -jax.nn.log_softmax(logits)[:, 1].mean()

    value, grads = jax.jit(jax.value_and_grad(loss))(params)
    grads = jax.device_get(grads)  # checked on the host (eager ops per leaf shape: ~4 s of compiles)
    assert np.isfinite(float(value))
    assert all(bool(np.isfinite(g).all()) for g in jax.tree.leaves(grads))
    assert float(np.abs(grads["topo"]["attn"]["value"]["kernel"]).max()) > 0
    assert float(np.abs(grads["lxrt"]["self"]["key"]["kernel"]).max()) > 0


def test_bank_blend_and_bad_bank(params, bank, tokens):
    mask, lang, vis = tokens[1]
    cfg = cfg_for("short_long")
    no_bank = jrecur(cfg)(params, lang, mask, vis).logits
    strong = dataclasses.replace(cfg, memory_cfg=dataclasses.replace(MCFG, long_weight=50.0))
    with_bank = jrecur(strong)(params, lang, mask, vis, bank=bank).logits
    idx, _, _ = jax.vmap(lambda v: memory.retrieve(bank, v, 2))(vis)
    votes = np.asarray(bank.actions)[np.asarray(idx)]  # [T, 2]
    assert (votes[:, 0] == votes[:, 1]).any(), votes
    for t in range(T):
        if votes[t, 0] == votes[t, 1]:  # both neighbours agree: w = 50 makes their action win
            assert int(jnp.argmax(with_bank[t])) == votes[t, 0]
    assert not np.allclose(np.asarray(no_bank), np.asarray(with_bank))
    with pytest.raises(ValueError, match="needs navigator.memory in"):
        nav.recur(params, lang, mask, vis, cfg_for("topological"), bank=bank)


class _Frame(NamedTuple):
    rgb: jax.Array  # [h, w, 3] uint8
    depth: jax.Array  # [h, w] metres


class _State(NamedTuple):  # the part of nav.NavState the navigator agents read
    frame: _Frame


def test_memory_navigator_agent_matches_apply(params, bank):
    """The closed-loop agent's carried memory reproduces the teacher-forced logits on the same
    frames (a stand-in nav state holding just the frame)."""
    cfg = cfg_for("combined")
    rng = np.random.default_rng(3)
    frames = [_Frame(rgb=jnp.asarray(rng.integers(0, 256, (24, 24, 3)), jnp.uint8),
                              depth=jnp.asarray(rng.uniform(0.3, 6.0, (24, 24)), jnp.float32))
              for _ in range(T)]
    agent = cl.memory_navigator_agent(cfg, long_horizon=False, bank=bank)
    ids, mask = episode(4)[:2]
    ep = SimpleNamespace(ids=ids, lang_mask=mask)
    carry = agent.init(params, ep)
    act = jax.jit(agent.act)
    got = []
    for f in frames:
        carry, probs, (w_lang, w_vis) = act(params, carry, _State(f), jax.random.key(0))
        got.append(np.asarray(probs)[list(cl.NAVIGATOR_TO_ENV[:3])])
        assert w_vis.shape == agent.attention_shape[1] and w_lang.shape == agent.attention_shape[0]
    rgb, depth = zip(*(cl.navigator_frame_inputs(f, cfg) for f in frames))
    out = japply(cfg, True)(params, ids, mask, jnp.concatenate(rgb), jnp.concatenate(depth), bank=bank)
    np.testing.assert_allclose(np.stack(got), np.asarray(jax.nn.softmax(out.logits)), rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="num_actions=3"):
        cl.memory_navigator_agent(cfg, long_horizon=True)
