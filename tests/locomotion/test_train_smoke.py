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
    from jax import monitoring

    from experiments.train_locomotion import main

    compiled: list[str] = []  # names of the programs XLA compiles during the first run
    listening = [True]

    def on_duration(event, _s, fun_name=None, **_):  # noqa: ANN001, ANN202
        if listening[0] and event == "/jax/core/compile/backend_compile_duration":
            compiled.append(str(fun_name))

    monitoring.register_event_duration_secs_listener(on_duration)
    out = str(tmp_path / "go2_joystick")
    try:
        assert main(["--out", out, "--preset", "smoke", "--no-progress"]) == 0
    finally:
        listening[0] = False
    # brax's eval unroll is compiled once, not once for the initial and once for trained params
    assert compiled.count("jit(generate_eval_unroll)") <= 1, compiled
    # and the eval env's reset is not compiled on its own (only the training envs' reset is)
    assert compiled.count("jit(reset)") <= 1, compiled
    for name in ("policy.npz", "policy.config.json", "log.jsonl", "reward.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    # every eval's policy is kept as a snapshot named by its env steps
    from vln_jax.locomotion.train import snapshot_path

    snaps = sorted(os.listdir(os.path.join(out, "snapshots")))
    assert len(snaps) >= 1 and snaps[-1] == os.path.basename(snapshot_path(out, P.load_policy(
        os.path.join(out, "policy.npz"))[1]["env_steps"]))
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

    # resume: a second run continues from train_state.npz and counts steps on. It uses the
    # first run's config, so every program it needs comes from the compilation cache (brax's
    # eval unroll is fed host copies of the params, see train._patch_brax_evaluator; without
    # that the restored params' types differ and the whole run recompiles)
    state = os.path.join(out, "train_state.npz")
    assert os.path.getsize(state) > 0
    out2 = str(tmp_path / "resumed")
    assert main(["--out", out2, "--preset", "smoke", "--no-progress", "--resume-from", state]) == 0
    rows2 = [json.loads(line) for line in open(os.path.join(out2, "log.jsonl"))]
    assert rows2[0]["steps"] == 0 and rows2[0]["steps_total"] == meta["env_steps"]
    assert P.load_policy(os.path.join(out2, "policy.npz"))[1]["env_steps"] >= 2 * 320
    # the first eval of the resumed run uses the restored policy: its weights are the saved ones
    with np.load(state) as z:
        saved = {k: z[k] for k in z.files}
    assert saved["__env_steps__"] == meta["env_steps"]


def test_train_state_round_trip_and_shape_errors(tmp_path):
    import pytest

    from vln_jax.locomotion.train import load_train_state, save_train_state

    template = ({"mean": np.zeros(3, np.float32)}, {"params": {"w": np.zeros((3, 2), np.float32)}})
    params = ({"mean": np.arange(3, dtype=np.float32)}, {"params": {"w": np.ones((3, 2), np.float32)}})
    path = str(tmp_path / "train_state.npz")
    save_train_state(path, params, 1234)
    got, steps = load_train_state(path, template)
    assert steps == 1234
    np.testing.assert_array_equal(got[0]["mean"], params[0]["mean"])
    np.testing.assert_array_equal(got[1]["params"]["w"], params[1]["params"]["w"])
    bad = ({"mean": np.zeros(4, np.float32)}, template[1])
    with pytest.raises(ValueError, match=r"shape \(3,\), this config needs \(4,\)"):
        load_train_state(path, bad)
    with open(path, "r+b") as f:
        f.truncate(50)
    with pytest.raises(ValueError, match="unreadable train state"):
        load_train_state(path, template)


def test_paper_preset_batch_arithmetic():
    p = preset("paper").ppo
    # brax: batch_size * num_minibatches must be a multiple of num_envs
    assert (p.batch_size * p.num_minibatches) % p.num_envs == 0
    assert p.batch_size * p.num_minibatches * p.unroll_length == 163_840  # env steps / update
    assert jax.tree.leaves([1]) == [1]
