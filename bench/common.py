"""Benchmark plumbing: timing, device/commit metadata, a printed table and a JSON file."""

from __future__ import annotations

import datetime
import json
import os
import subprocess
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax

# Datasheet peaks (dense, no sparsity) used for achieved/peak; measured ceilings beat these.
PEAK_FP32_FLOPS = {"H100": 67e12, "H200": 67e12}
PEAK_BYTES_PER_S = {"H100": 3.35e12, "H200": 4.8e12}


def device_info() -> dict[str, Any]:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", str(d))
    return {
        "platform": d.platform,
        "device_kind": kind,
        "count": jax.device_count(),
        "jax": jax.__version__,
    }


def peak_fp32(info: dict[str, Any]) -> float | None:
    for k, v in PEAK_FP32_FLOPS.items():
        if k in info["device_kind"]:
            return v
    return None


def git_commit() -> str:
    # VLN_COMMIT wins: the GPU machine's copy of the tree can hold a stale .git (session 12's
    # JSONs said 0d76669+dirty for a run of 5f9cfc9); tools/gpu_env.sh sets it there
    if os.environ.get("VLN_COMMIT", "unknown") != "unknown":
        return os.environ["VLN_COMMIT"]
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def time_fn(fn: Callable[[], Any], reps: int = 5, warmup: int = 1, label: str | None = None) -> dict[str, float]:
    """Median wall time of ``fn()`` (blocked until ready), after ``warmup`` calls; with ``label``,
    prints the first call's time (compile + run) as soon as it is known."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    if label:
        print(f"  {label}: first call {first:.1f} s", flush=True)
    for _ in range(warmup - 1):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return {"first_call_s": first, "median_s": ts[len(ts) // 2], "min_s": ts[0], "reps": reps}


def print_table(rows: Sequence[dict[str, Any]], cols: Sequence[str], title: str) -> None:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    widths = [max([len(c)] + [len(fmt(r.get(c, ""))) for r in rows]) for c in cols]
    print(f"\n== {title} ==")
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for r in rows:
        print("  ".join(fmt(r.get(c, "")).ljust(w) for c, w in zip(cols, widths)))


def write_result(name: str, payload: dict[str, Any], out_dir: str) -> str:
    os.makedirs(out_dir, exist_ok=True)
    info = device_info()
    doc = {
        "benchmark": name,
        "device": info,
        "commit": git_commit(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        **payload,
    }
    tag = info["device_kind"].replace(" ", "_")
    path = os.path.join(out_dir, f"{name}_{tag}.json")
    with open(path + ".tmp", "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(path + ".tmp", path)
    print(f"wrote {path}")
    return path
