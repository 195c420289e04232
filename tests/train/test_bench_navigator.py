"""Smoke test of the navigator benchmark (small preset, CPU) and of the PyTorch baseline
having the JAX model's sizes."""

import json
import os

import jax
import numpy as np
import pytest
import torch  # noqa: F401,E402  (test extra: imported, never skipped)

from vln_jax.model import navigator
from vln_jax.model.flops import navigator_flops
from vln_jax.model.nn import count_params


def test_torch_baseline_has_the_jax_sizes():
    from bench import torch_navigator as tn

    for name in ("small", "paper"):
        cfg = navigator.preset(name)
        p = jax.eval_shape(lambda cfg=cfg: navigator.init(jax.random.key(0), cfg))
        counts = tn.value_counts(cfg)
        assert counts["bert"] == count_params(p["bert"]), name
        assert counts["resnet"] == count_params(p["resnet"]), name
        assert counts["depth"] == count_params(p["depth"]), name
        assert counts["total"] == count_params(p), name


# 2 episodes of 2 steps, small preset, tf32: the one-device train step of tests/test_scaling_bench.py's
# loss curve (global batch 2, --steps 2), so the JAX row's compile comes from the compilation cache
BATCH, STEPS = 2, 2


def test_benchmark_smoke_small_cpu(tmp_path, monkeypatch):
    """The GPU command's code path (one subprocess per row) at tiny sizes; torch.compile is
    left out here (minutes of C++ compiles on CPU)."""
    from bench import navigator as bench_nav

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # 2 shared cores: oversubscribed OpenMP crawls
    payload = bench_nav.main(["--preset", "small", "--batches", str(BATCH), "--steps", str(STEPS),
                              "--reps", "1", "--warmup", "1", "--impls", "jax,torch_eager",
                              "--budget-s", "600", "--out", str(tmp_path)])
    files = os.listdir(tmp_path)
    assert files == ["navigator_cpu.json"], files
    doc = json.load(open(tmp_path / files[0]))
    for key in ("device", "commit", "date", "config", "rows", "speedups"):
        assert key in doc, key
    rows = {r["impl"]: r for r in doc["rows"]}
    assert set(rows) == {"jax", "torch_eager"} and all(r["status"] == "ok" for r in rows.values())
    fl = navigator_flops(navigator.preset("small"), STEPS)["train"] * BATCH
    for r in rows.values():
        assert r["model_flops_per_iter"] == fl
        np.testing.assert_allclose(r["samples_per_s"], BATCH * STEPS * r["iter_per_s"], rtol=1e-9)
        np.testing.assert_allclose(r["tflops"], fl * r["iter_per_s"] / 1e12, rtol=1e-9)
        assert np.isfinite(r["loss"]) and 0.5 < r["loss"] < 2.0  # ~ln 3 at init
    assert rows["jax"]["xla_cost_flops"] > 0
    assert doc["speedups"][0]["batch"] == BATCH and "jax_over_torch_eager" in doc["speedups"][0]
    assert payload["rows"] == doc["rows"]


def test_torch_step_inputs_have_one_layout_every_step():
    """torch.compile guards on strides: if the first recurrent state had another layout than
    the states Step returns (it was the strided view lang[:, 0]), Step would compile twice.
    Recorded in eager mode: every call's (state, visual) strides equal the first call's."""
    from bench import torch_navigator as tn

    cfg = navigator.preset("small")
    model = tn.Navigator(cfg).eval()
    seen = []
    real = model.step.forward

    def record(state, visual, lang_kv, mask):
        seen.append((state.stride(), visual.stride(), state.shape))
        return real(state, visual, lang_kv, mask)

    model.step.forward = record
    for b in (1, 2):
        seen.clear()
        x = tn.synthetic_batch(cfg, b, 3, "cpu", channels_last=False)
        with torch.no_grad():
            model(x["ids"], x["lang_mask"], x["rgb"], x["depth"])
        assert len(seen) == 3 and all(s == seen[0] for s in seen), (b, seen)


def test_largest_batch_fit_from_measured_peaks():
    """'max' in --batches: a line through the JAX peaks of one precision (here session 21's
    H200 tf32 rows, 7.74 / 31.8 / 58.9 GiB at B = 2 / 16 / 32) and the memory limit give the
    largest multiple of 4 under 97% of it (B = 36 at a 74.8 GiB limit, an H100 at a 0.94 memory
    fraction: B = 40 is predicted at 72.6 GiB, just over); too few points, no limit or a flat
    line say why."""
    from bench.navigator import largest_batch_fit

    rows = [{"impl": "jax", "precision": "tf32", "status": "ok", "batch": b, "peak_gib": g, "bytes_limit_gib": 74.8}
            for b, g in ((2, 7.74), (16, 31.8), (32, 58.9))]
    rows += [{"impl": "torch_eager", "precision": "tf32", "status": "ok", "batch": 64, "peak_gib": 1.0},
             {"impl": "jax", "precision": "bf16", "status": "ok", "batch": 64, "peak_gib": 1.0},
             {"impl": "jax", "precision": "tf32", "status": "oom", "batch": 64}]
    fit = largest_batch_fit(rows, "tf32", None)
    slope, intercept = np.polyfit([2, 16, 32], [7.74, 31.8, 58.9], 1)
    expect = int((0.97 * 74.8 - intercept) // slope) // 4 * 4
    assert fit["status"] == "ok" and fit["batch"] == expect == 36 and fit["limit_gib"] == 74.8
    assert fit["predicted_peak_gib"] == pytest.approx(intercept + slope * 36) and fit["predicted_peak_gib"] < 0.97 * 74.8
    assert intercept + slope * 40 > 0.97 * 74.8
    assert largest_batch_fit(rows, "tf32", 131.0, multiple=8)["batch"] == int((0.97 * 131 - intercept) // slope) // 8 * 8
    assert "needs JAX peaks at >= 2 batches" in largest_batch_fit(rows[:1], "tf32", 80.0)["error"]
    no_limit = [{k: v for k, v in r.items() if k != "bytes_limit_gib"} for r in rows]
    assert "pass --memory-gib" in largest_batch_fit(no_limit, "tf32", None)["error"]
    flat = [dict(r, peak_gib=5.0) for r in rows[:3]]
    assert "does not grow" in largest_batch_fit(flat, "tf32", 80.0)["error"]


def test_max_batch_needs_two_numeric_batches(capsys):
    from bench import navigator as bench_nav

    with pytest.raises(SystemExit):
        bench_nav.main(["--batches", "16,max", "--out", "/nonexistent"])
    assert "at least two numeric batches" in capsys.readouterr().err


def test_max_rows_run_the_fitted_batch_and_step_down_once_on_oom(tmp_path, monkeypatch):
    """The 'max' plan with a stand-in for the rows (peak 4 + 2 GiB per episode, JAX OOM above
    batch 24): fitted B = 28 under a 64 GiB limit (29.0 at 97%), JAX does not fit, so every impl runs at 24."""
    from bench import navigator as bench_nav

    ran = []

    def fake_row(preset, impl, prec, batch, steps, reps, warmup, kind, scan_unroll=0):  # noqa: ANN001, ANN202
        ran.append((impl, batch))
        if impl == "jax" and batch > 24:
            return {"impl": impl, "precision": prec, "batch": batch, "steps": steps, "status": "oom"}
        return {"impl": impl, "precision": prec, "batch": batch, "steps": steps, "status": "ok",
                "iter_per_s": 10.0 / batch, "peak_gib": 4.0 + 2.0 * batch, "bytes_limit_gib": 64.0}

    monkeypatch.setattr(bench_nav, "run_row", fake_row)
    payload = bench_nav.main(["--preset", "small", "--batches", "2,8,max", "--impls", "jax,torch_eager",
                              "--in-process", "--out", str(tmp_path)])
    assert ran == [("jax", 2), ("torch_eager", 2), ("jax", 8), ("torch_eager", 8),
                   ("jax", 28), ("jax", 24), ("torch_eager", 24)]
    lb = json.load(open(tmp_path / "navigator_cpu.json"))["largest_batch"]["tf32"]
    assert lb["batch"] == 28 and lb["ran_batch"] == 24 and lb["measured_peak_gib"] == 52.0
    assert payload["largest_batch"]["tf32"] == lb


def test_isolated_jax_rows_preallocate_their_pool(monkeypatch):
    """An isolated JAX row's child preallocates its memory pool at the 0.94 fraction (grown on
    demand, the pool could not place B = 36's 59 GiB temp buffer on an H100, session 26); torch
    rows and a caller's own setting are left alone."""
    import argparse
    import subprocess

    from bench import navigator as bench_nav

    seen = {}

    def fake_run(cmd, env, **_):  # noqa: ANN001, ANN202
        seen[cmd[cmd.index("--_row") + 1].split(",")[0]] = env
        seen["scan_unroll"] = cmd[cmd.index("--scan-unroll") + 1]
        return subprocess.CompletedProcess(cmd, 0, stdout=bench_nav.ROW_TAG + '{"status": "ok"}', stderr="")

    monkeypatch.setattr(subprocess, "run", fake_run)
    monkeypatch.setenv("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # what main sets for the parent
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    args = argparse.Namespace(preset="small", steps=2, reps=1, warmup=0, scan_unroll=2)
    for impl in ("jax", "torch_eager"):
        assert bench_nav.run_row_isolated(args, impl, "tf32", 2, "cpu", None) == {"status": "ok"}
    assert seen["scan_unroll"] == "2", "the child row gets the parent's --scan-unroll"
    assert seen["jax"]["XLA_PYTHON_CLIENT_PREALLOCATE"] == "true"
    assert seen["jax"]["XLA_PYTHON_CLIENT_MEM_FRACTION"] == bench_nav.JAX_MEM_FRACTION == "0.94"
    assert seen["torch_eager"]["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    monkeypatch.setattr(bench_nav, "_PREALLOCATE_GIVEN", "false")  # the caller asked for growth
    bench_nav.run_row_isolated(args, "jax", "tf32", 2, "cpu", None)
    assert seen["jax"]["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
