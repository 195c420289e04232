"""Checkpoints: bit-exact round trip, pruning, corruption / truncation / shape / config errors."""

import json
import os
import shutil
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from vln_jax.config import to_dict
from vln_jax.train import checkpoint as ckpt
from vln_jax.train.checkpoint import CheckpointError
from vln_jax.train.config import OptimConfig


class FakeOptState(NamedTuple):  # same shape as optim.OptState(step, mu, nu)
    step: Any
    mu: Any
    nu: Any


def _params(seed=0, hidden=128):
    r = np.random.default_rng(seed)
    return {
        "lxrt": {
            "ffn_in": {
                "kernel": jnp.asarray(r.standard_normal((64, hidden), np.float32)),
                "bias": jnp.asarray(r.standard_normal((hidden,), np.float32)),
            },
            "layers": [jnp.asarray(r.standard_normal((3,), np.float32)) for _ in range(2)],
        },
        "emb": jnp.asarray(r.standard_normal((5, 4)).astype(ml_dtypes.bfloat16)),
        "count": jnp.asarray(r.integers(0, 9, (2,)), jnp.int32),
    }


def _opt(params, step=7):
    mu = jax.tree.map(lambda p: jnp.asarray(p, jnp.float32) * 0.5, params)
    nu = jax.tree.map(lambda p: jnp.asarray(p, jnp.float32) ** 2, params)
    return FakeOptState(jnp.asarray(step, jnp.int32), mu, nu)


def _config(hidden=128):
    return {
        "navigator": {"preset": "small", "hidden": hidden, "dims": (1, 2)},
        "optim": to_dict(OptimConfig()),
    }


def _assert_bit_exact(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def test_round_trip_bit_exact(tmp_path):
    params, opt = _params(), _opt(_params())
    key = jax.random.PRNGKey(3)
    extra = {"rng": key, "batch_index": 12, "best_val_loss": 0.1234567890123}
    path = ckpt.save(str(tmp_path), 100, params, opt, _config(), extra)
    assert os.path.basename(path) == "ckpt_00000100"
    assert sorted(os.listdir(path)) == sorted(
        ["params.safetensors", "opt_state.safetensors", "config.json", "manifest.json"]
    )
    manifest = json.loads(open(os.path.join(path, "manifest.json")).read())
    assert manifest["step"] == 100 and manifest["version"] == ckpt.VERSION
    assert manifest["array_count"] == 6 + 1 + 12
    assert "lxrt/ffn_in/kernel" in manifest["files"]["params.safetensors"]["arrays"]
    assert "mu/lxrt/layers/1" in manifest["files"]["opt_state.safetensors"]["arrays"]

    assert ckpt.latest(str(tmp_path)) == path
    # templates may be ShapeDtypeStructs; nesting comes from the template
    tmpl = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
    p2, o2, cfg2, extra2 = ckpt.load(path, tmpl, _opt(_params(seed=1)))
    _assert_bit_exact(params, p2)
    _assert_bit_exact(opt, o2)
    assert isinstance(o2, FakeOptState) and int(o2.step) == 7
    assert p2["emb"].dtype == jnp.bfloat16
    assert cfg2 == json.loads(json.dumps(_config()))
    np.testing.assert_array_equal(extra2["rng"], np.asarray(key))
    assert extra2["rng"].dtype == np.uint32
    assert extra2["batch_index"] == 12 and extra2["best_val_loss"] == 0.1234567890123
    ckpt.check_config(cfg2, _config())  # same preset: no error


def test_keep_prunes_but_never_tagged(tmp_path):
    d = str(tmp_path)
    params, opt = _params(), _opt(_params())
    for step in (1, 2, 3):
        ckpt.save(d, step, params, opt, _config(), keep=2)
        if step == 1:
            ckpt.save(d, step, params, opt, _config(), {"best_val_loss": 1.0}, tag="best")
    ckpt.save(d, 4, params, opt, _config(), keep=2)
    ckpt.save(d, 3, params, opt, _config(), {"best_val_loss": 0.5}, tag="best")  # replaces
    assert sorted(os.listdir(d)) == ["best", "ckpt_00000003", "ckpt_00000004"]
    assert ckpt.latest(d) == os.path.join(d, "ckpt_00000004")
    *_, extra = ckpt.load(os.path.join(d, "best"), params, opt)
    assert extra == {"best_val_loss": 0.5}
    with pytest.raises(CheckpointError, match="tag="):
        ckpt.save(d, 5, params, opt, _config(), tag="ckpt_00000005")


def test_truncated_file_detected_and_skipped(tmp_path):
    d = str(tmp_path)
    params, opt = _params(), _opt(_params())
    good = ckpt.save(d, 1, params, opt, _config())
    bad = ckpt.save(d, 2, params, opt, _config())
    f = os.path.join(bad, "params.safetensors")
    data = open(f, "rb").read()
    open(f, "wb").write(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"params\.safetensors: .*truncated"):
        ckpt.load(bad, params, opt)
    good_list, skipped = ckpt.scan(d)
    assert good_list == [good] and [p for p, _ in skipped] == [bad]
    assert ckpt.latest(d) == good  # a killed / damaged run resumes from the last good one


def test_flipped_byte_detected_by_sha256(tmp_path):
    params, opt = _params(), _opt(_params())
    path = ckpt.save(str(tmp_path), 1, params, opt, _config())
    f = os.path.join(path, "opt_state.safetensors")
    data = bytearray(open(f, "rb").read())
    data[-3] ^= 0x01  # inside the tensor data: still parses, same size
    open(f, "wb").write(bytes(data))
    with pytest.raises(CheckpointError, match=r"opt_state\.safetensors: sha256 .*corrupt"):
        ckpt.load(path, params, opt)
    assert ckpt.latest(str(tmp_path)) is None


def test_missing_file(tmp_path):
    params, opt = _params(), _opt(_params())
    path = ckpt.save(str(tmp_path), 1, params, opt, _config())
    os.remove(os.path.join(path, "config.json"))
    with pytest.raises(CheckpointError, match=r"config\.json: missing"):
        ckpt.load(path, params, opt)


def test_params_only_copy_loads_for_inference_but_not_for_resume(tmp_path):
    """A checkpoint copied without its optimizer state (a third of the bytes) evaluates or seeds
    a DAgger run (``load_params``) but cannot resume training; damage to what inference reads is
    still an error naming the file."""
    params, opt = _params(), _opt(_params())
    path = ckpt.save(str(tmp_path), 5, params, opt, _config(), {"batch_index": 3})
    os.remove(os.path.join(path, "opt_state.safetensors"))
    p2, cfg2, extra = ckpt.load_params(path, params)
    _assert_bit_exact(params, p2)
    assert cfg2 == json.loads(json.dumps(_config())) and extra["batch_index"] == 3
    assert ckpt.verify(path, opt_state=False)["step"] == 5
    with pytest.raises(CheckpointError, match=r"opt_state\.safetensors: missing"):
        ckpt.load(path, params, opt)
    assert ckpt.latest(str(tmp_path)) is None  # not a resumable checkpoint
    with open(os.path.join(path, "params.safetensors"), "r+b") as f:
        f.truncate(100)
    with pytest.raises(CheckpointError, match=r"params\.safetensors: 100 bytes"):
        ckpt.load_params(path, params)


def test_latest_ignores_temp_and_manifestless(tmp_path):
    d = str(tmp_path)
    params, opt = _params(), _opt(_params())
    assert ckpt.latest(d) is None
    good = ckpt.save(d, 5, params, opt, _config())
    # a save killed before the rename, and a step folder without its manifest
    shutil.copytree(good, os.path.join(d, ".tmp-ckpt_00000009-deadbeef"))
    shutil.copytree(good, os.path.join(d, "ckpt_00000008"))
    os.remove(os.path.join(d, "ckpt_00000008", "manifest.json"))
    os.makedirs(os.path.join(d, "ckpt_00000010"))  # empty
    assert ckpt.latest(d) == good
    _, skipped = ckpt.scan(d)
    reasons = dict(skipped)
    assert "manifest.json is missing" in reasons[os.path.join(d, "ckpt_00000008")]
    assert "temporary" in reasons[os.path.join(d, ".tmp-ckpt_00000009-deadbeef")]
    assert os.path.join(d, "ckpt_00000010") in reasons


def test_shape_dtype_and_key_mismatch_messages(tmp_path):
    params, opt = _params(hidden=128), _opt(_params(hidden=128))
    path = ckpt.save(str(tmp_path), 1, params, opt, _config())
    wide = _params(hidden=256)
    with pytest.raises(CheckpointError) as e:
        ckpt.load(path, wide, opt)
    # every differing leaf is named, in key-path order
    assert str(e.value) == (
        "params.safetensors: lxrt/ffn_in/bias has shape (128,), expected (256,); "
        "lxrt/ffn_in/kernel has shape (64, 128), expected (64, 256)"
    )
    as_f16 = dict(params, count=jnp.zeros((2,), jnp.float16))
    with pytest.raises(CheckpointError, match="params.safetensors: count has dtype int32"):
        ckpt.load(path, as_f16, opt)
    renamed = dict(params, extra_head=jnp.zeros(3))
    with pytest.raises(CheckpointError, match=r"missing \['extra_head'\]"):
        ckpt.load(path, renamed, opt)


def test_config_mismatch(tmp_path):
    with pytest.raises(CheckpointError) as e:
        ckpt.check_config(_config(hidden=128), _config(hidden=256))
    assert "navigator.hidden: saved 128, current 256" in str(e.value)
    other = _config()
    other["optim"]["lr"] = 123.0  # outside the compared keys
    ckpt.check_config(_config(), other)
    with pytest.raises(CheckpointError, match="optim.lr"):
        ckpt.check_config(_config(), other, keys=())
    with pytest.raises(CheckpointError, match="navigator: absent in the checkpoint"):
        ckpt.check_config({"optim": {}}, _config())


def test_attachments_are_saved_with_the_checkpoint_and_named_when_damaged(tmp_path):
    """Attachments (a DAgger run's buffer, its log) are written in the temporary folder by the
    caller, listed with their sha256, and checked when read: a damaged one is an error naming
    it, not a checkpoint latest() skips (which would resume from an older one silently)."""
    d = str(tmp_path)
    params, opt = _params(), _opt(_params())

    def write(path):
        assert os.path.basename(os.path.dirname(path)).startswith(".tmp-"), "inside the temporary folder"
        with open(path, "wb") as f:
            f.write(b"0123456789")

    path = ckpt.save(d, 1, params, opt, _config(), attachments={"state.bin": write})
    assert ckpt.attachments(path) == ["state.bin"]
    assert open(ckpt.attachment(path, "state.bin"), "rb").read() == b"0123456789"
    with pytest.raises(CheckpointError, match=r"other\.bin: not an attachment of .* lists \['state\.bin'\]"):
        ckpt.attachment(path, "other.bin")
    open(os.path.join(path, "state.bin"), "wb").write(b"01234")
    assert ckpt.latest(d) == path
    with pytest.raises(CheckpointError, match=r"state\.bin: 5 bytes, manifest says 10 \(truncated or corrupt\)"):
        ckpt.attachment(path, "state.bin")
    for bad in ("params.safetensors", ".hidden", "a/b"):
        with pytest.raises(CheckpointError, match="attachment"):
            ckpt.save(d, 2, params, opt, _config(), attachments={bad: write})
    assert ckpt.attachments(ckpt.save(d, 3, params, opt, _config())) == []
