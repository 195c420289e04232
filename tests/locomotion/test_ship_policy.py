"""tools/ship_policy.py: a multi-stage training is assembled into a policy directory whose meta
config is the paper preset (the env the policy is evaluated in), with every stage recorded and
the per-stage logs concatenated; a stage list that does not end at the policy's steps fails."""

import json
import os
import sys

import jax
import numpy as np
import pytest

from bench import locomotion as L
from vln_jax.config import to_dict
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P
from vln_jax.locomotion.config import preset

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "tools"))
import ship_policy  # noqa: E402


def _stage(tmp_path, i: int, start: int, end: int, rewards: list[float]) -> dict:
    log = tmp_path / f"stage{i}.jsonl"
    log.write_text("".join(json.dumps({"steps": int(s), "reward": r}) + "\n"
                           for s, r in zip(np.linspace(0, end - start, len(rewards)).astype(int), rewards)))
    return dict(machine=f"m{i}", commit="abc", start_steps=start, end_steps=end, wall_s=1,
                reward_note="", command="cmd", log=str(log))


def test_ship_policy_records_stages_and_resets_config(tmp_path):
    run = tmp_path / "run"
    params = L.random_policy(jax.random.PRNGKey(0), hidden=(8,))
    fine_tune = dict(to_dict(preset("paper")))
    fine_tune["env"] = dict(fine_tune["env"], num_houses=0)
    P.save_policy(str(run / "policy.npz"), params, {"env_steps": 300, "config": fine_tune, "action_scale": 0.5})
    (run / "train_state.npz").write_bytes(b"state")
    stages = [_stage(tmp_path, 1, 0, 100, [1.0, 2.0]), _stage(tmp_path, 2, 100, 300, [2.5, 3.0, 3.5])]
    stages_json = tmp_path / "stages.json"
    stages_json.write_text(json.dumps(stages))
    dest = tmp_path / "shipped"
    assert ship_policy.main([str(run), str(stages_json), "--dest", str(dest)]) == 0

    got, meta = P.load_policy(str(dest / "policy.npz"), obs_size=E.OBS_SIZE)
    np.testing.assert_array_equal(np.asarray(got.kernels[0]), np.asarray(params.kernels[0]))
    assert meta["config"] == json.loads(json.dumps(to_dict(preset("paper")))) and meta["env_steps"] == 300
    assert [s["end_steps"] for s in meta["training_stages"]] == [100, 300]
    assert json.load(open(dest / "training_stages.json")) == stages
    rows = [json.loads(line) for line in open(dest / "log.jsonl")]
    assert [r["stage"] for r in rows] == [1, 1, 2, 2, 2]
    assert [r["steps_total"] for r in rows] == [0, 100, 100, 200, 300]
    assert (dest / "train_state.npz").read_bytes() == b"state"
    assert os.path.getsize(dest / "reward.png") > 0
    assert L.env_config_from_meta(meta).num_houses == preset("paper").env.num_houses

    stages[-1]["end_steps"] = 299
    stages_json.write_text(json.dumps(stages))
    with pytest.raises(SystemExit, match="env_steps 300 != last stage end_steps 299"):
        ship_policy.main([str(run), str(stages_json), "--dest", str(tmp_path / "bad")])


def test_ship_policy_ships_a_snapshot_with_weights(tmp_path):
    """--weights: an eval snapshot (the turn probe's pick) is shipped instead of the final
    policy.npz; its env_steps must match the last stage, the final train state is kept."""
    run = tmp_path / "run"
    final = L.random_policy(jax.random.PRNGKey(0), hidden=(8,))
    snap = L.random_policy(jax.random.PRNGKey(1), hidden=(8,))
    P.save_policy(str(run / "policy.npz"), final, {"env_steps": 300})
    P.save_policy(str(run / "snapshots" / "policy_000000000200.npz"), snap, {"env_steps": 200})
    (run / "train_state.npz").write_bytes(b"final state")
    stages_json = tmp_path / "stages.json"
    stages_json.write_text(json.dumps([_stage(tmp_path, 1, 0, 200, [1.0, 2.0])]))
    dest = tmp_path / "shipped"
    snapshot = str(run / "snapshots" / "policy_000000000200.npz")
    assert ship_policy.main([str(run), str(stages_json), "--dest", str(dest), "--weights", snapshot]) == 0
    got, meta = P.load_policy(str(dest / "policy.npz"), obs_size=E.OBS_SIZE)
    np.testing.assert_array_equal(np.asarray(got.kernels[0]), np.asarray(snap.kernels[0]))
    assert meta["env_steps"] == 200 and (dest / "train_state.npz").read_bytes() == b"final state"
    with pytest.raises(SystemExit, match="env_steps 300 != last stage end_steps 200"):  # the final one
        ship_policy.main([str(run), str(stages_json), "--dest", str(tmp_path / "bad")])
