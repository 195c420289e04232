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
