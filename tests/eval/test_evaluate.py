"""``python -m experiments.evaluate`` end to end on a tiny R2R dataset (CPU: 16x16 camera, 3-4 room
houses, 4 of its 6 episodes, 5 decisions, standing locomotion policy, so every task starts within the
success distance) with the oracle and the random agent: the report files exist, the metrics
are finite, the oracle's SR >= the random agent's. The bad-input errors come before any rollout
(nothing is written to --out). The navigator checkpoint: test_evaluate_navigator.py."""

import dataclasses
import json
import math
import os
import shutil

import jax
import pytest

from experiments import evaluate as runner
from tests import helpers
from vln_jax.data import generate as G
from vln_jax.data import shards as S
from vln_jax.eval import report as R
from vln_jax.model import navigator
from vln_jax.model.tokenizer import Tokenizer
from vln_jax.train import checkpoint, optim
from vln_jax.train.config import OptimConfig
from vln_jax.train.loop import vocab_fingerprint

CFG = helpers.r2r_dataset_config()  # the tiny dataset of tests/data/test_generate.py


def make_dataset(tmp_path_factory) -> str:
    """That dataset, generated once per session (shared with test_generate.py and
    test_evaluate_navigator.py)."""
    return helpers.shared_r2r_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory)


def make_run(root: str, data_dir: str, num_actions: int = 3, train_houses=None, memory: str = "none") -> str:
    """A navigator run folder (vocab.txt + checkpoints/ckpt_00000001) with random small-preset weights."""
    ncfg = dataclasses.replace(navigator.preset("small"), num_actions=num_actions, memory=memory)
    os.makedirs(root, exist_ok=True)
    shutil.copy(os.path.join(data_dir, S.VOCAB), os.path.join(root, "vocab.txt"))
    tok = Tokenizer.from_vocab(os.path.join(root, "vocab.txt"))
    params = navigator.init(jax.random.key(0), ncfg)
    run_cfg = {"navigator": dataclasses.asdict(ncfg), "vocab": vocab_fingerprint(tok),
               "train": {"iterations": 1}}
    if train_houses is not None:
        run_cfg["train"]["train_house_seeds"] = list(train_houses)
    with open(os.path.join(root, "config.json"), "w") as f:
        json.dump(run_cfg, f)
    checkpoint.save(os.path.join(root, "checkpoints"), 1, params, optim.init(params, OptimConfig()), run_cfg)
    return root


def run(args, capsys=None):
    rc = runner.main([*args, "--no-progress"])
    err = capsys.readouterr().err if capsys is not None else ""
    return rc, err


def check_report(out: str, agent: str, n: int) -> dict:
    for name in ("results.json", "results.md", "config.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    res = json.load(open(os.path.join(out, "results.json")))
    assert res["agent"] == agent and res["episodes"] == n and len(res["per_episode"]) == n
    assert R.finite(res["summary"]) and R.finite(res["expert_recorded"])
    o = res["summary"]["overall"]
    for k in ("success", "oracle_success", "ne", "spl", "progress", "path_length"):
        assert math.isfinite(o[k]), k
    assert set(res["summary"]["by_mount"]) == {"head"}
    assert res["timing"]["start_distance_max_error_m"] < 1e-4, "rebuilt goal fields == generation's"
    assert res["timing"]["start_distance_mismatches"] == 0
    md = open(os.path.join(out, "results.md")).read()
    assert f"| {agent} | unseen | all | {n} |" in md
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["dataset"]["seed"] == CFG.seed and cfg["eval"]["split"] == "unseen"
    for rel in res["files"]["maps"] + res["files"]["videos"] + res["files"]["attention"]:
        assert os.path.getsize(os.path.join(out, rel)) > 0, rel
    return res


def test_baselines_end_to_end(data, tmp_path):
    srs = {}
    for agent in ("oracle", "random"):
        out = str(tmp_path / agent)
        rc, _ = run(["--agent", agent, "--data", data, "--split", "unseen", "--episodes", "4", "--batch", "4",
                     "--out", out, "--videos", "1", "--maps", "2"])
        assert rc == 0
        res = check_report(out, agent, 4)
        assert len(res["files"]["maps"]) == 2 and len(res["files"]["videos"]) == 1
        assert res["files"]["attention"] == []  # baselines have no attention
        assert res["houses"]["train_known"] is None
        srs[agent] = res["summary"]["overall"]["success"]
    assert srs["oracle"] >= srs["random"]


def test_bad_input_fails_before_any_work(data, tmp_path, capsys):
    out = str(tmp_path / "never")
    base = ["--data", data, "--episodes", "2", "--out", out]
    # a 4-action (long-horizon) checkpoint on 3-action R2R episodes
    r4 = make_run(str(tmp_path / "run4"), data, num_actions=4)
    rc, err = run(["--checkpoint", r4, "--split", "unseen", *base], capsys)
    assert rc == 2 and "num_actions=4" in err and "3-action" in err, err
    # unseen split, but the evaluation houses were training houses
    seeds = G.house_seeds(CFG)
    r3 = make_run(str(tmp_path / "run3"), data, train_houses=[seeds[1], 12345])
    rc, err = run(["--checkpoint", r3, "--split", "unseen", *base], capsys)
    assert rc == 2 and "--split unseen" in err and str(seeds[1]) in err and "train_house_seeds" in err, err
    # long-horizon split on an R2R dataset
    rc, err = run(["--agent", "oracle", "--split", "long_horizon", *base], capsys)
    assert rc == 2 and "long_horizon" in err and "R2R" in err, err
    # the Stop baseline on R2R episodes (3 actions, no Stop)
    rc, err = run(["--agent", "stop", "--split", "unseen", *base], capsys)
    assert rc == 2 and "--agent stop: only long-horizon tasks" in err, err
    # an empty split: a dataset folder whose manifest lists no episode
    empty = str(tmp_path / "empty")
    os.makedirs(empty)
    cd = G.config_dict(CFG)
    S.save_manifest(empty, S.Manifest(cd, S.config_hash(cd), "", [], True))
    rc, err = run(["--agent", "oracle", "--split", "unseen", "--data", empty, "--out", out], capsys)
    assert rc == 2 and "empty" in err, err
    # not a dataset, bad numbers, a checkpoint for a baseline
    rc, err = run(["--agent", "oracle", "--split", "unseen", "--data", str(tmp_path), "--out", out], capsys)
    assert rc == 2 and "manifest.json" in err, err
    rc, err = run(["--agent", "random", "--split", "seen", *base[:2], "--episodes", "0", "--out", out], capsys)
    assert rc == 2 and "eval.episodes=0" in err, err
    rc, err = run(["--agent", "random", "--split", "seen", *base, "--mount", "tail"], capsys)
    assert rc == 2 and "eval.mounts" in err, err
    assert not os.path.exists(out), "a refused request wrote nothing"


def test_start_distances_checked_before_any_rollout(data):
    """The rebuilt goal fields give the recorded start distances (as ``nav.env.reset`` reads them);
    a platform-sized difference (< 2 cells) is counted, a larger one is an error naming the
    episode (run.py checks this before its first rollout)."""
    import numpy as np

    from vln_jax.eval import episodes as E

    eps, errors = S.load_dataset(data, images=False)
    assert not errors
    geo = CFG.nav.geodesic
    ids, mask = E.dataset_tokens(eps)
    tab = E.tables(E.build_houses(CFG, eps), eps, CFG.field_slots, ids, mask)
    rebuilt = np.asarray(E.start_distances(tab, geo))  # [N]
    recorded = np.asarray([float(e.steps["geodesic"][0]) for e in eps])
    np.testing.assert_allclose(rebuilt, recorded, atol=1e-4)
    assert E.check_start_distances(rebuilt, eps, geo) == {"max_error_m": pytest.approx(0.0, abs=1e-4),
                                                           "mismatched": 0}

    def shifted(i: int, by: float) -> list:
        e = eps[i]
        geodesic = e.steps["geodesic"].copy()
        geodesic[0] += by
        return [*eps[:i], dataclasses.replace(e, steps={**e.steps, "geodesic": geodesic}), *eps[i + 1:]]

    near = E.check_start_distances(rebuilt, shifted(1, 0.15), geo)  # 1.5 cells: another platform
    assert near["mismatched"] == 1 and near["max_error_m"] == pytest.approx(0.15, abs=1e-4)
    with pytest.raises(E.EvalError, match=rf"episode {eps[2].index} .*error 0\.250 m > 0\.200 m.*regenerate"):
        E.check_start_distances(rebuilt, shifted(2, 0.25), geo)
    with pytest.raises(E.EvalError, match=rf"episode {eps[0].index} "):
        E.check_start_distances(rebuilt, shifted(0, float("inf")), geo)


def test_policy_auto_picks_the_datasets_policy_by_sha(tmp_path, monkeypatch):
    """--policy auto: the policy file whose sha256 the dataset recorded (among POLICY_GLOB), so a
    dataset generated with an earlier policy is evaluated with it; an unknown sha falls back to
    the shipped policy; 'standing' stays standing."""
    from bench import locomotion as L
    from vln_jax.eval import run
    from vln_jax.locomotion import policy as P

    for name, seed in (("a", 0), ("b", 1)):
        P.save_policy(str(tmp_path / name / "policy.npz"), L.random_policy(jax.random.PRNGKey(seed), hidden=(8,)),
                      {"action_scale": 0.5})
    b = str(tmp_path / "b" / "policy.npz")
    pattern = str(tmp_path / "*" / "policy.npz")
    assert run.policy_for_sha(S.sha256_file(b), pattern) == b
    assert run.policy_for_sha("0" * 64, pattern) is None and run.policy_for_sha("", pattern) is None
    monkeypatch.setattr(run, "POLICY_GLOB", pattern)
    _, name, sha, scale = run.load_policy("auto", S.sha256_file(b))
    assert name == b and sha == S.sha256_file(b) and scale == 0.5
    assert run.load_policy("auto", "standing")[1] == "standing"
    monkeypatch.setattr(run, "DEFAULT_POLICY", b)
    assert run.load_policy("auto", "f" * 64)[1] == b  # unknown: the shipped one
