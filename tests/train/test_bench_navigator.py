"""Smoke test of the navigator benchmark (small preset, CPU) and of the PyTorch baseline
having the JAX model's sizes."""

import json
import os

import jax
import numpy as np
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
