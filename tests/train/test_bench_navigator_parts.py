"""The per-part navigator benchmark: FLOP split, table arithmetic, and each implementation's
parts running on both implementations (small preset, CPU)."""

import pytest
import torch  # noqa: F401  (test extra: imported, never skipped)

from bench import navigator_parts as parts
from vln_jax.model import navigator
from vln_jax.model.flops import navigator_flops


@pytest.mark.parametrize("name", ["small", "paper"])
def test_part_flops_add_up_to_the_navigator_forward(name):
    cfg = navigator.preset(name)
    f = parts.part_flops(cfg, batch=3, steps=7)
    assert set(f) == set(parts.PARTS) and min(f.values()) > 0
    assert sum(f.values()) == 3 * navigator_flops(cfg, 7)["forward"]


def test_shares_mfu_and_speedups():
    cfg = navigator.preset("small")
    rows = [{"impl": i, "part": p, "mode": m, "s": s, "status": "ok"}
            for i, scale in (("jax", 1.0), ("torch_eager", 3.0))
            for p, s0 in zip(parts.PARTS, (0.5, 0.2, 0.3), strict=True)
            for m, s in (("forward", s0 * scale), ("forward+backward", 3 * s0 * scale))]
    rows.append({"impl": "torch_compile", "status": "timeout", "error": "killed after 9 s"})
    parts.finish_rows(rows, cfg, 2, 4, peak=1e12)
    ok = [r for r in rows if "s" in r]
    for impl in ("jax", "torch_eager"):
        for mode in ("forward", "forward+backward"):
            share = sum(r["share"] for r in ok if r["impl"] == impl and r["mode"] == mode)
            assert share == pytest.approx(1.0)
    fl = parts.part_flops(cfg, 2, 4)
    v = next(r for r in ok if r["impl"] == "jax" and r["part"] == "vision" and r["mode"] == "forward+backward")
    assert v["gflop"] == pytest.approx(3 * fl["vision"] / 1e9)
    assert v["mfu"] == pytest.approx(3 * fl["vision"] / 1.5 / 1e12)
    sp = parts.speedups(rows)
    assert len(sp) == 6 and all(s["jax_over_torch_eager"] == pytest.approx(3.0) for s in sp)
    assert all("jax_over_torch_compile" not in s for s in sp)


def test_each_implementation_times_every_part(monkeypatch):
    """The GPU call's code at tiny sizes: torch eager runs all 3 parts x 2 modes; JAX the
    language part (its driver loop is the same for every part; each JAX part is a navigator
    function the model tests cover, the recurrent one ``navigator.scan_steps`` itself)."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    for impl, names in (("torch_eager", parts.PARTS), ("jax", ("language",))):
        rows = parts.run_impl("small", impl, batch=1, steps=2, precision="fp32", reps=1,
                              warmup=1, names=names)
        assert [(r["part"], r["mode"]) for r in rows] == [
            (p, m) for p in names for m in ("forward", "forward+backward")], impl
        assert all(r["impl"] == impl and r["s"] > 0 and r["compile_s"] > 0 for r in rows)


def test_bad_arguments_are_named(capsys):
    for argv, msg in ((["--impls", "jax,tensorflow"], "--impls 'tensorflow': accepted"),
                      (["--batch", "0"], "--batch, --steps and --reps must be >= 1"),
                      (["--parts", "vision,optimiser"], "--parts 'optimiser': accepted")):
        with pytest.raises(SystemExit):
            parts.main(argv)
        assert msg in capsys.readouterr().err


def test_a_timed_out_implementation_is_written_and_reported(tmp_path, capsys):
    """A child killed by --timeout-s still leaves the JSON and a named status line (session 24:
    the vision timing on an H100 died in print_table with no rows and wrote nothing)."""
    import json

    res = parts.main(["--preset", "small", "--batch", "1", "--steps", "2", "--impls", "jax",
                      "--parts", "vision", "--timeout-s", "0.01", "--out", str(tmp_path)])
    assert [r["status"] for r in res["rows"]] == ["timeout"]
    (f,) = tmp_path.glob("navigator_parts_*.json")
    assert json.loads(f.read_text())["rows"][0]["status"] == "timeout"
    assert "jax: timeout: killed after" in capsys.readouterr().out


def test_conv_layout_probe_counts_dim_labels_and_top_level_copies():
    from bench.conv_layout_probe import summarise

    hlo = "\n".join([
        "HloModule m", "",
        "%fused (p: f32[2,3]) -> f32[3,2] {",
        "  %t = f32[3,2]{1,0} transpose(f32[2,3]{1,0} %p), dimensions={1,0}", "}", "",
        "ENTRY %main (a: f32[4,8,8,3]) -> f32[4,16,8,8] {",
        '  %c = (f32[4,16,8,8]{3,2,1,0}, u8[0]{0}) custom-call(f32[4,8,8,3]{3,2,1,0} %a), '
        'dim_labels=b01f_01io->bf01, custom_call_target="__cudnn$convForward"',
        "  %k = f32[4]{0} copy(f32[4]{0} %y)",
        '  ROOT %f = f32[4]{0} fusion(%k), kind=kLoop, calls=%fused, '
        'metadata={op_name="jit(f)/transpose(jvp())/conv_general_dilated"}', "}"])
    s = summarise(hlo)
    assert s["cudnn_convs"] == {"__cudnn$convForward": 1}
    assert s["conv_dim_labels"] == {"b01f_01io->bf01": 1}
    assert s["conv_output_layouts"] == {"3,2,1,0": 1}
    assert (s["transposes_top_level"], s["transposes"], s["copies_top_level"]) == (0, 1, 1)


def _chrome_trace():
    """A hand-written Chrome trace with both profilers' conventions (times in us):
    JAX / XProf (no ``cat``; kernels on the ``Stream`` threads of a ``/device:GPU`` process, an
    ``XLA Ops`` line repeating them, host threads) and PyTorch / Kineto (``cat`` kernel /
    gpu_memcpy, a ``gpu_user_annotation`` spanning kernels on their stream, ``cpu_op`` events
    whose ``External id`` names the kernel's op)."""
    def meta(kind, pid, name, tid=None):
        e = {"ph": "M", "name": kind, "pid": pid, "args": {"name": name}}
        return e if tid is None else {**e, "tid": tid}

    def x(name, ts, dur, pid, tid, **kw):
        return {"ph": "X", "name": name, "ts": ts, "dur": dur, "pid": pid, "tid": tid, **kw}

    return {"displayTimeUnit": "ns", "traceEvents": [
        meta("process_name", 1, "/device:GPU:0"), meta("process_name", 2, "/host:CPU"),
        meta("thread_name", 1, "Stream #7(Compute)", 7), meta("thread_name", 1, "Stream #9(Compute)", 9),
        meta("thread_name", 1, "XLA Ops", 100), meta("thread_name", 2, "python", 5),
        # JAX stream kernels: [0, 10] and [20, 30] on stream 7, [15, 35] on stream 9, + 5
        x("sm90_xmma_fprop_implicit_gemm_tf32f32_tf32f32_f32_nhwckrsc_nhwc", 0, 10, 1, 7,
          args={"hlo_op": "cudnn-conv.1"}),
        x("loop_add_fusion", 15, 20, 1, 9, args={"hlo_op": "fusion.3"}),
        x("sm90_xmma_fprop_implicit_gemm_tf32f32_tf32f32_f32_nhwckrsc_nhwc", 20, 10, 1, 7,
          args={"hlo_op": "cudnn-conv.1"}),
        x("input_reduce_fusion", 100, 5, 1, 7),
        x("cudnn-conv.1", 0, 10, 1, 100), x("fusion.3", 15, 20, 1, 100),  # derived: not counted
        x("PjitFunction(f)", 0, 200, 2, 5),  # host: not counted
        # Kineto: pid 0 with a device-ish name only through cat
        meta("process_name", 0, "GPU 0"), meta("thread_name", 0, "stream 7 ", 77),
        x("ProfilerStep#1", 200, 100, 0, 77, cat="gpu_user_annotation"),
        x("void at::native::vectorized_elementwise_kernel<4, at::native::CUDAFunctor_add<float>>",
          200, 4, 0, 77, cat="kernel", args={"External id": 42}),
        x("Memcpy DtoD (Device -> Device)", 210, 6, 0, 77, cat="gpu_memcpy"),
        x("nvjet_tst_128x256_64x4_2x1_v_bz_coopB_TNT", 220, 40, 0, 77, cat="kernel",
          args={"External id": 43}),
        x("aten::add", 190, 5, 3, 3, cat="cpu_op", args={"External id": 42}),
        x("aten::mm", 195, 5, 3, 3, cat="cpu_op", args={"External id": 43}),
        x("cudaLaunchKernel", 191, 2, 3, 3, cat="cuda_runtime"),
        {"ph": "i", "name": "marker", "ts": 0, "pid": 1, "tid": 7},
    ]}


def test_kernel_trace_sums_and_categories_of_a_hand_written_trace():
    from bench import kernel_trace as kt

    trace = _chrome_trace()
    ev = kt.device_events(trace)
    assert sorted(e["name"][:12] for e in ev) == sorted(
        ["sm90_xmma_fp", "loop_add_fus", "sm90_xmma_fp", "input_reduce", "void at::nat",
         "Memcpy DtoD ", "nvjet_tst_12"])
    assert kt.device_events(trace["traceEvents"]) == ev  # bare-list form
    s = kt.summarise(trace, reps=2, wall_s=1e-3, top=3)
    # kernels 10 + 20 + 10 + 5 (JAX) + 4 + 6 + 40 (torch) = 95 us over 2 reps
    assert s["kernel_ms"] == pytest.approx(95 / 2 / 1e3)
    # union: [0, 10] + [15, 35] + [100, 105] + [200, 204] + [210, 216] + [220, 260]
    assert s["busy_ms"] == pytest.approx((10 + 20 + 5 + 4 + 6 + 40) / 2 / 1e3)
    assert s["span_ms"] == pytest.approx(260 / 2 / 1e3)
    assert s["wall_ms"] == pytest.approx(0.5) and s["gap_ms"] == pytest.approx(0.5 - 0.0425)
    assert s["kernels_per_rep"] == 3.5 and s["distinct_kernels"] == 6
    c = s["categories"]
    assert set(c) == set(kt.CATEGORIES)
    assert (c["conv"]["ms"], c["conv"]["calls"]) == (pytest.approx(0.01), 1.0)
    assert c["gemm"]["ms"] == pytest.approx(0.02)
    assert c["elementwise/fusion"]["ms"] == pytest.approx(0.012)  # 20 (XLA) + 4 (torch)
    assert c["reduction"]["ms"] == pytest.approx(0.0025)
    assert c["transpose/copy"]["ms"] == pytest.approx(0.003)
    assert c["other"]["calls"] == 0
    assert sum(v["share"] for v in c.values()) == pytest.approx(1.0)
    # largest first, ties (the add fusion's 20 us, the conv's 2 x 10) by name
    assert [r["category"] for r in s["top"]] == ["gemm", "elementwise/fusion", "conv"]
    assert [(r["ms"], r["calls"], r["op"]) for r in s["top"]] == [
        (pytest.approx(0.02), 0.5, "aten::mm"), (pytest.approx(0.01), 0.5, "fusion.3"),
        (pytest.approx(0.01), 1.0, "cudnn-conv.1")]
    assert s["top"][0]["share"] == pytest.approx(40 / 95)
    assert s["note"] == "" and "/device:GPU:0 / Stream #7(Compute)" in s["tracks"]
    assert "nvjet_tst" in kt.format_summary(s, "t")
    empty = kt.summarise({"traceEvents": trace["traceEvents"][5:6]}, reps=1)
    assert empty["kernels_per_rep"] == 0 and empty["busy_ms"] == 0 and "no device kernels" in empty["note"]
    with pytest.raises(ValueError):
        kt.summarise(trace, reps=0)


@pytest.mark.parametrize("name, cat", [
    ("sm90_xmma_fprop_implicit_gemm_indexed_tf32f32_tf32f32_f32_nhwckrsc_nhwc_tilesize", "conv"),
    ("sm80_xmma_wgrad_implicit_gemm_tf32f32", "conv"),
    ("void cudnn::engines_precompiled::nchwToNhwcKernel<float, float, float, false, true>", "transpose/copy"),
    ("void cudnn::bn_fw_tr_1C11_kernel_NCHW<float, float, int, 512, true, 1>", "reduction"),
    ("void implicit_convolve_sgemm<float, float, 128, 5, 5, 3, 3, 3, 1>", "conv"),
    ("cutlass3x_sm90_tensorop_s64x128x8tf32gemm_f32_f32", "gemm"),
    ("nvjet_tst_64x8_64x16_4x1_v_bz_TNN", "gemm"), ("ampere_sgemm_128x64_tn", "gemm"),
    ("gemm_fusion_dot_12", "gemm"), ("loop_convert_fusion_3", "elementwise/fusion"),
    ("loop_transpose_fusion", "transpose/copy"), ("input_reduce_fusion_1", "reduction"),
    ("loop_dynamic_update_slice_fusion", "transpose/copy"), ("wrapped_exponential", "elementwise/fusion"),
    ("void at::native::vectorized_layer_norm_kernel<float, float>", "reduction"),
    ("void at::native::reduce_kernel<512, 1, at::native::ReduceOp<float>>", "reduction"),
    ("void at::native::elementwise_kernel<128, 2, direct_copy_kernel_cuda>", "transpose/copy"),
    ("triton_poi_fused__native_batch_norm_legit_functional_convolution_relu_1", "elementwise/fusion"),
    ("triton_red_fused_sum_2", "reduction"), ("triton_per_fused_native_layer_norm_0", "reduction"),
    ("triton_tem_fused_mm_4", "gemm"), ("MemcpyD2D", "transpose/copy"), ("mystery_kernel", "other"),
])
def test_kernel_categories(name, cat):
    from bench.kernel_trace import categorise

    assert categorise(name) == cat


def test_profile_on_cpu_writes_a_small_summary_and_no_traces(tmp_path, capsys):
    """``--profile`` end to end (child process, JAX language part, tiny shapes): on the CPU the
    trace has no device kernels; the summary says so, the raw traces are deleted, and the
    results JSON holds the category table."""
    import json

    prof = tmp_path / "prof"
    res = parts.main(["--preset", "small", "--batch", "1", "--steps", "2", "--impls", "jax",
                      "--parts", "language", "--reps", "1", "--warmup", "1", "--profile", str(prof),
                      "--profile-reps", "1", "--out", str(tmp_path)])
    assert [r["status"] for r in res["rows"]] == ["ok", "ok"]
    assert sorted(p.name for p in prof.iterdir()) == ["kernels_jax.json"]  # raw_jax/ deleted
    doc = json.loads((prof / "kernels_jax.json").read_text())
    assert doc["config"]["profile_reps"] == 1
    assert [(s["part"], s["mode"]) for s in doc["summaries"]] == [
        ("language", "forward"), ("language", "forward+backward")]
    for s in doc["summaries"]:
        assert s["kernels_per_rep"] == 0 and s["wall_ms"] > 0 and s["timed_ms"] > 0
        assert "no device kernels" in s["note"]
    assert res["profile"]["files"] == [str(prof / "kernels_jax.json")]
    cats = {(r["mode"], r["category"]): r["jax"] for r in res["profile"]["categories_ms_per_rep"]}
    assert cats[("forward", "kernel")] == 0 and cats[("forward", "wall")] > 0
    out = capsys.readouterr().out
    assert "kernels: jax language forward" in out and "device ms per rep by kernel category" in out


def test_a_profiled_child_killed_by_the_timeout_leaves_no_traces(tmp_path, capsys):
    prof = tmp_path / "prof"
    (prof / "raw_jax").mkdir(parents=True)  # as a child killed mid-trace leaves it
    (prof / "kernels_jax.json").write_text("{}")  # an earlier run's: not this one's
    res = parts.main(["--preset", "small", "--batch", "1", "--steps", "2", "--impls", "jax",
                      "--parts", "vision", "--timeout-s", "0.01", "--out", str(tmp_path),
                      "--profile", str(prof)])
    assert [r["status"] for r in res["rows"]] == ["timeout"]
    assert list(prof.iterdir()) == [] and res["profile"]["files"] == []
    assert "jax: no kernel summary written" in capsys.readouterr().out
