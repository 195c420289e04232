"""Device-kernel time from a Chrome-trace JSON: one parser for JAX's and PyTorch's profilers.

``bench.navigator_parts --profile DIR`` runs a few extra reps of each part under
``jax.profiler.trace(..., create_perfetto_trace=True)`` (a ``perfetto_trace.json.gz``) or
``torch.profiler.profile`` (``export_chrome_trace``), and summarises both traces here, the same way.

Input: the Chrome trace event format, either ``{"traceEvents": [event, ...], ...}`` or a bare
``[event, ...]``. Events used:

- ``{"ph": "X", "name": str, "ts": us, "dur": us, "pid": int|str, "tid": int|str,
  "cat": str (optional), "args": {...} (optional)}``: a complete event, times in microseconds;
- ``{"ph": "M", "name": "process_name" | "thread_name", "pid": .., "tid": .., "args": {"name": str}}``:
  the names of the process (pid) and thread (pid, tid) tracks.

Which ``X`` events are device kernels (``is_device_event``):

- PyTorch / Kineto sets ``cat``: ``kernel``, ``gpu_memcpy`` and ``gpu_memset`` are device work;
  every other category (``cpu_op``, ``cuda_runtime``, ``gpu_user_annotation`` -- which spans
  kernels on the GPU's own stream tracks and would count them twice --, ``python_function``, ...)
  is not;
- JAX / XProf sets no ``cat``: device work is on a process named like ``/device:GPU:0`` and a
  thread named ``Stream #N(...)``. The same GPU process also holds derived lines (``XLA Ops``,
  ``XLA Modules``, ``Steps``, ``TensorFlow Ops``, ``Source``...) that repeat the kernels' time;
  only the ``Stream`` threads are counted.

On the CPU backend JAX's trace has only ``/host:CPU`` threads (XLA:CPU thunks, no kernels) and
PyTorch's only ``cpu_op`` events, so a CPU summary has zero device kernels and says so in its
``note`` (the CPU thread ops are not counted as kernels: their time overlaps and nests).

The categoriser (``categorise``) maps a kernel name to one of ``CATEGORIES`` by the first rule
that matches (``CATEGORY_RULES``, case-insensitive regexes, tried in order): Triton prefixes of
``torch.compile`` (``triton_poi`` pointwise, ``triton_red`` / ``triton_per`` reductions,
``triton_tem`` GEMM templates), then transpose / copy (incl. XLA's ``dynamic_update_slice`` / ``concatenate``
fusions: data movement; before conv: cuDNN's layout kernels are
named ``cudnn::...nchwToNhwcKernel``), conv (cuDNN ``fprop`` / ``dgrad`` / ``wgrad`` /
``implicit_gemm``, before gemm: those names say ``gemm`` too; batch-norm kernels in the ``cudnn``
namespace go to reduction), gemm (cuBLAS / CUTLASS / ``nvjet`` / XLA Triton ``gemm_fusion``),
reduction (incl. norms and softmax), elementwise / fusion (XLA ``loop_*_fusion``, PyTorch
``elementwise_kernel`` / ``vectorized_...``), else other.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

CATEGORIES = ("conv", "gemm", "transpose/copy", "reduction", "elementwise/fusion", "other")
_I = re.IGNORECASE
CATEGORY_RULES: tuple[tuple[str, re.Pattern[str]], ...] = (
    ("elementwise/fusion", re.compile(r"^triton_poi", _I)),
    ("reduction", re.compile(r"^triton_(red|per)", _I)),
    ("conv", re.compile(r"^triton_tem.*conv", _I)),
    ("gemm", re.compile(r"^triton_tem", _I)),
    ("transpose/copy", re.compile(
        r"transpose|copy|memcpy|memset|(nchw|nhwc)to(nchw|nhwc)|permute|dynamic_(update_)?slice|"
        r"concatenate", _I)),
    ("conv", re.compile(
        r"^(?!.*(bn_|batch_?norm|layer_?norm)).*"
        r"(conv(?!ert)|fprop|dgrad|wgrad|implicit_gemm|implicit_precomp|winograd|cudnn)", _I)),
    ("gemm", re.compile(
        r"gemm|gemv|cublas|cutlass|matmul|nvjet|tensorop|\bdot\b|_dot|dot_|bmm|_mm_", _I)),
    ("reduction", re.compile(
        r"reduc|bn_|batch_?norm|layer_?norm|group_?norm|softmax|welford|argmax", _I)),
    ("elementwise/fusion", re.compile(
        r"fusion|fused|elementwise|vectorized|unrolled|pointwise|loop_|wrapped_", _I)),
)
DEVICE_CATS = frozenset({"kernel", "gpu_memcpy", "gpu_memset"})
DEVICE_PROCESS = re.compile(r"/device:(gpu|cuda|rocm)|^gpu\b|\bgpu \d", _I)
DEVICE_THREAD = re.compile(r"^stream\b", _I)
NO_DEVICE_NOTE = ("no device kernels in the trace (no kernel / gpu_memcpy events, no Stream "
                  "threads of a /device:GPU process): a CPU run, where JAX and PyTorch record "
                  "host threads only; nothing is attributed (run on a GPU)")


def trace_events(trace: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The event list of a Chrome trace: ``trace["traceEvents"]`` or the bare list."""
    if isinstance(trace, Mapping):
        return list(trace.get("traceEvents", []))
    return list(trace)


def track_names(events: Iterable[Mapping[str, Any]]) -> tuple[dict[Any, str], dict[tuple[Any, Any], str]]:
    """(process name by pid, thread name by (pid, tid)) from the ``"M"`` metadata events."""
    procs: dict[Any, str] = {}
    threads: dict[tuple[Any, Any], str] = {}
    for e in events:
        if e.get("ph") != "M":
            continue
        name = str((e.get("args") or {}).get("name", ""))
        if e.get("name") == "process_name":
            procs[e.get("pid")] = name
        elif e.get("name") == "thread_name":
            threads[(e.get("pid"), e.get("tid"))] = name
    return procs, threads


def is_device_event(e: Mapping[str, Any], procs: Mapping[Any, str],
                    threads: Mapping[tuple[Any, Any], str]) -> bool:
    """Whether a ``"X"`` event is device work (a kernel, memcpy or memset); see the module doc."""
    if e.get("ph") != "X":
        return False
    cat = e.get("cat")
    if cat:
        if str(cat).lower() in DEVICE_CATS:
            return True
        if str(cat).lower() in _HOST_CATS:
            return False
    return bool(DEVICE_PROCESS.search(procs.get(e.get("pid"), ""))
                and DEVICE_THREAD.search(threads.get((e.get("pid"), e.get("tid")), "")))


_HOST_CATS = frozenset({"cpu_op", "cuda_runtime", "cuda_driver", "gpu_user_annotation",
                        "user_annotation", "python_function", "trace", "overhead", "cpu_instant_event",
                        "ac2g", "fwdbwd", "privateuse1_runtime", "privateuse1_driver"})


def device_events(trace: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The device kernels of a trace: ``[{"name", "ts", "dur", "track", "op"}]`` (us; ``track``
    = "process / thread"; ``op`` = the HLO op (JAX ``args.hlo_op``) or the launching PyTorch op
    (the ``cpu_op`` with the kernel's ``External id``), else None)."""
    events = trace_events(trace)
    procs, threads = track_names(events)
    by_ext = {}
    for e in events:
        if e.get("ph") == "X" and e.get("cat") == "cpu_op":
            ext = (e.get("args") or {}).get("External id")
            if ext is not None:
                by_ext[ext] = e.get("name")
    out = []
    for e in events:
        if not is_device_event(e, procs, threads):
            continue
        args = e.get("args") or {}
        op = args.get("hlo_op") or by_ext.get(args.get("External id"))
        pid, tid = e.get("pid"), e.get("tid")
        out.append({"name": str(e.get("name", "")), "ts": float(e.get("ts", 0.0)),
                    "dur": float(e.get("dur", 0.0)), "op": op,
                    "track": f"{procs.get(pid, pid)} / {threads.get((pid, tid), tid)}"})
    return out


def categorise(name: str) -> str:
    """The category (one of ``CATEGORIES``) of a kernel name: the first of ``CATEGORY_RULES``
    whose regex matches, else ``"other"``."""
    for cat, rx in CATEGORY_RULES:
        if rx.search(name):
            return cat
    return "other"


def short_name(name: str, width: int = 90) -> str:
    """A kernel name for a table: without ``void ``, ``(anonymous namespace)::`` and
    ``at::native::`` (PyTorch's C++ signatures), cut to ``width`` characters."""
    s = re.sub(r"^void ", "", name)
    s = s.replace("(anonymous namespace)::", "").replace("at::native::", "")
    return s if len(s) <= width else s[: width - 3] + "..."


def busy_us(intervals: Iterable[tuple[float, float]]) -> float:
    """Length (us) of the union of ``[(start, end)]`` intervals: time the device was doing
    something, kernels overlapping on several streams counted once."""
    total, cur_s, cur_e = 0.0, None, None
    for s, e in sorted(intervals):
        if cur_e is None or s > cur_e:
            if cur_e is not None:
                total += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    if cur_e is not None:
        total += cur_e - cur_s
    return total


def summarise(trace: Mapping[str, Any] | Sequence[Mapping[str, Any]], reps: int,
              wall_s: float | None = None, top: int = 20, width: int = 90) -> dict[str, Any]:
    """Per-rep kernel time of a trace that holds ``reps`` repetitions of one program.

    Returns (milliseconds per rep throughout; ``share`` = of the summed kernel time)::

        {"reps", "kernels_per_rep", "distinct_kernels",
         "kernel_ms" (sum of kernel durations), "busy_ms" (union over streams),
         "span_ms" (first kernel start to last kernel end), "wall_ms" (host-timed, or None),
         "busy_over_wall", "gap_ms" (wall - busy: launch overhead, host work, syncs),
         "categories": {category: {"ms", "share", "calls"}} (every one of CATEGORIES),
         "top": [{"name" (``short_name``), "category", "ms", "share", "calls", "op"}] (``top``
                 largest, by short name, largest first, ties by name),
         "tracks": [device track names], "note": str}
    """
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    ev = device_events(trace)
    total = sum(e["dur"] for e in ev)
    cats = {c: {"ms": 0.0, "share": 0.0, "calls": 0.0} for c in CATEGORIES}
    by_name: dict[str, dict[str, Any]] = {}
    for e in ev:
        c = categorise(e["name"])
        cats[c]["ms"] += e["dur"]
        cats[c]["calls"] += 1
        k = by_name.setdefault(short_name(e["name"], width),
                               {"us_by_cat": collections.Counter(), "calls": 0,
                                "ops": collections.Counter()})
        k["us_by_cat"][c] += e["dur"]
        k["calls"] += 1
        if e["op"]:
            k["ops"][str(e["op"])] += 1
    for c in cats.values():
        c["share"] = c["ms"] / total if total else 0.0
        c["ms"] = c["ms"] / reps / 1e3
        c["calls"] = c["calls"] / reps
    rows = []
    for name, k in by_name.items():
        us = sum(k["us_by_cat"].values())
        rows.append({"name": name, "category": k["us_by_cat"].most_common(1)[0][0],
                     "ms": us / reps / 1e3, "share": us / total if total else 0.0,
                     "calls": k["calls"] / reps,
                     "op": k["ops"].most_common(1)[0][0] if k["ops"] else None})
    rows.sort(key=lambda r: (-r["ms"], r["name"]))
    busy = busy_us((e["ts"], e["ts"] + e["dur"]) for e in ev) / reps / 1e3
    span = (max(e["ts"] + e["dur"] for e in ev) - min(e["ts"] for e in ev)) / reps / 1e3 if ev else 0.0
    wall = None if wall_s is None else wall_s * 1e3 / reps
    return {"reps": reps, "kernels_per_rep": len(ev) / reps, "distinct_kernels": len(by_name),
            "kernel_ms": total / reps / 1e3, "busy_ms": busy, "span_ms": span, "wall_ms": wall,
            "busy_over_wall": None if not wall else busy / wall,
            "gap_ms": None if wall is None else wall - busy,
            "categories": cats, "top": rows[:top],
            "tracks": sorted({e["track"] for e in ev}),
            "note": "" if ev else f"{NO_DEVICE_NOTE}; {seen_tracks(trace)}"}


def seen_tracks(trace: Mapping[str, Any] | Sequence[Mapping[str, Any]], limit: int = 12) -> str:
    """What a trace holds, for a summary that found no device kernels: its process and thread
    names and its ``X`` events' categories with counts."""
    events = trace_events(trace)
    procs, threads = track_names(events)
    cats = collections.Counter(str(e.get("cat", "")) for e in events if e.get("ph") == "X")
    return (f"processes {sorted(set(procs.values()))[:limit]}, threads "
            f"{sorted(set(threads.values()))[:limit]}, X events by cat {dict(cats.most_common(limit))}")


def load_trace(path: str) -> Any:
    """A Chrome-trace JSON file, gzipped (``.gz``) or not."""
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return json.load(f)


def find_jax_trace(log_dir: str) -> str:
    """The newest ``perfetto_trace.json.gz`` under a ``jax.profiler.trace`` log dir (else its
    ``*.trace.json.gz``, the same events with a metadata field)."""
    for pattern in ("**/perfetto_trace.json.gz", "**/*.trace.json.gz"):
        found = glob.glob(os.path.join(log_dir, pattern), recursive=True)
        if found:
            return max(found, key=os.path.getmtime)
    raise FileNotFoundError(f"no perfetto_trace.json.gz / *.trace.json.gz under {log_dir}")


def format_summary(s: Mapping[str, Any], title: str) -> str:
    """A printable block: the per-rep times, the categories and the top kernels of ``summarise``."""
    def f(v: Any, nd: int = 3) -> str:
        return "-" if v is None else f"{v:.{nd}f}"

    lines = [f"\n-- kernels: {title} ({s['reps']} profiled reps; ms per rep) --",
             f"wall {f(s['wall_ms'])}  device busy {f(s['busy_ms'])}  kernel sum "
             f"{f(s['kernel_ms'])}  span {f(s['span_ms'])}  gap (wall - busy) {f(s['gap_ms'])}  "
             f"busy/wall {f(s['busy_over_wall'], 2)}  kernels/rep {s['kernels_per_rep']:.0f} "
             f"({s['distinct_kernels']} distinct)"]
    if s.get("note"):
        lines.append(f"note: {s['note']}")
        return "\n".join(lines)
    lines.append("  ".join(f"{c} {v['ms']:.3f} ({100 * v['share']:.0f}%)"
                           for c, v in s["categories"].items() if v["calls"]))
    lines.append(f"{'ms':>9} {'share':>6} {'calls':>7}  {'category':<18} name [op]")
    for r in s["top"]:
        op = f" [{r['op'][:40]}]" if r.get("op") else ""
        lines.append(f"{r['ms']:9.3f} {100 * r['share']:5.1f}% {r['calls']:7.1f}  "
                     f"{r['category']:<18} {r['name']}{op}")
    return "\n".join(lines)


def category_rows(summaries: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (part, mode, category) with each implementation's ms per rep: the cross-
    implementation comparison. ``summaries``: ``[{"impl", "part", "mode", **summarise(...)}]``;
    rows ``{"part", "mode", "category", <impl>: ms}`` with "busy" and "wall" rows per (part,
    mode) after the categories; categories no implementation ran are left out."""
    keys: dict[tuple[str, str], dict[str, Mapping[str, Any]]] = {}
    for s in summaries:
        keys.setdefault((s["part"], s["mode"]), {})[s["impl"]] = s
    rows = []
    for (part, mode), by_impl in keys.items():
        for c in CATEGORIES:
            if not any(s["categories"][c]["calls"] for s in by_impl.values()):
                continue
            rows.append({"part": part, "mode": mode, "category": c,
                         **{i: s["categories"][c]["ms"] for i, s in by_impl.items()}})
        for field in ("kernel_ms", "busy_ms", "wall_ms"):
            rows.append({"part": part, "mode": mode, "category": field.replace("_ms", ""),
                         **{i: s[field] for i, s in by_impl.items()}})
    return rows
