"""The long-term memory bank of a memory navigator at evaluation (``experiments.evaluate --bank``,
``vln_jax/eval/bank.py``) on the tiny R2R dataset of test_evaluate.py: the bank built in chunks
equals ``navigator.bank_from_episodes`` on the same re-rendered frames; a ``short_long``
checkpoint evaluates end to end with it; the refusals (a bank for a plain checkpoint or a
baseline, a bank holding the evaluation houses) name the problem before any rollout."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from tests.eval.test_evaluate import make_dataset, make_run, run
from vln_jax.data import shards as S
from vln_jax.eval import bank as B
from vln_jax.model import navigator
from vln_jax.model.tokenizer import Tokenizer
from vln_jax.train import shard_data


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory)


def test_chunked_bank_equals_bank_from_episodes(data):
    ncfg = dataclasses.replace(navigator.preset("small"), memory="short_long")
    params = navigator.init(jax.random.key(1), ncfg)
    tok = Tokenizer.from_vocab(os.path.join(data, S.VOCAB))
    bank, info = B.bank_from_dataset(params, ncfg, tok, data, episodes=5, capacity=64, chunk=3)
    ds = shard_data.load_native(data)
    sub = dataclasses.replace(ds, episodes=ds.episodes[:5])
    t_max = max(shard_data.fed_rows(e) for e in sub.episodes)
    arr = shard_data.encode_native(sub, tok, ncfg.vision, ncfg.language.max_len, 3, t_max)
    b = arr.batch(np.arange(len(arr)))
    ref = navigator.bank_from_episodes(params, b["rgb"], b["depth"], arr.actions, arr.valid, ncfg, 64)
    steps = int(arr.valid.sum())
    assert info["episodes"] == 5 and info["steps"] == steps and info["kept"] == min(steps, 64) > 0
    assert any("records no training houses" in n for n in info["notes"])
    np.testing.assert_allclose(np.asarray(bank.features), np.asarray(ref.features), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(bank.actions), np.asarray(ref.actions))
    np.testing.assert_array_equal(np.asarray(bank.valid), np.asarray(ref.valid))
    # only the checkpoint's training houses go in; none of them in the data is an error
    seeds = sorted({int(e.fields["house_seed"]) for e in ds.episodes})
    eps, notes = B.bank_episodes(ds, [seeds[0]], 100)
    assert eps and all(int(e.fields["house_seed"]) == seeds[0] for e in eps) and not notes
    with pytest.raises(B.BankError, match="training houses"):
        B.bank_episodes(ds, [12345], 100)
    with pytest.raises(B.BankError, match="evaluation houses"):
        B.bank_episodes(ds, None, 100, eval_seeds=[seeds[-1]])


def test_memory_checkpoint_with_bank_end_to_end(data, tmp_path, capsys):
    root = make_run(str(tmp_path / "mem"), data, memory="short_long")
    out = str(tmp_path / "eval")
    rc, err = run(["--checkpoint", root, "--data", data, "--split", "seen", "--episodes", "3", "--batch", "3",
                   "--out", out, "--videos", "0", "--maps", "0", "--bank", data, "--bank-episodes", "4",
                   "--bank-capacity", "32"], capsys)
    assert rc == 0, err
    res = check_report_seen(out, 3)
    assert res["agent"] == "navigator_short_long"
    assert res["bank"]["episodes"] == 4 and 0 < res["bank"]["kept"] <= 32 and res["bank"]["data"] == data
    assert res["bank"]["render_s"] > 0 and res["bank"]["features_s"] > 0
    # the evaluation's wall time split by part: every part timed once, together at most the whole
    ph = res["timing"]["phases_s"]
    assert list(ph) == ["setup", "load", "bank", "houses", "rollouts", "figures", "attention"], ph
    assert all(v >= 0 for v in ph.values()) and sum(ph.values()) <= res["wall_s"]
    assert ph["bank"] >= res["bank"]["render_s"] + res["bank"]["features_s"]
    assert "Wall time by part (s): setup " in open(os.path.join(out, "results.md")).read()
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["eval"]["bank"] == data and cfg["eval"]["bank_capacity"] == 32
    # refusals, before any rollout
    never = str(tmp_path / "never")
    base = ["--data", data, "--episodes", "2", "--out", never, "--bank", data]
    rc, err = run(["--checkpoint", root, "--split", "unseen", *base], capsys)
    assert rc == 2 and "evaluation houses" in err, err
    plain = make_run(str(tmp_path / "plain"), data)
    rc, err = run(["--checkpoint", plain, "--split", "seen", *base], capsys)
    assert rc == 2 and "no long-term memory" in err and "memory='none'" in err, err
    rc, err = run(["--agent", "oracle", "--split", "seen", *base], capsys)
    assert rc == 2 and "eval.bank" in err, err
    assert not os.path.exists(never)


def check_report_seen(out: str, n: int) -> dict:
    """The report files of a --split seen run exist and its metrics are finite."""
    for name in ("results.json", "results.md", "config.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    res = json.load(open(os.path.join(out, "results.json")))
    assert res["split"] == "seen" and res["episodes"] == n and len(res["per_episode"]) == n
    o = res["summary"]["overall"]
    assert all(np.isfinite(o[k]) for k in ("success", "oracle_success", "ne", "spl", "progress"))
    return res


def test_bank_digest_follows_contents():
    """The evaluation's compiled-rollout cache keys a bank (baked into the program) by this
    digest: the same arrays give the same key, one changed entry a new one."""
    from vln_jax.eval.run import bank_digest
    from vln_jax.model.memory import build_bank

    rng = np.random.default_rng(0)
    feats, acts = rng.normal(size=(6, 8)).astype(np.float32), rng.integers(0, 3, 6)
    a = build_bank(feats, acts, capacity=8, num_actions=3)
    assert bank_digest(a) == bank_digest(build_bank(feats.copy(), acts.copy(), capacity=8, num_actions=3))
    f2, a2 = feats.copy(), acts.copy()
    f2[2, 0] += 1.0
    a2[0] = (a2[0] + 1) % 3
    assert bank_digest(build_bank(f2, acts, capacity=8, num_actions=3)) != bank_digest(a)
    assert bank_digest(build_bank(feats, a2, capacity=8, num_actions=3)) != bank_digest(a)
