"""BERT encoder: parity with ``transformers.BertModel`` (random small config and the real
MiniLM-L6), importer errors, jit/vmap consistency, dropout, config validation.

Errors are norm-relative: ``max |ours - ref| / max |ref|`` over all positions (padded query
positions included: they still attend to the real keys, in both implementations).
"""

import inspect
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch  # test extra: a missing reference fails, never skips
import transformers  # test extra: a missing reference fails, never skips

from vln_jax.config import ConfigError
from vln_jax.model import bert, hf_import, nn
from vln_jax.model.config import LanguageConfig, preset
from vln_jax.model.tokenizer import Tokenizer

TOL = 1e-4
SMALL_HF = dict(
    vocab_size=99,
    hidden_size=64,
    num_attention_heads=4,
    num_hidden_layers=2,
    intermediate_size=128,
    max_position_embeddings=40,
    type_vocab_size=2,
    hidden_act="gelu",
    layer_norm_eps=1e-12,
)
SENTENCE = (
    "Walk out of the bedroom and turn left at the sofa, then go down the hallway and stop "
    "in front of the fridge in the kitchen."
)


def rel_err(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-30))


def hf_tokenizer(vocab_path):
    cls = transformers.BertTokenizerFast
    # transformers 5 takes `vocab=` and silently ignores the old `vocab_file=` keyword
    kw = "vocab" if "vocab" in inspect.signature(cls.__init__).parameters else "vocab_file"
    return cls(**{kw: str(vocab_path)}, do_lower_case=True)


def torch_forward(model, ids, types, mask, attentions=False):
    with torch.no_grad():
        out = model(
            input_ids=torch.as_tensor(np.asarray(ids), dtype=torch.long),
            token_type_ids=torch.as_tensor(np.asarray(types), dtype=torch.long),
            attention_mask=torch.as_tensor(np.asarray(mask), dtype=torch.long),
            output_attentions=attentions,
        )
    hidden = out.last_hidden_state.numpy()  # [B, L, H]
    if attentions:
        return hidden, np.stack([a.numpy() for a in out.attentions], axis=1)  # [B, N, nh, L, L]
    return hidden


# ---------------------------------------------------------------------------------------------
# Fixtures (module scope: build torch models once)
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_hf(tmp_path_factory):
    """A random small BertModel (non-trivial biases and LayerNorms) saved as safetensors."""
    torch.manual_seed(0)
    config = transformers.BertConfig(**SMALL_HF)
    config._attn_implementation = "eager"  # output_attentions needs eager
    model = transformers.BertModel(config).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "LayerNorm.weight" in name:
                p.copy_(1.0 + 0.2 * torch.randn_like(p))
            elif "embeddings" in name:
                p.copy_(0.5 * torch.randn_like(p))
            else:
                p.copy_(0.12 * torch.randn_like(p))
    folder = tmp_path_factory.mktemp("small_bert")
    model.save_pretrained(str(folder), safe_serialization=True)
    assert (folder / "model.safetensors").is_file()
    return model, folder


@pytest.fixture(scope="module")
def small_batch():
    rng = np.random.default_rng(1)
    b, length = 3, 24
    ids = rng.integers(5, SMALL_HF["vocab_size"], (b, length)).astype(np.int32)  # [B, L]
    types = rng.integers(0, 2, (b, length)).astype(np.int32)  # [B, L]
    lengths = np.array([24, 17, 5])
    mask = np.arange(length)[None] < lengths[:, None]  # [B, L]
    ids[~mask] = 0
    return ids, types, mask


@pytest.fixture(scope="module")
def minilm():
    folder = hf_import.minilm_dir()
    model = transformers.BertModel.from_pretrained(str(folder), attn_implementation="eager").eval()
    params, cfg, tok = hf_import.load_minilm()
    return model, folder, params, cfg, tok


# ---------------------------------------------------------------------------------------------
# Parity
# ---------------------------------------------------------------------------------------------


def test_small_random_bert_matches_transformers(small_hf, small_batch):
    model, folder = small_hf
    params, cfg = hf_import.load_bert(folder)
    assert cfg.hidden_size == 64 and cfg.num_heads == 4 and cfg.num_layers == 2
    assert cfg.max_len == 40  # clipped to the checkpoint's max positions
    ids, types, mask = small_batch
    fn = jax.jit(lambda p, i, t, m: bert.apply_batch(p, i, t, m, cfg=cfg, return_attention=True))
    hidden, att = fn(params, ids, types, mask)  # [B, L, H], [B, N, nh, L, L]
    ref_h, ref_att = torch_forward(model, ids, types, mask, attentions=True)
    e_h, e_a = rel_err(hidden, ref_h), rel_err(att, ref_att)
    print(f"small random BERT: hidden rel err {e_h:.2e}, attention rel err {e_a:.2e}")
    assert e_h <= TOL, f"last hidden state vs transformers.BertModel: rel err {e_h:.2e} > {TOL}"
    assert e_a <= TOL, f"attention weights vs transformers.BertModel: rel err {e_a:.2e} > {TOL}"
    assert float(jnp.abs(att * ~mask[:, None, None, None, :]).max()) == 0.0


def test_minilm_matches_transformers(minilm):
    model, folder, params, cfg, tok = minilm
    assert (cfg.hidden_size, cfg.num_heads, cfg.num_layers, cfg.intermediate_size) == (
        384,
        12,
        6,
        1536,
    )
    enc = tok.encode(SENTENCE, max_len=cfg.max_len)
    ref_ids = hf_tokenizer(folder / "vocab.txt")(
        SENTENCE, padding="max_length", max_length=80, truncation=True
    )["input_ids"]
    np.testing.assert_array_equal(enc.ids, ref_ids, err_msg="token ids vs BertTokenizerFast")
    assert 20 < enc.mask.sum() < 80 and tok.unk_id not in enc.ids

    types = np.zeros_like(enc.ids)  # [L]
    hidden = jax.jit(lambda p, i, t, m: bert.apply(p, i, t, m, cfg=cfg))(
        params, enc.ids, types, enc.mask
    )  # [L, H]
    ref = torch_forward(model, enc.ids[None], types[None], enc.mask[None])[0]  # [L, H]
    err = rel_err(hidden, ref)
    print(f"MiniLM-L6: hidden rel err {err:.2e} (max |ref| {np.abs(ref).max():.2f})")
    assert err <= TOL, f"MiniLM-L6 last hidden state vs transformers: rel err {err:.2e} > {TOL}"


def test_minilm_truncated_ids_match_transformers(minilm):
    _, folder, _, _, tok = minilm
    long = " ".join([SENTENCE] * 4)
    enc = tok.encode(long)
    ref = hf_tokenizer(folder / "vocab.txt")(long, max_length=80, truncation=True)["input_ids"]
    assert enc.truncated and len(ref) == 80
    np.testing.assert_array_equal(enc.ids, ref)


# ---------------------------------------------------------------------------------------------
# Importer: prefixes, pytorch_model.bin, errors
# ---------------------------------------------------------------------------------------------


def _assert_same_params(a, b):
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=str(path))


def test_prefixed_keys_and_pytorch_bin(small_hf, tmp_path):
    from safetensors.numpy import save_file

    _, folder = small_hf
    ref, cfg = hf_import.load_bert(folder)
    state = hf_import.read_state_dict(folder)

    # BertFor*-style: "bert." prefix plus heads that are not part of the encoder
    pref = {f"bert.{k}": v for k, v in state.items()}
    pref["cls.predictions.bias"] = np.zeros(99, np.float32)
    d1 = tmp_path / "prefixed"
    d1.mkdir()
    shutil.copy(folder / "config.json", d1 / "config.json")
    save_file(pref, str(d1 / "model.safetensors"))
    got, _ = hf_import.load_bert(d1)
    _assert_same_params(got, ref)
    _, unused = hf_import.convert_state_dict(pref, cfg)
    assert "cls.predictions.bias" in unused and "bert.pooler.dense.weight" in unused
    pooler = hf_import.convert_pooler(pref)
    assert pooler["kernel"].shape == (64, 64)

    # pytorch_model.bin only (read with torch.load(weights_only=True))
    d2 = tmp_path / "bin"
    d2.mkdir()
    shutil.copy(folder / "config.json", d2 / "config.json")
    torch.save(
        {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()},
        d2 / "pytorch_model.bin",
    )
    got, _ = hf_import.load_bert(d2)
    _assert_same_params(got, ref)

    # the first layers of a deeper checkpoint
    one, cfg1 = hf_import.load_bert(folder, num_layers=1)
    assert cfg1.num_layers == 1 and bert.num_layers(one) == 1
    np.testing.assert_array_equal(
        np.asarray(one["layers"]["output"]["kernel"][0]),
        np.asarray(ref["layers"]["output"]["kernel"][0]),
    )


def test_import_errors_name_key_and_shapes(small_hf, tmp_path):
    _, folder = small_hf
    state = hf_import.read_state_dict(folder)
    cfg = hf_import.config_from_hf(hf_import.read_hf_config(folder))

    missing = dict(state)
    del missing["encoder.layer.1.intermediate.dense.weight"]
    with pytest.raises(
        hf_import.CheckpointError,
        match=r"missing key 'encoder\.layer\.1\.intermediate\.dense\.weight'",
    ):
        hf_import.convert_state_dict(missing, cfg)

    wrong = LanguageConfig(**{**cfg.__dict__, "vocab_size": 100})
    with pytest.raises(
        hf_import.CheckpointError,
        match=r"embeddings\.word_embeddings\.weight: shape \(99, 64\) in the checkpoint, expected \(100, 64\)",
    ):
        hf_import.convert_state_dict(state, wrong)

    with pytest.raises(
        hf_import.CheckpointError, match="missing key 'embeddings.word_embeddings.weight'"
    ):
        hf_import.convert_state_dict({"foo.weight": np.zeros(3, np.float32)}, cfg)

    with pytest.raises(hf_import.CheckpointError, match="no model.safetensors"):
        hf_import.read_state_dict(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(hf_import.CheckpointError, match="model.safetensors"):
        hf_import.read_state_dict(tmp_path)

    hf = json.loads((folder / "config.json").read_text())
    with pytest.raises(ConfigError, match="hidden_act"):
        hf_import.config_from_hf({**hf, "hidden_act": "gelu_new"})
    with pytest.raises(ConfigError, match="num_layers=5"):
        hf_import.config_from_hf(hf, num_layers=5)


# ---------------------------------------------------------------------------------------------
# jit / vmap, dropout, init, config
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_params():
    cfg = preset("small")
    return bert.init(jax.random.key(0), cfg), cfg


def test_batched_equals_per_example(small_params):
    params, cfg = small_params
    rng = np.random.default_rng(2)
    b, length = 3, cfg.max_len
    ids = rng.integers(5, cfg.vocab_size, (b, length)).astype(np.int32)  # [B, L]
    mask = np.arange(length)[None] < np.array([80, 30, 7])[:, None]  # [B, L]
    one = jax.jit(lambda p, i, m: bert.apply(p, i, None, m, cfg=cfg, return_attention=True))
    many = jax.jit(lambda p, i, m: bert.apply_batch(p, i, None, m, cfg=cfg, return_attention=True))
    hb, ab = many(params, ids, mask)  # [B, L, H], [B, N, nh, L, L]
    assert hb.shape == (b, length, cfg.hidden_size)
    assert ab.shape == (b, cfg.num_layers, cfg.num_heads, length, length)
    for i in range(b):
        hi, ai = one(params, ids[i], mask[i])
        np.testing.assert_allclose(np.asarray(hb[i]), np.asarray(hi), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(ab[i]), np.asarray(ai), rtol=1e-5, atol=1e-7)
    # padding does not change the real tokens' states
    short = one(params, ids[2], mask[2])[0]
    ids2 = ids[2].copy()
    ids2[~mask[2]] = 7  # different junk under the mask
    np.testing.assert_allclose(
        np.asarray(one(params, ids2, mask[2])[0])[mask[2]],
        np.asarray(short)[mask[2]],
        rtol=1e-5,
        atol=1e-6,
    )


def test_dropout_needs_key_and_is_reproducible(small_params):
    params, cfg = small_params
    ids = jnp.arange(5, 5 + cfg.max_len, dtype=jnp.int32)  # [L]
    mask = jnp.ones((cfg.max_len,), bool)  # [L]
    fn = jax.jit(
        lambda k, det: bert.apply(params, ids, None, mask, cfg=cfg, deterministic=det, key=k),
        static_argnums=1,
    )
    det = fn(None, True)
    a, a2, b = (
        fn(jax.random.key(1), False),
        fn(jax.random.key(1), False),
        fn(jax.random.key(2), False),
    )
    np.testing.assert_array_equal(np.asarray(a), np.asarray(a2))
    assert float(jnp.abs(a - b).max()) > 1e-3 and float(jnp.abs(a - det).max()) > 1e-3
    with pytest.raises(ValueError, match="key is required"):
        bert.apply(params, ids, None, mask, cfg=cfg, deterministic=False)


def test_init_layout(small_params):
    params, cfg = small_params
    n, h, nh, dh, i = (
        cfg.num_layers,
        cfg.hidden_size,
        cfg.num_heads,
        cfg.head_dim,
        cfg.intermediate_size,
    )
    lay = params["layers"]
    assert params["embeddings"]["word"]["table"].shape == (cfg.vocab_size, h)
    assert params["embeddings"]["position"]["table"].shape == (cfg.max_positions, h)
    assert lay["attention"]["query"]["kernel"].shape == (n, h, nh, dh)
    assert lay["attention"]["output"]["kernel"].shape == (n, nh, dh, h)
    assert lay["intermediate"]["kernel"].shape == (n, h, i)
    assert lay["output"]["kernel"].shape == (n, i, h)
    assert lay["output_norm"]["scale"].shape == (n, h)
    # layers differ (one key per layer) and matrices are truncated at 2 std
    q = np.asarray(lay["attention"]["query"]["kernel"])
    assert not np.allclose(q[0], q[1]) and np.abs(q).max() <= 2 * cfg.initializer_range + 1e-7
    mask = nn.decay_mask(params)
    decayed = sum(
        x.size
        for x, m in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(mask))
        if m
    )
    assert 0 < decayed < nn.count_params(params)


def test_language_config_validation():
    paper = preset("paper")
    assert (
        paper.hidden_size,
        paper.num_heads,
        paper.num_layers,
        paper.intermediate_size,
        paper.max_len,
    ) == (
        768,
        12,
        9,
        3072,
        80,
    )
    with pytest.raises(
        ConfigError, match=r"language\.hidden_size=64: must be divisible by language\.num_heads=3"
    ):
        LanguageConfig(hidden_size=64, num_heads=3)
    with pytest.raises(ConfigError, match=r"language\.max_len=600"):
        LanguageConfig(max_len=600)
    with pytest.raises(ConfigError, match=r"language\.hidden_dropout"):
        LanguageConfig(hidden_dropout=1.5)
    with pytest.raises(ConfigError, match="preset"):
        preset("huge")


def test_tokenizer_vocab_fits_minilm_embedding(minilm):
    _, _, params, cfg, tok = minilm
    assert isinstance(tok, Tokenizer)
    assert tok.vocab_size == cfg.vocab_size == params["embeddings"]["word"]["table"].shape[0]
