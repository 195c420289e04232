"""``python -m experiments.evaluate --split long_horizon`` end to end on a tiny long-horizon dataset
(standing policy; success and stop distances raised to 10 m, as in tests/data/test_generate_lh.py,
so the oracle stops at once for every subtask and completes every task) with both camera mounts:
the LH-VLN metrics, the breakdowns by task length and by mount, and the recorded expert."""

import json
import os

import pytest

from experiments import evaluate as runner
from tests.eval.test_evaluate import make_run, run
from tests.helpers import lh_dataset_config, shared_lh_dataset
from vln_jax.eval import report as R

CFG = lh_dataset_config()


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return shared_lh_dataset(tmp_path_factory)


def test_long_horizon_oracle_both_mounts(data, tmp_path):
    out = str(tmp_path / "lh")
    rc, _ = run(["--agent", "oracle", "--data", data, "--split", "long_horizon", "--episodes", "3", "--batch", "3",
                 "--out", out, "--videos", "1", "--maps", "1", "--mount", "head,mast"])
    assert rc == 0
    res = json.load(open(os.path.join(out, "results.json")))
    assert res["long_horizon"] and res["success_distance"] == 10.0 and res["decisions"] == 2 + 4
    s = res["summary"]
    assert R.finite(s)
    for m in [s["overall"], *s["by_mount"].values(), *s["by_task_length"].values()]:
        assert m["sr"] == m["isr"] == m["csr"] == m["cgt"] == m["tar"] == 1.0, m
    assert set(s["by_mount"]) == {"head", "mast"} and s["overall"]["tasks"] == 6
    assert set(s["by_task_length"]) <= {"2", "3", "4"}
    assert sum(v["tasks"] for v in s["by_task_length"].values()) == 6
    assert res["expert_recorded"]["sr"] == 1.0
    rows = res["per_episode"]
    assert all(r["subtask_ne"][i] is not None and r["subtask_gt"][i] is not None
               for r in rows for i in range(r["n_subtasks"]))
    assert len(res["files"]["videos"]) == 2 and len(res["files"]["maps"]) == 2  # one per mount
    md = open(os.path.join(out, "results.md")).read()
    assert "| CSR | CGT | TAR |" in md and "mount=mast" in md and "subtasks" in md


def test_long_horizon_needs_a_four_action_checkpoint(data, tmp_path, capsys):
    r3 = make_run(str(tmp_path / "run3"), data, num_actions=3)
    rc = runner.main(["--checkpoint", r3, "--data", data, "--split", "long_horizon", "--out", str(tmp_path / "x"),
                      "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "num_actions=3" in err and "4-action" in err, err
    rc, _ = run(["--agent", "oracle", "--data", data, "--split", "unseen", "--out", str(tmp_path / "x")])
    assert rc == 2 and not os.path.exists(tmp_path / "x")


def test_stop_baseline_is_the_stand_still_floor(data, tmp_path):
    """``--agent stop`` Stops at every decision: each subtask ends where the robot stands, so an
    episode takes exactly its number of subtasks in decisions, and with this dataset's 10-m
    success distance (every goal within it of the start) each of those Stops succeeds."""
    out = str(tmp_path / "stop")
    rc, _ = run(["--agent", "stop", "--data", data, "--split", "long_horizon", "--episodes", "3", "--batch", "3",
                 "--out", out, "--videos", "0", "--maps", "0"])
    assert rc == 0
    res = json.load(open(os.path.join(out, "results.json")))
    assert res["agent"] == "stop"
    for r in res["per_episode"]:
        assert r["action_counts"] == {"stop": r["n_subtasks"], "move forward": 0, "turn left": 0, "turn right": 0}, r
        assert r["decisions"] == r["n_subtasks"] and r["path_length"] < 0.05, r
    o = res["summary"]["overall"]
    assert o["sr"] == o["isr"] == 1.0 and o["action_share"]["stop"] == 1.0
