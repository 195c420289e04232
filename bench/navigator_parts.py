"""Where a navigator training iteration spends its time: each part alone, JAX vs PyTorch.

    python -m experiments.benchmark navigator_parts [--preset paper|small] [--batch 32]
        [--steps 64] [--precision tf32|fp32|bf16] [--impls jax,torch_eager,torch_compile]
        [--parts vision,language,recurrent] [--reps 5] [--warmup 2] [--timeout-s S]
        [--out bench/results] [--profile DIR [--profile-reps 3] [--top 20] [--keep-traces]]

``experiments.benchmark navigator`` times the whole step; this splits it into the three parts of
``vln_jax.model.flops.navigator_flops`` and times the forward and forward + backward of each on
its own, at the navigator benchmark's shapes and precision settings:

- ``vision``: ResNet-18 + depth CNN + visual projection / LayerNorm over all B*T frames
  (``navigator.visual_tokens``; ``torch_navigator.Vision``), gradients for the parameters only
  (the frames are data);
- ``language``: BERT over the B padded instructions (``navigator.encode_language``;
  ``torch_navigator.Bert``);
- ``recurrent``: the language key / value projection once, then T LXRT steps carrying the
  state (``navigator.scan_steps``, what ``navigator.apply`` runs; the Python loop over
  ``torch_navigator.Step``),
  gradients for the parameters, the language tokens and the visual tokens (as in training).

The loss of each part is the sum of its outputs (so the backward pass starts from ones), which
costs nothing next to the part. The optimiser update and the masked cross-entropy are left out.
Per row: milliseconds (median of ``--reps``), analytic model FLOPs of the part (train = 3 x
forward), achieved TFLOP/s and MFU against the dense peak of the precision, and for JAX the
compile time. Each implementation runs in its own subprocess (no memory pool or compiled graph of another
implementation beside it). JSON, rewritten after each implementation:
``bench/results/navigator_parts_<device>.json``; the table gives each part's share of the sum
and JAX's speed-up over each PyTorch variant per part.

``--profile DIR``: after each part's timed reps, ``--profile-reps`` more run under the
framework's profiler (``jax.profiler.trace(..., create_perfetto_trace=True)``;
``torch.profiler.profile(activities=[CPU, CUDA])`` + ``export_chrome_trace``) and
``bench.kernel_trace`` summarises the trace's device kernels, the same way for both: per rep,
the wall time (under the profiler), device busy time (union of the kernels), the gap between
them (launch overhead / host), the split by category (conv / gemm / transpose-copy / reduction /
elementwise-fusion / other) and the ``--top`` kernels (ms, share of device time, calls, the HLO
or aten op). Printed per part and mode, then one table of every category's ms per
implementation. Written: ``DIR/kernels_<impl>.json`` (one small file per implementation,
rewritten after each part and mode, so a child killed by ``--timeout-s`` -- the profile reps
count inside it -- keeps what it finished) and a ``profile`` entry (the category table) in the
results JSON. The raw traces (``DIR/raw_<impl>/``, tens of MB) are deleted unless
``--keep-traces``. On the CPU there are no device kernels: the summaries say so in ``note``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np

PARTS = ("vision", "language", "recurrent")
IMPLS = ("jax", "torch_eager", "torch_compile")
ROW_TAG = "NAVIGATOR_PARTS_ROWS "
COLS = ("impl", "part", "mode", "ms", "share", "gflop", "tflops", "mfu", "compile_s")


def part_flops(cfg: Any, batch: int, steps: int) -> dict[str, int]:
    """Forward FLOPs of each part for the batch (``flops.navigator_flops``, times B)."""
    from vln_jax.model import flops as flops_mod

    f = flops_mod.navigator_flops(cfg, steps)
    vc, h = cfg.vision, cfg.language.hidden_size
    proj = steps * 2 * (vc.rgb_dim + vc.depth_dim) * h  # counted in "fusion", run in vision
    return {"vision": batch * (f["resnet"] + f["depth"] + proj),
            "language": batch * f["language"], "recurrent": batch * (f["fusion"] - proj)}


def _time(fn: Any, sync: Any, reps: int, warmup: int) -> tuple[float, float]:
    """(first call s, median s of ``reps`` after ``warmup`` calls) of ``fn()``; ``sync(out)``
    waits for the device."""
    t0 = time.perf_counter()
    sync(fn())
    first = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        sync(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        sync(fn())
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


class Profile:
    """``--profile``: the profiled reps' summaries of one implementation, written to
    ``DIR/kernels_<impl>.json`` after each part and mode; raw traces under ``DIR/raw_<impl>``."""

    def __init__(self, out_dir: str, impl: str, reps: int = 3, top: int = 20,
                 keep_traces: bool = False, meta: dict[str, Any] | None = None):
        self.out_dir, self.impl, self.reps, self.top = out_dir, impl, reps, top
        self.keep_traces, self.meta = keep_traces, dict(meta or {})
        self.path = kernels_path(out_dir, impl)
        self.raw = os.path.join(out_dir, f"raw_{impl}")
        self.summaries: list[dict[str, Any]] = []

    def raw_path(self, part: str, mode: str, suffix: str = "") -> str:
        os.makedirs(self.raw, exist_ok=True)
        return os.path.join(self.raw, f"{part}_{mode.replace('+', '_')}{suffix}")

    def add(self, part: str, mode: str, trace: Any, wall_s: float, timed_s: float) -> dict[str, Any]:
        from bench import kernel_trace
        from vln_jax.data.shards import write_json  # atomic: temp file + rename

        s = {"impl": self.impl, "part": part, "mode": mode, "timed_ms": 1e3 * timed_s,
             **kernel_trace.summarise(trace, self.reps, wall_s=wall_s, top=self.top)}
        self.summaries.append(s)
        write_json(self.path, {"impl": self.impl, **self.meta, "summaries": self.summaries})
        return s


def kernels_path(out_dir: str, impl: str) -> str:
    return os.path.join(out_dir, f"kernels_{impl}.json")


def _profile_jax(prof: Profile, part: str, mode: str, fn: Any, timed_s: float) -> None:
    """``prof.reps`` calls of ``fn()`` under ``jax.profiler.trace``, summarised."""
    import shutil

    import jax

    from bench import kernel_trace

    d = prof.raw_path(part, mode)
    with jax.profiler.trace(d, create_perfetto_trace=True):
        t0 = time.perf_counter()
        for _ in range(prof.reps):
            jax.block_until_ready(fn())
        wall = time.perf_counter() - t0
    prof.add(part, mode, kernel_trace.load_trace(kernel_trace.find_jax_trace(d)), wall, timed_s)
    if not prof.keep_traces:
        shutil.rmtree(d, ignore_errors=True)


def _profile_torch(prof: Profile, part: str, mode: str, fn: Any, sync: Any, cuda: bool,
                   timed_s: float) -> None:
    """``prof.reps`` calls of ``fn()`` under ``torch.profiler.profile``, summarised from its
    Chrome trace."""
    from torch.profiler import ProfilerActivity, profile

    from bench import kernel_trace

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=acts) as p:
        t0 = time.perf_counter()
        for _ in range(prof.reps):
            sync(fn())
        wall = time.perf_counter() - t0
    path = prof.raw_path(part, mode, ".json")
    p.export_chrome_trace(path)
    prof.add(part, mode, kernel_trace.load_trace(path), wall, timed_s)
    if not prof.keep_traces:
        os.remove(path)


# ------------------------------------------------------------------------------------ JAX


def jax_parts(cfg: Any, batch: int, steps: int, precision: str, reps: int, warmup: int,
              names: tuple[str, ...] = PARTS, prof: Profile | None = None) -> list[dict[str, Any]]:
    import jax

    from bench.navigator import JAX_PRECISION

    with jax.default_matmul_precision(JAX_PRECISION[precision]):
        return _jax_parts(cfg, batch, steps, precision, reps, warmup, names, prof)


def _jax_parts(cfg: Any, batch: int, steps: int, precision: str, reps: int, warmup: int,
               names: tuple[str, ...], prof: Profile | None) -> list[dict[str, Any]]:
    import dataclasses

    import jax
    import jax.numpy as jnp

    from vln_jax.model import navigator

    if precision == "bf16":
        cfg = dataclasses.replace(cfg, compute_dtype="bfloat16")
    lc, vc = cfg.language, cfg.vision
    k = jax.random.split(jax.random.key(0), 6)
    params = navigator.init(k[0], cfg)
    n, L, H = batch * steps, lc.max_len, lc.hidden_size
    rgb = jax.random.normal(k[1], (n, vc.image_height, vc.image_width, 3), jnp.float32)  # [B*T, h, w, 3]
    depth = jax.random.normal(k[2], (n, vc.depth_height, vc.depth_width, 1), jnp.float32)
    n_tok = np.random.default_rng(0).integers(5, L + 1, batch)
    mask = jnp.asarray(np.arange(L)[None] < n_tok[:, None])  # [B, L]
    ids = jnp.where(mask, jax.random.randint(k[3], (batch, L), 5, lc.vocab_size), 0)  # [B, L]
    lang = jax.random.normal(k[4], (batch, L, H), jnp.float32)  # [B, L, H]
    vis = jax.random.normal(k[5], (batch, steps, H), jnp.float32)  # [B, T, H]

    def vision(p):  # -> [B*T, H], with the visual dropout of training (as torch's train mode)
        return navigator.visual_tokens(navigator.compute_params(p, cfg), rgb, depth, cfg,
                                       deterministic=False, key=k[5])

    def language(p):  # -> [B, L, H]
        p = navigator.compute_params(p, cfg)
        return jax.vmap(lambda i, m: navigator.encode_language(p, i, m, cfg))(ids, mask)

    def recurrent(p, lang, vis):  # -> logits [B, T, A]
        p = navigator.compute_params(p, cfg)
        return jax.vmap(lambda lg, m, v: navigator.scan_steps(p, lg, m, v).logits)(lang, mask, vis)

    fns = {"vision": (vision, (params,), (0,)), "language": (language, (params,), (0,)),
           "recurrent": (recurrent, (params, lang, vis), (0, 1, 2))}
    rows = []
    for part in names:
        f, args, argnums = fns[part]
        def total(*a, f=f):
            return jnp.sum(f(*a).astype(jnp.float32))

        for mode, prog in (("forward", jax.jit(f)),
                           ("forward+backward", jax.jit(jax.grad(total, argnums=argnums)))):
            t0 = time.perf_counter()
            compiled = prog.lower(*args).compile()
            compile_s = time.perf_counter() - t0
            _, s = _time(lambda c=compiled: c(*args), jax.block_until_ready, reps, warmup)
            rows.append({"impl": "jax", "part": part, "mode": mode, "s": s, "compile_s": compile_s})
            if prof is not None:
                _profile_jax(prof, part, mode, lambda c=compiled: c(*args), s)
            del compiled
    return rows


# ------------------------------------------------------------------------------------ torch


def torch_parts(cfg: Any, batch: int, steps: int, precision: str, reps: int, warmup: int,
                compiled: bool, names: tuple[str, ...] = PARTS,
                prof: Profile | None = None) -> list[dict[str, Any]]:
    import torch

    from bench import torch_navigator as tn

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    tf32 = precision in ("tf32", "bf16")
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32
    torch.backends.cudnn.benchmark = True
    cl = dev == "cuda"
    torch.manual_seed(0)
    model = tn.Navigator(cfg).to(dev)
    if cl:
        model.vision.to(memory_format=torch.channels_last)
    model.train()
    if compiled:
        model.bert = torch.compile(model.bert)
        model.vision = torch.compile(model.vision)
        model.step = torch.compile(model.step)
    b = tn.synthetic_batch(cfg, batch, steps, dev, channels_last=cl)
    H = cfg.language.hidden_size
    g = torch.Generator(device=dev).manual_seed(1)
    lang0 = torch.randn(batch, cfg.language.max_len, H, generator=g, device=dev)  # [B, L, H]
    vis0 = torch.randn(batch, steps, H, generator=g, device=dev)  # [B, T, H]
    rgb, depth = b["rgb"].flatten(0, 1), b["depth"].flatten(0, 1)  # [B*T, C, h, w]
    dev_type = torch.device(dev).type

    def vision():
        return model.vision(rgb, depth)

    def language():
        return model.bert(b["ids"], b["lang_mask"])

    def recurrent(lang, vis):
        kv = model.step.language_kv(lang)
        state, out = tn._dense(lang[:, 0]), []
        for i in range(steps):
            state, logits = model.step(state, vis[:, i], kv, b["lang_mask"])
            out.append(logits)
        return torch.stack(out, dim=1)

    def run(part: str, backward: bool) -> torch.Tensor:
        model.zero_grad(set_to_none=True)
        with torch.set_grad_enabled(backward), torch.autocast(dev_type, dtype=torch.bfloat16,
                                                              enabled=precision == "bf16"):
            if part == "recurrent":
                lang = lang0.detach().requires_grad_(backward)
                vis = vis0.detach().requires_grad_(backward)
                y = recurrent(lang, vis)
            else:
                y = vision() if part == "vision" else language()
            loss = y.float().sum()
        if backward:
            loss.backward()
        return loss.detach()

    sync = (lambda _: torch.cuda.synchronize()) if dev == "cuda" else (lambda _: None)
    impl = "torch_compile" if compiled else "torch_eager"
    rows = []
    for part in names:
        for mode in ("forward", "forward+backward"):
            first, s = _time(lambda p=part, m=mode: run(p, m != "forward"), sync, reps, warmup)
            rows.append({"impl": impl, "part": part, "mode": mode, "s": s, "compile_s": first})
            if prof is not None:
                _profile_torch(prof, part, mode, lambda p=part, m=mode: run(p, m != "forward"),
                               sync, dev == "cuda", s)
    return rows


# ------------------------------------------------------------------------------------ driver


def run_impl(preset_name: str, impl: str, batch: int, steps: int, precision: str, reps: int,
             warmup: int, names: tuple[str, ...] = PARTS,
             prof: Profile | None = None) -> list[dict[str, Any]]:
    """The rows of one implementation (``names``: the parts to time), in this process;
    ``prof``: also profile each part after its timed reps (``--profile``)."""
    from vln_jax.model.navigator import preset

    cfg = preset(preset_name)
    if impl == "jax":
        return jax_parts(cfg, batch, steps, precision, reps, warmup, names, prof)
    return torch_parts(cfg, batch, steps, precision, reps, warmup, impl == "torch_compile", names,
                       prof)


def finish_rows(rows: list[dict[str, Any]], cfg: Any, batch: int, steps: int,
                peak: float | None) -> list[dict[str, Any]]:
    """Add ms, GFLOP, TFLOP/s, MFU and each part's share of its implementation's sum (per mode)."""
    fl = part_flops(cfg, batch, steps)
    sums: dict[tuple[str, str], float] = {}
    for r in rows:
        if "s" in r:
            sums[(r["impl"], r["mode"])] = sums.get((r["impl"], r["mode"]), 0.0) + r["s"]
    for r in rows:
        if "s" not in r:
            continue
        f = fl[r["part"]] * (3 if r["mode"] == "forward+backward" else 1)
        r.update(ms=1e3 * r["s"], gflop=f / 1e9, tflops=f / r["s"] / 1e12,
                 mfu=None if peak is None else f / r["s"] / peak,
                 share=r["s"] / sums[(r["impl"], r["mode"])])
    return rows


def speedups(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """JAX's speed over each PyTorch variant, per part and mode (time ratio)."""
    t = {(r["impl"], r["part"], r["mode"]): r["s"] for r in rows if "s" in r}
    out = []
    for (impl, part, mode), s in t.items():
        if impl != "jax":
            continue
        row: dict[str, Any] = {"part": part, "mode": mode}
        for other in IMPLS[1:]:
            if (other, part, mode) in t:
                row[f"jax_over_{other}"] = t[(other, part, mode)] / s
        out.append(row)
    return out


def _collect_profile(prof_dir: str, impl: str, keep_traces: bool) -> list[dict[str, Any]]:
    """After a child: its kernel summaries (what it finished, if killed), printed; the raw
    traces a killed child left are deleted unless ``keep_traces``."""
    import shutil

    from bench import kernel_trace

    if not keep_traces:
        shutil.rmtree(os.path.join(prof_dir, f"raw_{impl}"), ignore_errors=True)
    path = kernels_path(prof_dir, impl)
    if os.path.exists(path + ".tmp"):
        os.remove(path + ".tmp")
    if not os.path.exists(path):
        print(f"{impl}: no kernel summary written ({path})")
        return []
    with open(path) as f:
        got = json.load(f)["summaries"]
    for s in got:
        print(kernel_trace.format_summary(s, f"{impl} {s['part']} {s['mode']}"))
    print(f"wrote {path}")
    return got


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=("paper", "small"))
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--precision", default="tf32", choices=("fp32", "tf32", "bf16"))
    ap.add_argument("--impls", default="jax,torch_eager", help=f"comma-separated of {IMPLS}")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated of {PARTS}")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--timeout-s", type=float, default=None, help="per implementation")
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--profile", metavar="DIR", default=None,
                    help="also profile each part: DIR/kernels_<impl>.json (see above)")
    ap.add_argument("--profile-reps", type=int, default=3, help="reps under the profiler")
    ap.add_argument("--top", type=int, default=20, help="kernels listed per part and mode")
    ap.add_argument("--keep-traces", action="store_true",
                    help="keep the raw traces (DIR/raw_<impl>/; large, nested: tar them)")
    ap.add_argument("--_impl", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    impls = [i for i in args.impls.split(",") if i]
    if not impls:
        ap.error(f"--impls: name one or more of {IMPLS}")
    for i in impls:
        if i not in IMPLS:
            ap.error(f"--impls {i!r}: accepted {list(IMPLS)}")
    names = tuple(p for p in args.parts.split(",") if p)
    for p in names:
        if p not in PARTS:
            ap.error(f"--parts {p!r}: accepted {list(PARTS)}")
    if args.batch < 1 or args.steps < 1 or args.reps < 1:
        ap.error("--batch, --steps and --reps must be >= 1")
    if args.profile_reps < 1 or args.top < 1:
        ap.error("--profile-reps and --top must be >= 1")
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    prof_dir = None if args.profile is None else os.path.abspath(args.profile)  # child's cwd differs
    if args._impl:  # child: one implementation, its rows as one JSON line
        prof = None
        if prof_dir is not None:
            os.makedirs(prof_dir, exist_ok=True)
            prof = Profile(prof_dir, args._impl, args.profile_reps, args.top, args.keep_traces,
                           meta={"config": {"preset": args.preset, "batch": args.batch,
                                            "steps": args.steps, "precision": args.precision,
                                            "profile_reps": args.profile_reps},
                                 "units": "ms per rep; share of the summed kernel time",
                                 "see": "bench/kernel_trace.py (summarise)"})
        rows = run_impl(args.preset, args._impl, args.batch, args.steps, args.precision,
                        args.reps, args.warmup, names, prof)
        print(ROW_TAG + json.dumps(rows), flush=True)
        return {"rows": rows}

    from bench import kernel_trace
    from bench.common import device_info, print_table, write_result
    from bench.navigator import _is_oom, peak_flops
    from vln_jax.model.navigator import preset

    cfg = preset(args.preset)
    info = device_info()
    peak = peak_flops(info["device_kind"], args.precision)
    rows: list[dict[str, Any]] = []
    summaries: list[dict[str, Any]] = []  # --profile: every implementation's kernel summaries
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def payload() -> dict[str, Any]:
        finish_rows(rows, cfg, args.batch, args.steps, peak)
        extra = {} if prof_dir is None else {"profile": {
            "dir": prof_dir, "reps": args.profile_reps,
            "files": [kernels_path(prof_dir, i) for i in impls
                      if os.path.exists(kernels_path(prof_dir, i))],
            "categories_ms_per_rep": kernel_trace.category_rows(summaries)}}
        return {**extra,
            "config": {"preset": args.preset, "batch": args.batch, "steps": args.steps,
                       "precision": args.precision, "impls": impls, "parts": list(names),
                       "reps": args.reps, "warmup": args.warmup, "peak_flops": peak,
                       "part_forward_flops": part_flops(cfg, args.batch, args.steps)},
            "rows": rows, "speedups": speedups(rows),
            "notes": ("each part alone (see bench/navigator_parts.py): loss = sum of the part's "
                      "outputs; optimiser and cross-entropy left out; FLOPs analytic (matmul / "
                      "conv only, train = 3 x forward); compile_s = compile (JAX) or first call "
                      "(torch); share = the part's time over its implementation's sum, per mode"),
        }

    for impl in impls:
        cmd = [sys.executable, "-m", "bench.navigator_parts", "--_impl", impl, "--preset",
               args.preset, "--batch", str(args.batch), "--steps", str(args.steps),
               "--precision", args.precision, "--reps", str(args.reps), "--warmup", str(args.warmup),
               "--parts", ",".join(names)]
        if prof_dir is not None:
            cmd += ["--profile", prof_dir, "--profile-reps", str(args.profile_reps),
                    "--top", str(args.top)] + (["--keep-traces"] if args.keep_traces else [])
            os.makedirs(prof_dir, exist_ok=True)
            for stale in (kernels_path(prof_dir, impl), kernels_path(prof_dir, impl) + ".tmp"):
                if os.path.exists(stale):  # an earlier run's file would pass for this one's
                    os.remove(stale)
        try:
            out = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=args.timeout_s)
        except subprocess.TimeoutExpired as e:
            said = e.stderr or e.stdout or ""  # where the child got to
            said = said.decode(errors="replace") if isinstance(said, bytes) else said
            rows.append({"impl": impl, "status": "timeout",
                         "error": f"killed after {args.timeout_s:.0f} s (--timeout-s); "
                                  f"its output ended: {said[-300:]!r}"})
            out = None
        got = [] if out is None else [ln for ln in out.stdout.splitlines() if ln.startswith(ROW_TAG)]
        if got:
            rows += [{**r, "status": "ok"} for r in json.loads(got[-1][len(ROW_TAG):])]
        elif out is not None:
            tail = (out.stderr or out.stdout)[-600:]
            rows.append({"impl": impl, "status": "oom" if _is_oom(Exception(tail)) else "error",
                         "error": f"exit {out.returncode}: {tail}"})
        if prof_dir is not None:
            summaries += _collect_profile(prof_dir, impl, args.keep_traces)
        result = payload()
        write_result("navigator_parts", result, args.out)  # after every implementation
    print_table([r for r in rows if "s" in r], COLS,
                f"navigator parts ({args.preset}, B={args.batch}, T={args.steps}, "
                f"{args.precision}, {info['device_kind']})")
    if result["speedups"]:
        print_table(result["speedups"], ("part", "mode", "jax_over_torch_eager",
                                          "jax_over_torch_compile"), "JAX speed-up per part")
    if prof_dir is not None:
        print_table(kernel_trace.category_rows(summaries), ("part", "mode", "category", *impls),
                    f"device ms per rep by kernel category (under the profiler; {prof_dir})")
    bad = [r for r in rows if r.get("status") != "ok"]
    for r in bad:
        print(f"{r['impl']}: {r['status']}: {r.get('error', '')[:300]}")
    return result


if __name__ == "__main__":
    main()
