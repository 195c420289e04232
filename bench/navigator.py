"""Navigator training benchmark: JAX ``train_step`` vs PyTorch (eager, torch.compile), one run.

    python -m experiments.benchmark navigator [--preset paper|small] [--batches 2,8,16[,max]]
        [--steps 64] [--precision tf32|fp32|bf16] [--impls jax,torch_eager,torch_compile]
        [--reps 5] [--warmup 2] [--budget-s S] [--memory-gib G] [--out bench/results]

One training iteration = the full teacher-forced step of ``vln_jax.train.loop.train_step``
(BERT once per episode, ResNet-18 + depth CNN on all B*T frames, T recurrent LXRT steps, masked
CE, backward, global-norm clip, AdamW) on synthetic episodes of exactly ``--steps`` steps
(fixed budget: no padding). PyTorch runs the same architecture and shapes
(``bench/torch_navigator.py``) with the same optimiser. Per row: iterations/s, episodes/s,
samples/s (episode-steps/s = B*T per iteration), the analytic model FLOPs of one iteration
(``vln_jax.model.flops``, 3 x forward), achieved TFLOP/s and MFU against the device's dense
peak for the precision (H100/H200 SXM: fp32 67, tf32 495, bf16 989 TFLOP/s), compile time,
peak memory and, for JAX, XLA's own ``cost_analysis`` FLOPs (XLA counts a ``while``/``scan``
body once, not per trip, and skips taps on conv padding, so it undercounts here; shown for
reference). Precision is the same for both frameworks: ``fp32`` (no TF32 anywhere), ``tf32``
(TF32 matmuls/convs, float32 storage), ``bf16`` (JAX ``compute_dtype="bfloat16"``; torch
autocast bf16; float32 master weights in both).

Every row runs in its own subprocess (``--in-process`` to turn that off): each starts with an
empty GPU, so JAX's memory pool and torch's caches never squeeze one another, and an OOM or a
crash costs one row. Rows run batch by batch, ascending (batch 2 first), JAX first within a
batch. ``--budget-s`` stops starting rows after that many seconds and kills a row still
running ``--grace-s`` later (compiles are most of the time). A batch that does not fit is recorded as ``oom``. JSON goes to
``bench/results/navigator_<device>.json`` after every row; a table is printed at the end.
The source work trains at batch 2 with episodes of up to 3200 / 20 = 160 actions; 64 steps
is the default length here (set ``--steps``).

``max`` in ``--batches`` (after at least two numeric batches): the largest batch that fits,
found without a compile per guess. JAX's peak memory is linear in the batch (activations of
B x T frames; e.g. 7.8 / 31.8 / 58.9 GiB at B = 2 / 16 / 32 on an H200), so a least-squares
line through the JAX rows measured so far (same precision) gives the largest multiple of
``--max-multiple`` whose predicted peak stays under 97% of the JAX memory limit (the child's
``bytes_limit``, or ``--memory-gib``); every impl runs at it, and if JAX does not fit, once more
one multiple lower. The fit, the limit and the prediction vs the measured peak go to the JSON
(``largest_batch``). JAX rows run with ``XLA_PYTHON_CLIENT_MEM_FRACTION=0.94`` unless it is set
(each row has the GPU to itself; JAX's default 0.75 would cap it below PyTorch's reach), and
preallocate that pool (``XLA_PYTHON_CLIENT_PREALLOCATE=true`` unless set; the parent, which runs
no rows, does not): grown on demand, the pool could not place B = 36's 59 GiB temp buffer.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import time
from typing import Any

import numpy as np

PEAKS = {  # dense datasheet peaks, FLOP/s (SXM parts)
    "H100": {"fp32": 67e12, "tf32": 494.7e12, "bf16": 989.4e12},
    "H200": {"fp32": 67e12, "tf32": 494.7e12, "bf16": 989.4e12},
}
JAX_PRECISION = {"fp32": "highest", "tf32": "tensorfloat32", "bf16": "default"}
JAX_MEM_FRACTION = "0.94"  # of an isolated JAX row (XLA_PYTHON_CLIENT_MEM_FRACTION, unless set)
# An isolated JAX row preallocates its pool (unless the caller set XLA_PYTHON_CLIENT_PREALLOCATE):
# growing it on demand leaves earlier regions' free space unusable for one big allocation. Session
# 26, H100, B = 36: the train step's 59.02 GiB temp buffer failed to allocate under a 74.8 GiB
# limit with ~8 GiB of parameters and inputs live, after a 200 s compile.
_PREALLOCATE_GIVEN = os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE")
IMPLS = ("jax", "torch_eager", "torch_compile")
COLS = ("impl", "precision", "batch", "steps", "status", "iter_per_s", "episodes_per_s",
        "samples_per_s", "tflops", "mfu", "compile_s", "peak_gib", "loss")


def peak_flops(device_kind: str, precision: str) -> float | None:
    for k, v in PEAKS.items():
        if k in device_kind:
            return v[precision]
    return None


def _row(impl: str, precision: str, batch: int, steps: int, step_s: float, flops: int,
         peak: float | None) -> dict[str, Any]:
    achieved = flops / step_s
    return {
        "impl": impl, "precision": precision, "batch": batch, "steps": steps, "status": "ok",
        "step_s": step_s, "iter_per_s": 1.0 / step_s, "episodes_per_s": batch / step_s,
        "samples_per_s": batch * steps / step_s, "model_flops_per_iter": flops,
        "tflops": achieved / 1e12, "mfu": None if peak is None else achieved / peak,
    }


def largest_batch_fit(rows: list[dict[str, Any]], precision: str, limit_gib: float | None,
                      multiple: int = 4, margin: float = 0.97) -> dict[str, Any]:
    """The largest batch predicted to fit (see the module docstring): ``{"status": "ok",
    "batch", "predicted_peak_gib", "slope_gib_per_episode", "intercept_gib", "limit_gib",
    "points"}``, or ``{"status": "no_fit", "error"}`` when fewer than two JAX batches of
    ``precision`` have a peak, the limit is unknown, or the line does not grow with the batch."""
    pts = sorted({(int(r["batch"]), float(r["peak_gib"])) for r in rows
                  if r.get("impl") == "jax" and r.get("precision") == precision and r.get("status") == "ok"
                  and r.get("peak_gib") is not None})
    limit = limit_gib if limit_gib is not None else next(
        (r["bytes_limit_gib"] for r in rows[::-1] if r.get("impl") == "jax" and r.get("bytes_limit_gib")), None)
    base = {"points": [list(p) for p in pts], "limit_gib": limit, "margin": margin, "multiple": multiple}
    if len({b for b, _ in pts}) < 2:
        return {**base, "status": "no_fit", "error": f"needs JAX peaks at >= 2 batches of {precision}; has {pts}"}
    if limit is None:
        return {**base, "status": "no_fit", "error": "no memory limit (the device reports none: pass --memory-gib)"}
    x = np.array([b for b, _ in pts], float)
    y = np.array([g for _, g in pts], float)
    slope, intercept = np.polyfit(x, y, 1)
    if slope <= 0:
        return {**base, "status": "no_fit", "error": f"peak memory does not grow with the batch ({pts})"}
    b = int((margin * limit - intercept) // slope) // multiple * multiple
    if b < 1:
        return {**base, "status": "no_fit", "error": f"even batch {multiple} is predicted not to fit"}
    return {**base, "status": "ok", "batch": b, "predicted_peak_gib": float(intercept + slope * b),
            "slope_gib_per_episode": float(slope), "intercept_gib": float(intercept)}


def _is_oom(e: BaseException) -> bool:
    msg = str(e).lower()
    return "out of memory" in msg or "resource_exhausted" in msg or "resource exhausted" in msg


# ------------------------------------------------------------------------------------ JAX


def jax_row(cfg, ocfg, batch: int, steps: int, precision: str, reps: int, warmup: int,
            peak: float | None) -> dict[str, Any]:
    import jax

    with jax.default_matmul_precision(JAX_PRECISION[precision]):  # scoped: no global change
        return _jax_row(cfg, ocfg, batch, steps, precision, reps, warmup, peak)


def _jax_row(cfg, ocfg, batch: int, steps: int, precision: str, reps: int, warmup: int,
             peak: float | None) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    from vln_jax.model import flops as flops_mod
    from vln_jax.model import navigator
    from vln_jax.train import optim, parallel
    from vln_jax.train.loop import train_step

    if precision == "bf16":
        cfg = dataclasses.replace(cfg, compute_dtype="bfloat16")
    mesh = parallel.data_mesh()
    lc, vc = cfg.language, cfg.vision
    k = jax.random.split(jax.random.key(0), 4)
    params = navigator.init(k[0], cfg)
    opt = optim.init(params, ocfg)
    params, opt = parallel.replicate((params, opt), mesh)
    L = lc.max_len
    n_tok = np.random.default_rng(0).integers(5, L + 1, batch)
    mask = np.arange(L)[None] < n_tok[:, None]
    ids = np.where(mask, np.random.default_rng(1).integers(5, lc.vocab_size, (batch, L)), 0)
    sh = parallel.batch_sharding(mesh)
    b = {
        "ids": jax.device_put(ids.astype(np.int32), sh),
        "lang_mask": jax.device_put(mask, sh),
        "rgb": jax.device_put(jax.random.normal(
            k[1], (batch, steps, vc.image_height, vc.image_width, 3), jnp.float32), sh),
        "depth": jax.device_put(jax.random.normal(
            k[2], (batch, steps, vc.depth_height, vc.depth_width, 1), jnp.float32), sh),
        "actions": jax.device_put(jax.random.randint(k[3], (batch, steps), 0, cfg.num_actions), sh),
        "valid": jax.device_put(np.ones((batch, steps), bool), sh),
    }
    key = jax.random.key(1)
    t0 = time.perf_counter()
    compiled = train_step.lower(params, opt, b, key, cfg=cfg, ocfg=ocfg).compile()
    compile_s = time.perf_counter() - t0
    out = compiled(params, opt, b, key)
    jax.block_until_ready(out)
    for _ in range(max(warmup - 1, 0)):
        jax.block_until_ready(compiled(params, opt, b, key))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = compiled(params, opt, b, key)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t0)
    fl = flops_mod.navigator_flops(cfg, steps)["train"] * batch
    row = _row("jax", precision, batch, steps, float(np.median(ts)), fl, peak)
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) and ca else ca
    row["xla_cost_flops"] = float(ca.get("flops", float("nan"))) if isinstance(ca, dict) else None
    try:
        ma = compiled.memory_analysis()
        row["xla_temp_gib"] = ma.temp_size_in_bytes / 2**30
    except Exception:  # not every backend reports it
        pass
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        row["peak_gib"] = stats["peak_bytes_in_use"] / 2**30
    if "bytes_limit" in stats:
        row["bytes_limit_gib"] = stats["bytes_limit"] / 2**30
    row.update(compile_s=compile_s, loss=float(out[2]["loss"]), min_step_s=float(min(ts)),
               devices=mesh.size, scan_unroll=navigator.resolved_scan_unroll(cfg))
    del params, opt, b, out, compiled
    gc.collect()
    return row


# ------------------------------------------------------------------------------------ torch


def torch_row(cfg, ocfg, batch: int, steps: int, precision: str, reps: int, warmup: int,
              peak: float | None, compiled: bool) -> dict[str, Any]:
    import torch

    from bench import torch_navigator as tn
    from vln_jax.model import flops as flops_mod

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    tf32 = precision in ("tf32", "bf16")
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32
    torch.backends.cudnn.benchmark = True
    cl = dev == "cuda"  # channels_last: the fast conv layout on tensor cores
    model, step = tn.make_train_step(cfg, ocfg, dev, compile_modules=compiled,
                                     bf16=precision == "bf16", channels_last=cl)
    b = tn.synthetic_batch(cfg, batch, steps, dev, channels_last=cl)
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    if dev == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    loss = step(b)
    sync()
    first_s = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        step(b)
    sync()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        loss = step(b)
        sync()
        ts.append(time.perf_counter() - t0)
    fl = flops_mod.navigator_flops(cfg, steps)["train"] * batch
    impl = "torch_compile" if compiled else "torch_eager"
    row = _row(impl, precision, batch, steps, float(np.median(ts)), fl, peak)
    row.update(compile_s=first_s, loss=float(loss), min_step_s=float(min(ts)),
               torch=torch.__version__)
    if dev == "cuda":
        row["peak_gib"] = torch.cuda.max_memory_allocated() / 2**30
    del model, step, b
    gc.collect()
    if dev == "cuda":
        torch.cuda.empty_cache()
    return row


def run_row(preset_name: str, impl: str, precision: str, batch: int, steps: int, reps: int,
            warmup: int, device_kind: str, scan_unroll: int = 0) -> dict[str, Any]:
    """One row in this process; an OOM or failure becomes a row with that status.
    ``scan_unroll``: the JAX navigator's ``NavigatorConfig.scan_unroll`` (PyTorch loops in Python)."""
    from vln_jax.model.navigator import preset
    from vln_jax.train.config import OptimConfig

    cfg, ocfg = dataclasses.replace(preset(preset_name), scan_unroll=scan_unroll), OptimConfig()
    peak = peak_flops(device_kind, precision)
    try:
        if impl == "jax":
            return jax_row(cfg, ocfg, batch, steps, precision, reps, warmup, peak)
        return torch_row(cfg, ocfg, batch, steps, precision, reps, warmup, peak,
                         compiled=impl == "torch_compile")
    except Exception as e:
        return {"impl": impl, "precision": precision, "batch": batch, "steps": steps,
                "status": "oom" if _is_oom(e) else "error",
                "error": f"{type(e).__name__}: {str(e)[:400]}"}


ROW_TAG = "NAVIGATOR_ROW "


def run_row_isolated(args: argparse.Namespace, impl: str, precision: str, batch: int,
                     device_kind: str, timeout_s: float | None) -> dict[str, Any]:
    """:func:`run_row` in a fresh interpreter: every row starts with an empty GPU (neither
    JAX's memory pool nor torch's cache / compiled graphs carry over) and a crash or a hang
    (``timeout_s``) costs only that row."""
    import json
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "bench.navigator", "--_row", f"{impl},{precision},{batch}",
           "--_device-kind", device_kind, "--preset", args.preset, "--steps", str(args.steps),
           "--reps", str(args.reps), "--warmup", str(args.warmup), "--scan-unroll", str(args.scan_unroll)]
    base = {"impl": impl, "precision": precision, "batch": batch, "steps": args.steps}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", JAX_MEM_FRACTION)  # the row has the GPU alone
    if impl == "jax":
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = _PREALLOCATE_GIVEN or "true"
    try:
        out = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired:
        return {**base, "status": "timeout", "error": f"row killed after {timeout_s:.0f} s"}
    for line in out.stdout.splitlines()[::-1]:
        if line.startswith(ROW_TAG):
            return json.loads(line[len(ROW_TAG):])
    tail = (out.stderr or out.stdout)[-600:]
    status = "oom" if _is_oom(Exception(tail)) else "error"
    return {**base, "status": status, "error": f"exit {out.returncode}: {tail}"}


def speedups(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """JAX iterations/s over each torch variant's, per (precision, batch)."""
    out = []
    ok = {(r["impl"], r["precision"], r["batch"]): r for r in rows if r.get("status") == "ok"}
    for (impl, prec, batch), r in sorted(ok.items(), key=lambda kv: (kv[0][1], kv[0][2])):
        if impl != "jax":
            continue
        s = {"precision": prec, "batch": batch}
        for other in ("torch_eager", "torch_compile"):
            o = ok.get((other, prec, batch))
            if o is not None:
                s[f"jax_over_{other}"] = r["iter_per_s"] / o["iter_per_s"]
        out.append(s)
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=("paper", "small"))
    ap.add_argument("--batches", default="2,8,16",
                    help="comma-separated global batch sizes; 'max' (last): the largest that fits")
    ap.add_argument("--memory-gib", type=float, default=None,
                    help="JAX memory limit for 'max' (default: the rows' reported bytes_limit)")
    ap.add_argument("--max-multiple", type=int, default=4, help="'max' is a multiple of this")
    ap.add_argument("--steps", type=int, default=64, help="steps (actions) per episode")
    ap.add_argument("--precision", default="tf32", help="comma-separated: fp32, tf32, bf16")
    ap.add_argument("--impls", default=",".join(IMPLS), help=f"comma-separated of {IMPLS}")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--name", default="navigator", help="JSON file prefix")
    ap.add_argument("--budget-s", type=float, default=None,
                    help="start no new row after this many seconds, and kill a row that would "
                         "run past budget + --grace-s (rows left are 'skipped')")
    ap.add_argument("--grace-s", type=float, default=120.0)
    ap.add_argument("--in-process", action="store_true",
                    help="run every row in this process (default: one subprocess per row)")
    ap.add_argument("--scan-unroll", type=int, default=0,
                    help="JAX: recurrent steps per loop iteration of the scan (NavigatorConfig.scan_unroll; "
                         "0: its auto default, 8 on GPU and 1 on CPU)")
    ap.add_argument("--_row", help=argparse.SUPPRESS)
    ap.add_argument("--_device-kind", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    # JAX must not grab 75% of the GPU (set before its backend starts): torch may run beside it
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if args._row:  # child of run_row_isolated: one row, printed as JSON
        import json

        impl, prec, batch = args._row.split(",")
        r = run_row(args.preset, impl, prec, int(batch), args.steps, args.reps, args.warmup,
                    args._device_kind or "", args.scan_unroll)
        print(ROW_TAG + json.dumps(r), flush=True)
        return r

    tokens = [x for x in args.batches.split(",") if x]
    want_max = "max" in tokens
    try:
        batches = [int(x) for x in tokens if x != "max"]
    except ValueError:
        ap.error(f"--batches {args.batches!r}: integers, optionally followed by 'max'")
    if want_max and len(set(batches)) < 2:
        ap.error("--batches ...,max needs at least two numeric batches first (the memory fit)")
    if args.max_multiple < 1:
        ap.error("--max-multiple must be >= 1")
    precisions = [p for p in args.precision.split(",") if p]
    impls = [i for i in args.impls.split(",") if i]
    for p in precisions:
        if p not in JAX_PRECISION:
            ap.error(f"--precision {p!r}: accepted {sorted(JAX_PRECISION)}")
    for i in impls:
        if i not in IMPLS:
            ap.error(f"--impls {i!r}: accepted {list(IMPLS)}")
    if args.steps < 1 or not batches or min(batches) < 1:
        ap.error("--steps and every --batches entry must be >= 1")

    from bench.common import device_info, print_table, write_result
    from vln_jax.model import flops as flops_mod
    from vln_jax.model.navigator import preset
    from vln_jax.train.config import OptimConfig

    if not 0 <= args.scan_unroll <= args.steps:
        ap.error(f"--scan-unroll {args.scan_unroll}: accepted 0 (auto) or 1..--steps ({args.steps})")
    cfg = dataclasses.replace(preset(args.preset), scan_unroll=args.scan_unroll)
    ocfg = OptimConfig()
    info = device_info()
    fl = flops_mod.navigator_flops(cfg, args.steps)
    payload: dict[str, Any] = {
        "config": {
            "preset": args.preset, "batches": batches, "steps": args.steps,
            "precisions": precisions, "impls": impls, "reps": args.reps, "warmup": args.warmup,
            "largest_batch": want_max, "memory_gib": args.memory_gib, "max_multiple": args.max_multiple,
            "jax_mem_fraction": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", JAX_MEM_FRACTION),
            "jax_preallocate": os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] if args.in_process
            else _PREALLOCATE_GIVEN or "true",
            "budget_s": args.budget_s, "isolated_rows": not args.in_process,
            "torch_compile": "per module (language, vision, step), default mode",
            "navigator": dataclasses.asdict(cfg), "optim": dataclasses.asdict(ocfg),
            "model_flops_per_episode": fl,
            "peaks": {p: peak_flops(info["device_kind"], p) for p in precisions},
        },
        "rows": [],
        "notes": ("iteration = full train step (fwd+bwd+clip+AdamW); samples = episode-steps; "
                  "model FLOPs analytic (matmul/conv only, train = 3 x forward); mfu vs the "
                  "dense peak of the row's precision; xla_cost_flops counts a scan body once "
                  "and skips conv taps on padding; compile_s = compile (JAX) or first step "
                  "(torch, incl. torch.compile and cudnn autotuning)"),
    }
    rows: list[dict[str, Any]] = payload["rows"]

    def run_largest(prec: str) -> dict[str, Any]:
        """The 'max' rows of one precision: the fitted batch for every impl (JAX first), one
        multiple lower if JAX does not fit there."""
        fit = largest_batch_fit(rows, prec, args.memory_gib, args.max_multiple)
        print(f"largest batch ({prec}): {fit}", flush=True)
        if fit["status"] != "ok":
            return fit
        b = fit["batch"]
        for attempt in range(2):
            first = one(order[0], prec, b) if order[0] == "jax" else None
            if first is not None and first.get("status") == "oom" and attempt == 0 and b > args.max_multiple:
                b -= args.max_multiple
                continue
            if first is not None and first.get("status") == "ok":
                fit["measured_peak_gib"] = first.get("peak_gib")
            for impl in order[1 if first is not None else 0:]:
                one(impl, prec, b)
            break
        fit["ran_batch"] = b
        return fit

    def record(r: dict[str, Any]) -> None:
        rows.append(r)
        payload["speedups"] = speedups(rows)
        write_result(args.name, payload, args.out)
        print({k: r.get(k) for k in COLS}, flush=True)

    # batch by batch, smallest (the source work's 2) first, JAX first within a batch
    order = [i for i in ("jax", "torch_eager", "torch_compile") if i in impls]
    plan = [(i, p, b) for p in precisions for b in sorted(batches) for i in order]
    t_start = time.perf_counter()

    def one(impl: str, prec: str, batch: int) -> dict[str, Any]:
        spent = time.perf_counter() - t_start
        if args.budget_s is not None and spent > args.budget_s:
            r = {"impl": impl, "precision": prec, "batch": batch, "steps": args.steps,
                 "status": "skipped", "error": f"--budget-s {args.budget_s} spent"}
            record(r)
            return r
        t_row = time.perf_counter()
        if args.in_process:
            r = run_row(args.preset, impl, prec, batch, args.steps, args.reps, args.warmup,
                        info["device_kind"], args.scan_unroll)
            gc.collect()
        else:
            left = None if args.budget_s is None else args.budget_s + args.grace_s - spent
            r = run_row_isolated(args, impl, prec, batch, info["device_kind"], left)
        r["row_wall_s"] = time.perf_counter() - t_row
        record(r)
        return r

    for impl, prec, batch in plan:
        one(impl, prec, batch)
        if want_max and batch == max(batches) and impl == order[-1]:  # this precision's numeric rows done
            payload.setdefault("largest_batch", {})[prec] = run_largest(prec)
            write_result(args.name, payload, args.out)

    print_table(rows, COLS, f"navigator training ({args.preset}, T={args.steps}, {info['device_kind']})")
    if payload.get("speedups"):
        cols = ("precision", "batch", "jax_over_torch_eager", "jax_over_torch_compile")
        print_table(payload["speedups"], cols, "JAX iterations/s over PyTorch")
    return payload


if __name__ == "__main__":
    main()
