"""nn primitives against torch (CPU, float32) on random inputs, plus init / dropout checks.

Errors are norm-relative: ``max |ours - ref| / max |ref|`` (an elementwise rtol is
meaningless where the reference crosses zero).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch  # test extra: a missing reference fails, never skips

from vln_jax.model import nn

F = torch.nn.functional

TOL = 1e-5


def rel_err(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-30))


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(0)


def test_layer_norm_matches_torch(rng):
    x = rng.normal(1.0, 3.0, (3, 7, 48)).astype(np.float32)  # [B, L, D]
    scale = rng.normal(1.0, 0.3, 48).astype(np.float32)  # [D]
    bias = rng.normal(0.0, 0.3, 48).astype(np.float32)  # [D]
    ours = nn.layer_norm({"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)}, jnp.asarray(x))
    ref = F.layer_norm(
        torch.from_numpy(x), (48,), torch.from_numpy(scale), torch.from_numpy(bias), eps=1e-12
    )
    err = rel_err(ours, ref.numpy())
    assert err <= TOL, f"layer_norm vs torch: rel err {err:.2e} > {TOL}"


def test_gelu_is_exact_erf_as_torch(rng):
    x = np.concatenate([np.linspace(-8, 8, 1001), rng.normal(0, 3, 1000)]).astype(np.float32)
    ours = nn.gelu(jnp.asarray(x))
    ref = F.gelu(torch.from_numpy(x), approximate="none").numpy()
    err = rel_err(ours, ref)
    assert err <= TOL, f"gelu vs torch (exact erf): rel err {err:.2e} > {TOL}"
    tanh = F.gelu(torch.from_numpy(x), approximate="tanh").numpy()
    # the tanh approximation is off by ~5e-4 absolute near x = -2; exact erf is not
    assert np.abs(np.asarray(ours) - tanh).max() > 1e-4, "gelu looks like the tanh approximation"
    assert np.abs(np.asarray(ours) - ref).max() < 5e-6


def test_dense_matches_torch_linear(rng):
    x = rng.normal(size=(4, 5, 24)).astype(np.float32)  # [B, L, in]
    w = rng.normal(size=(40, 24)).astype(np.float32)  # [out, in] torch layout
    b = rng.normal(size=40).astype(np.float32)  # [out]
    ours = nn.dense({"kernel": jnp.asarray(w.T), "bias": jnp.asarray(b)}, jnp.asarray(x))
    ref = F.linear(torch.from_numpy(x), torch.from_numpy(w), torch.from_numpy(b)).numpy()
    assert rel_err(ours, ref) <= TOL


def _mha_params_from_torch(mha, d_q, d_kv, nh):
    """torch.nn.MultiheadAttention weights -> our per-head layout."""
    dh = d_q // nh
    sd = {k: v.detach().numpy() for k, v in mha.state_dict().items()}
    if "in_proj_weight" in sd:
        wq, wk, wv = np.split(sd["in_proj_weight"], 3)  # [E, E] each, [out, in]
    else:
        wq, wk, wv = sd["q_proj_weight"], sd["k_proj_weight"], sd["v_proj_weight"]
    bq, bk, bv = np.split(sd["in_proj_bias"], 3)  # [E] each

    def proj(w, b, d_in):
        return {"kernel": jnp.asarray(w.T.reshape(d_in, nh, dh)), "bias": jnp.asarray(b)}

    return {
        "query": proj(wq, bq, d_q),
        "key": proj(wk, bk, d_kv),
        "value": proj(wv, bv, d_kv),
        "output": {
            "kernel": jnp.asarray(sd["out_proj.weight"].T.reshape(nh, dh, d_q)),
            "bias": jnp.asarray(sd["out_proj.bias"]),
        },
    }


@pytest.mark.parametrize("cross", [False, True], ids=["self", "cross"])
def test_attention_matches_torch_mha(rng, cross):
    torch.manual_seed(0)
    b, lq, lk, d, nh = 3, 6, 9 if cross else 6, 32, 4
    d_kv = 20 if cross else d
    mha = torch.nn.MultiheadAttention(d, nh, batch_first=True, kdim=d_kv, vdim=d_kv)
    with torch.no_grad():  # non-trivial biases (torch initialises them to zero)
        for p in mha.parameters():
            p.add_(0.2 * torch.randn_like(p))
    params = _mha_params_from_torch(mha, d, d_kv, nh)
    xq = rng.normal(size=(b, lq, d)).astype(np.float32)  # [B, Lq, D]
    xkv = xq if not cross else rng.normal(size=(b, lk, d_kv)).astype(np.float32)  # [B, Lk, Dkv]
    lengths = np.array([lk, lk - 2, 3])
    mask = np.arange(lk)[None, :] < lengths[:, None]  # [B, Lk] True = attend

    out, w = nn.attention(
        params, jnp.asarray(xq), jnp.asarray(xkv), jnp.asarray(mask), return_attention=True
    )
    with torch.no_grad():
        ref_out, ref_w = mha(
            torch.from_numpy(xq),
            torch.from_numpy(xkv),
            torch.from_numpy(xkv),
            key_padding_mask=torch.from_numpy(~mask),  # torch: True = ignore
            need_weights=True,
            average_attn_weights=False,
        )
    assert out.shape == (b, lq, d) and w.shape == (b, nh, lq, lk)
    e_out, e_w = rel_err(out, ref_out.numpy()), rel_err(w, ref_w.numpy())
    assert e_out <= TOL, f"attention output vs torch MHA: rel err {e_out:.2e} > {TOL}"
    assert e_w <= TOL, f"attention weights vs torch MHA: rel err {e_w:.2e} > {TOL}"
    assert float(jnp.abs(w * ~mask[:, None, None, :]).max()) == 0.0, "masked keys got weight"


def test_attention_fully_masked_row_is_finite():
    params = nn.attention_init(jax.random.key(0), 16, 2)
    x = jax.random.normal(jax.random.key(1), (5, 16))  # [L, D]
    out, w = nn.attention(params, x, x, jnp.zeros((5,), bool), return_attention=True)
    assert bool(jnp.isfinite(out).all())
    np.testing.assert_allclose(np.asarray(w), 1.0 / 5, rtol=1e-6)  # uniform, as HF BERT


def test_dropout():
    x = jnp.ones((200, 100))  # [N, D]
    assert nn.dropout(None, x, 0.5, deterministic=True) is x
    y = nn.dropout(jax.random.key(0), x, 0.25, deterministic=False)
    zero_frac = float((y == 0).mean())
    assert abs(zero_frac - 0.25) < 0.02, zero_frac
    np.testing.assert_allclose(np.asarray(y[y != 0]), 1 / 0.75, rtol=1e-6)
    with pytest.raises(ValueError, match="key is required"):
        nn.dropout(None, x, 0.1, deterministic=False)


def test_initialisers_follow_bert():
    p = nn.dense_init(jax.random.key(0), 256, 512)
    k = np.asarray(p["kernel"])
    assert k.shape == (256, 512) and np.abs(k).max() <= 0.04 + 1e-7  # truncated at 2 std
    # a normal truncated at +-2 sigma has std 0.8796 sigma
    assert abs(k.std() - 0.02 * 0.8796) < 5e-4, k.std()
    assert float(jnp.abs(p["bias"]).max()) == 0.0
    ln = nn.layer_norm_init(8)
    assert (np.asarray(ln["scale"]) == 1).all() and (np.asarray(ln["bias"]) == 0).all()
    att = nn.attention_init(jax.random.key(1), 64, 4)
    assert att["query"]["kernel"].shape == (64, 4, 16) and att["query"]["bias"].shape == (64,)
    assert att["output"]["kernel"].shape == (4, 16, 64)


def test_embed_out_of_range_is_nan_not_clamped():
    table = {"table": jnp.arange(12.0).reshape(4, 3)}  # [N=4, D=3]
    e = nn.embed(table, jnp.array([0, 3, 4]))  # [3, D]
    np.testing.assert_array_equal(np.asarray(e[:2]), [[0, 1, 2], [9, 10, 11]])
    assert bool(jnp.isnan(e[2]).all())


def test_decay_mask_by_name():
    params = {
        "a": nn.dense_init(jax.random.key(0), 3, 4),
        "n": nn.layer_norm_init(4),
        "e": nn.embedding_init(jax.random.key(1), 5, 4),
    }
    stacked = jax.vmap(lambda k: nn.dense_init(k, 3, 4))(jax.random.split(jax.random.key(2), 2))
    params["stack"] = stacked  # bias [2, 4] has ndim 2 but must not decay
    m = nn.decay_mask(params)
    assert m == {
        "a": {"kernel": True, "bias": False},
        "n": {"scale": False, "bias": False},
        "e": {"table": True},
        "stack": {"kernel": True, "bias": False},
    }
