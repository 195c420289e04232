"""The evaluation benchmark's code path (``python -m experiments.benchmark eval``) on CPU at tiny
sizes: small navigator, 16x16 camera, batch 2, 2 decisions, standing policy; the JSON row has
the whole-rollout time, the model / physics / render split and the episodes/s it implies;
with --skip-whole only the parts."""

import json
import os

import numpy as np

from experiments import benchmark

ARGS = ["eval", "--preset", "small", "--navigator", "small", "--res", "16", "--batches", "2", "--decisions", "2",
        "--houses", "2", "--reps", "1", "--policy", "standing", "--scene.max_rooms", "4",
        "--nav.geodesic.grid_size", "128"]


def test_eval_benchmark_smoke_cpu(tmp_path):
    benchmark.main([*ARGS, "--out", str(tmp_path)])
    files = os.listdir(tmp_path)
    assert files == ["eval_cpu.json"], files
    doc = json.load(open(tmp_path / files[0]))
    for key in ("device", "commit", "date", "config", "navigator", "rows"):
        assert key in doc, key
    (row,) = doc["rows"]
    assert row["status"] == "ok", row
    for k in ("whole_s", "model_s", "physics_s", "render_s", "language_s", "episodes_per_s",
              "model_tflop_per_s", "language_tflop_per_s"):
        assert np.isfinite(row[k]) and row[k] > 0, k
    np.testing.assert_allclose(sum(row["split"].values()), 1.0, rtol=1e-9)
    assert row["budget_decisions"] == 3200 // 20
    # episodes/s of a rollout that always runs the full budget
    want = 2 / (row["s_per_decision"] * row["budget_decisions"] + row["language_s"])
    np.testing.assert_allclose(row["episodes_per_s"], want, rtol=1e-9)
    assert doc["navigator"]["lxrt_layers"] == 2

    # --skip-whole (a short GPU call): the same parts (compiled programs from the cache), no whole
    # rollout, and s_per_decision is their sum
    parts_dir = tmp_path / "parts"
    benchmark.main([*ARGS, "--out", str(parts_dir), "--skip-whole"])
    (p,) = json.load(open(parts_dir / "eval_cpu.json"))["rows"]
    assert p["status"] == "ok" and "whole_s" not in p and "overhead_frac" not in p, p
    np.testing.assert_allclose(p["s_per_decision"], p["model_s"] + p["physics_s"] + p["render_s"], rtol=1e-12)
    assert "sum of the parts" in p["s_per_decision_from"]


def test_model_flops_and_rates():
    """The FLOPs the benchmark divides by its times equal the matmul + conv FLOPs of what it times,
    counted from the jaxpr (``flops.jaxpr_flops``, scans times their length) of the closed-loop
    navigator agent's ``act`` (one decision: ResNet + depth CNN, one LXRT step that projects the
    language keys / values itself, head) and ``init`` (BERT), small preset; the paper preset's
    ResNet-18 at 224 x 224 is 3.6 GFLOP. Rates: B x FLOPs / time, against the fp32 peak only in
    float32 on a known GPU."""
    import types

    import jax
    import jax.numpy as jnp

    from bench import eval as bench_eval
    from vln_jax.eval import closed_loop as cl
    from vln_jax.model import flops as F
    from vln_jax.model import navigator

    ncfg = navigator.preset("small")
    vc, lc = ncfg.vision, ncfg.language
    params = navigator.init(jax.random.key(0), ncfg)
    agent = cl.navigator_agent(ncfg, False)
    frame = types.SimpleNamespace(rgb=jnp.zeros((vc.image_height, vc.image_width, 3), jnp.uint8),
                                  depth=jnp.ones((vc.depth_height, vc.depth_width), jnp.float32))
    carry = (jnp.zeros(lc.hidden_size), jnp.zeros((lc.max_len, lc.hidden_size)), jnp.ones(lc.max_len, bool),
             jnp.int32(ncfg.num_actions))  # (state, language, mask, previous action: none)
    ep = types.SimpleNamespace(ids=jnp.zeros(lc.max_len, jnp.int32), lang_mask=jnp.ones(lc.max_len, bool))
    f = bench_eval.model_flops(ncfg)
    state = types.SimpleNamespace(frame=frame)
    assert F.jaxpr_flops(lambda p, c: agent.act(p, c, state, jax.random.key(0))[1], params, carry) == f["model"]
    assert F.jaxpr_flops(lambda p: agent.init(p, ep)[1], params) == f["language"]
    assert 3.5e9 < F.resnet_flops(navigator.preset("paper").vision) < 3.8e9  # ResNet-18, 2 x 1.8 GMAC

    row = {"batch": 4, "model_s": 0.5, "language_s": 0.25}
    h100 = {"device_kind": "NVIDIA H100 80GB HBM3"}
    bench_eval.add_flop_rates(row, {"model": 10**12, "language": 10**11}, h100, "float32")
    np.testing.assert_allclose(row["model_tflop_per_s"], 8.0)
    np.testing.assert_allclose(row["language_tflop_per_s"], 1.6)
    np.testing.assert_allclose(row["model_fp32_peak_frac"], 8e12 / 67e12)
    assert row["model_gflop_per_episode"] == 1000.0
    bench_eval.add_flop_rates(row, {"model": 10**12, "language": 10**11}, h100, "bfloat16")
    assert row["model_fp32_peak_frac"] is None
    bench_eval.add_flop_rates(row, {"model": 10**12, "language": 10**11}, {"device_kind": "cpu"}, "float32")
    assert row["language_fp32_peak_frac"] is None
