"""A smoke PPO run on CPU (the ``smoke`` preset: 8 envs, 320 env steps, tiny nets) writes the
policy, its config JSON, the JSON-lines log and the reward plot, and the policy loads."""

import json
import os

import jax
import numpy as np

from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P
from vln_jax.locomotion.config import REWARD_TERMS, LocomotionTrainConfig, preset


def test_smoke_training_writes_artefacts(tmp_path):
    from experiments.train_locomotion import main

    out = str(tmp_path / "go2_joystick")
    assert main(["--out", out, "--preset", "smoke", "--no-progress"]) == 0
    for name in ("policy.npz", "policy.config.json", "log.jsonl", "reward.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    rows = [json.loads(line) for line in open(os.path.join(out, "log.jsonl"))]
    assert len(rows) == 2 and rows[-1]["steps"] >= 320
    for r in rows:
        assert np.isfinite(r["reward"]) and "wall_s" in r
        for term in REWARD_TERMS:
            assert np.isfinite(r[f"reward/{term}"]), term
    cfg_json = json.load(open(os.path.join(out, "policy.config.json")))
    assert cfg_json == json.loads(json.dumps(cfg_json))
    assert cfg_json["ppo"]["num_envs"] == preset("smoke").ppo.num_envs
    params, meta = P.load_policy(os.path.join(out, "policy.npz"), obs_size=E.OBS_SIZE)
    assert meta["layer_sizes"] == [16, 16, 24] and meta["action_scale"] == 0.5
    assert [tuple(x) for x in meta["obs_layout"]] == list(E.OBS_LAYOUT)
    assert meta["env_steps"] >= 320
    a = P.policy(params, np.zeros(E.OBS_SIZE, np.float32))
    assert a.shape == (12,) and np.all(np.abs(np.asarray(a)) <= 1.0)
    assert isinstance(preset("paper"), LocomotionTrainConfig)


def test_paper_preset_batch_arithmetic():
    p = preset("paper").ppo
    # brax: batch_size * num_minibatches must be a multiple of num_envs
    assert (p.batch_size * p.num_minibatches) % p.num_envs == 0
    assert p.batch_size * p.num_minibatches * p.unroll_length == 163_840  # env steps / update
    assert jax.tree.leaves([1]) == [1]
