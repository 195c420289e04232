"""The scaling benchmark (bench/scaling.py) on CPU: the training part end to end with
--devices 1,2 (forced host devices, one subprocess per count), and the efficiency / table
arithmetic on hand-made rows. The generation part's code path is tested in
tests/data/test_multi_device.py (its bench run is a ~2-minute compile on CPU)."""

import json
import os
import subprocess
import sys

import pytest

from bench import scaling

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_train_smoke_writes_json_with_efficiency(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "experiments.benchmark", "scaling", "--devices", "1,2", "--parts", "train",
           "--preset", "small", "--train-batch", "1", "--steps", "2", "--reps", "2", "--warmup", "1",
           "--curve-iters", "2", "--out", str(tmp_path)]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    doc = json.load(open(tmp_path / "scaling_cpu.json"))
    assert doc["device"]["platform"] == "cpu" and doc["commit"] and doc["date"]
    assert doc["config"]["device_counts"] == [1, 2] and doc["targets"] == {"gen_efficiency": 0.9,
                                                                          "train_efficiency": 0.8}
    rows = {r["n"]: r for r in doc["rows"]}
    for n in (1, 2):
        r = rows[n]
        assert r["status"] == "ok", r.get("error")
        assert r["devices_seen"] == n and r["global_batch"] == n
        assert r["samples_per_s"] > 0 and r["samples_per_s_efficiency"] > 0
        assert r["curve"]["global_batch"] == 2 and len(r["curve"]["losses"]) == 2
    assert rows[1]["samples_per_s_efficiency"] == 1.0
    # equal global batch: the 2-device loss curve is the 1-device one up to summation order
    assert rows[2]["curve"]["max_abs_loss_diff_vs_1"] < 1e-4
    assert [t["efficiency"] for t in doc["table"]] == [rows[1]["samples_per_s_efficiency"],
                                                       rows[2]["samples_per_s_efficiency"]]
    assert "efficiency" in p.stdout and ">= 80%" in p.stdout


def test_efficiency_arithmetic():
    rows = [{"part": "gen", "n": 1, "status": "ok", "episodes_per_hour": 100.0, "attempts_per_hour": 200.0},
            {"part": "gen", "n": 4, "status": "ok", "episodes_per_hour": 360.0, "attempts_per_hour": 640.0},
            {"part": "gen", "n": 8, "status": "skipped"},
            {"part": "train", "n": 2, "status": "ok", "samples_per_s": 10.0}]
    scaling.efficiencies(rows, "gen", ("episodes_per_hour", "attempts_per_hour"))
    scaling.efficiencies(rows, "train", ("samples_per_s",))
    assert rows[1]["episodes_per_hour_efficiency"] == pytest.approx(0.9)
    assert rows[1]["attempts_per_hour_efficiency"] == pytest.approx(0.8)
    assert rows[3]["samples_per_s_efficiency"] is None  # no one-device row
    t = scaling.table(rows)
    assert [x["meets_target"] for x in t] == [True, True, None, None]


def test_child_env():
    e = scaling.child_env(2, "cpu")
    assert e["NCCL_NVLS_ENABLE"] == "0" and "--xla_force_host_platform_device_count=2" in e["XLA_FLAGS"]
    old = os.environ.get("CUDA_VISIBLE_DEVICES")
    try:
        os.environ["CUDA_VISIBLE_DEVICES"] = "3,5,6"
        g = scaling.child_env(2, "gpu")
        assert g["CUDA_VISIBLE_DEVICES"] == "3,5" and g["NCCL_NVLS_ENABLE"] == "0"
    finally:
        if old is None:
            os.environ.pop("CUDA_VISIBLE_DEVICES", None)
        else:
            os.environ["CUDA_VISIBLE_DEVICES"] = old


def test_bad_flags():
    with pytest.raises(SystemExit):
        scaling.parse(["--devices", "1,x"])
    with pytest.raises(SystemExit):
        scaling.parse(["--parts", "gen,foo"])
