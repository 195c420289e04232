"""Multi-device scaling: expert generation and navigator training on 1, 2, 4, 8 devices.

    python -m experiments.benchmark scaling [--devices 1,2,4,8] [--parts gen,train]
        [--preset paper|small] [--out bench/results] [--name scaling] [--timeout-s 600]
        generation: [--gen-batch 1024] [--gen-chunk-factor 2] [--gen-groups 2] [--houses 16]
                    [--res 224] [--task r2r] [--policy PATH|standing] [--gen-set KEY=VALUE ...]
        training:   [--train-batch 2] [--steps 64] [--precision tf32] [--reps 5] [--warmup 2]
                    [--curve-batch 0] [--curve-iters 5]

Every (part, device count) runs in its own subprocess that sees only that many devices: on GPU
``CUDA_VISIBLE_DEVICES`` = the first N visible GPUs, on CPU ``JAX_PLATFORMS=cpu`` and
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (forced host devices share the same
cores, so CPU numbers test the code path, not scaling). ``NCCL_NVLS_ENABLE=0`` is set for every
subprocess. Counts above what exists (GPUs; CPU cores on CPU) are recorded as ``skipped``. The
parent never starts a JAX backend (it would hold a context on every GPU).

Weak scaling (the per-device work is fixed, the global work grows with N):

- ``gen``: ``vln_jax.data.multi_device``: N chunks at a time, one per device, each chunk
  ``gen-batch`` envs and ``gen-batch x gen-chunk-factor`` attempts; ``gen-groups`` groups timed
  end to end (host task sampling overlapping the rollout, instruction writing, shard files)
  after an ahead-of-time compile. ``episodes_per_hour`` (kept expert episodes) and
  ``attempts_per_hour``; efficiency = rate_N / (N x rate_1). Chunks differ between N (N = 2
  runs chunks 0-3, N = 1 chunks 0-1), so episodes/hour also moves with the success rate of
  those chunks; attempts/hour does not. ``host_s`` (instruction + shard writing) vs ``wall_s``
  shows when the serial host work is the limit.
- ``train``: ``train.loop.train_step`` data parallel over ``train.parallel.data_mesh`` (batch
  sharded, params replicated, gradients all-reduced by XLA), ``train-batch`` episodes of
  ``steps`` steps per device, synthetic fixed-length episodes as in ``bench/navigator.py``;
  ``samples_per_s`` = global batch x steps / median step time; efficiency as above.
- ``curve``: the loss over ``curve-iters`` train steps at one global batch for every N
  (``curve-batch``; 0 = train-batch x lcm of the counts), same init, same synthetic batch every
  iteration, same dropout keys; ``max_abs_loss_diff_vs_1`` against the one-device curve (equal
  up to float summation order).

Targets printed beside the efficiencies: >= 90% generation, >= 80% training.
CPU smoke (about 2 minutes with a warm compile cache):
``python -m experiments.benchmark scaling --devices 1,2 --preset small --gen-batch 2
--gen-chunk-factor 2 --gen-groups 1 --houses 2 --res 16 --policy standing --gen-set
task.max_distance=0.9 --train-batch 1 --steps 2 --reps 2 --warmup 1 --curve-iters 3``
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import subprocess
import sys
import time
from typing import Any

GEN_TARGET, TRAIN_TARGET = 0.90, 0.80
TAG = "SCALING_RESULT "
PARTS = ("gen", "train")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------ subprocesses


def child_env(n: int | None, platform: str) -> dict[str, str]:
    """The environment of a child that sees ``n`` devices (None: whatever exists)."""
    env = dict(os.environ)
    env["NCCL_NVLS_ENABLE"] = "0"
    env.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if n is None:
        return env
    if platform == "cpu":
        env["JAX_PLATFORMS"] = "cpu"
        flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
        env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={n}"])
    else:
        vis = env.get("CUDA_VISIBLE_DEVICES")
        ids = [v for v in vis.split(",") if v] if vis else [str(i) for i in range(n)]
        env["CUDA_VISIBLE_DEVICES"] = ",".join(ids[:n])
    return env


def run_child(argv: list[str], env: dict[str, str], timeout_s: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "bench.scaling", *argv]
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "error": f"killed after {timeout_s:.0f} s", "child_wall_s": timeout_s}
    for line in out.stdout.splitlines()[::-1]:
        if line.startswith(TAG):
            r = json.loads(line[len(TAG):])
            r["child_wall_s"] = time.perf_counter() - t0
            return r
    tail = (out.stderr or out.stdout)[-800:]
    return {"status": "error", "error": f"exit {out.returncode}: {tail}", "child_wall_s": time.perf_counter() - t0}


# ------------------------------------------------------------------------------ children


def _jax_setup() -> None:
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    d = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if d:
        jax.config.update("jax_compilation_cache_dir", d)


def child_probe() -> dict[str, Any]:
    import jax

    d = jax.local_devices()
    return {"status": "ok", "platform": d[0].platform, "device_kind": getattr(d[0], "device_kind", str(d[0])),
            "local_devices": len(d), "devices": jax.device_count(), "jax": jax.__version__,
            "cpu_count": os.cpu_count()}


def gen_config(args: argparse.Namespace):  # noqa: ANN201
    """The generation DatasetConfig (``bench/dataset.py``'s, with --gen-set overrides)."""
    from bench.dataset import _cfg

    ns = argparse.Namespace(seed=args.seed, chunk_factor=args.gen_chunk_factor, houses=args.houses,
                            task=args.task, preset=args.preset, res=args.res)
    rest = list(args.gen_set)
    if args.action_scale is not None:
        rest.append(f"nav.action_scale={args.action_scale}")
    cfg, _ = _cfg(ns, rest, args.gen_batch)
    return cfg


def child_gen(args: argparse.Namespace, n: int) -> dict[str, Any]:
    import shutil
    import tempfile

    import jax
    import numpy as np

    from experiments.generate_dataset import load_policy
    from vln_jax.data import generate as G
    from vln_jax.data import multi_device as MD
    from vln_jax.data import shards as S
    from vln_jax.model.tokenizer import Tokenizer

    _jax_setup()
    policy, sha, scale = load_policy(args.policy)
    if scale is not None:
        args.action_scale = float(scale)
    cfg = gen_config(args)
    mesh = MD.local_mesh(n)
    t0 = time.perf_counter()
    pool = G.build_pool(cfg)
    pool_s = time.perf_counter() - t0
    tmp = tempfile.mkdtemp(prefix="bench_scaling_")
    try:
        mg = MD.MultiDeviceGenerator(cfg, policy, mesh, pool, tokenizer=Tokenizer.from_vocab(G.ensure_vocab(tmp, None)))
        atts0, arr0 = mg.inputs(list(range(n)))
        t0 = time.perf_counter()
        mg._rollout = mg.lower(arr0).compile()
        compile_s = time.perf_counter() - t0
        t_start = time.perf_counter()
        pending = (list(range(n)), atts0, mg.launch(arr0))
        kept = attempts = succ = ctrl = 0
        sample_s = host_s = wait_s = 0.0
        iters, util = [], []
        for g in range(args.gen_groups):
            ks, atts, dev = pending
            t1 = time.perf_counter()
            nks = [k + n for k in ks]
            nxt = mg.inputs(nks) if g + 1 < args.gen_groups else None
            sample_s += time.perf_counter() - t1
            t1 = time.perf_counter()
            host = jax.device_get(dev)
            wait_s += time.perf_counter() - t1
            pending = (nks, nxt[0], mg.launch(nxt[1])) if nxt is not None else None
            t1 = time.perf_counter()
            for d, k in enumerate(ks):
                eps, st = mg.finish(atts[d], host, d, kept, 10**9)
                if eps:
                    S.write_shard(os.path.join(tmp, MD.shard_file(k)), eps)
                kept += len(eps)
                attempts += st["attempts"]
                succ += st["successes"]
                iters.append(st["iterations"])
                util.append(st["utilisation"])
            ctrl += int(np.sum(host.outcome.control_steps))
            host_s += time.perf_counter() - t1
        wall = time.perf_counter() - t_start
        return {
            "status": "ok", "part": "gen", "n": n, "devices_seen": len(jax.local_devices()),
            "slots_per_device": cfg.slots, "attempts_per_chunk": cfg.attempts_per_chunk, "groups": args.gen_groups,
            "episodes": kept, "attempts": attempts, "expert_success_rate": succ / max(attempts, 1),
            "episodes_per_hour": kept / wall * 3600, "attempts_per_hour": attempts / wall * 3600,
            "ctrl_steps_per_s": ctrl / wall, "wall_s": wall, "compile_s": compile_s, "house_pool_s": pool_s,
            "host_sample_s": sample_s, "host_finish_write_s": host_s, "device_wait_s": wait_s,
            "chunk_iterations": iters, "mean_utilisation": float(np.mean(util)), "policy_sha256": sha,
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def synthetic_batch(cfg, batch: int, steps: int, seed: int = 0) -> dict:  # noqa: ANN001
    """Host numpy episodes of exactly ``steps`` steps (``bench/navigator.py``'s shapes; numpy,
    so every device count gets the very same numbers)."""
    import numpy as np

    lc, vc = cfg.language, cfg.vision
    rng = np.random.default_rng(seed)
    L = lc.max_len
    n_tok = rng.integers(5, L + 1, batch)
    mask = np.arange(L)[None] < n_tok[:, None]
    ids = np.where(mask, rng.integers(5, lc.vocab_size, (batch, L)), 0).astype(np.int32)
    return {
        "ids": ids, "lang_mask": mask,
        "rgb": rng.standard_normal((batch, steps, vc.image_height, vc.image_width, 3), np.float32),
        "depth": rng.standard_normal((batch, steps, vc.depth_height, vc.depth_width, 1), np.float32),
        "actions": rng.integers(0, cfg.num_actions, (batch, steps)).astype(np.int32),
        "valid": np.ones((batch, steps), bool),
    }


def child_train(args: argparse.Namespace, n: int) -> dict[str, Any]:
    import dataclasses
    import functools

    import jax
    import numpy as np

    from bench.navigator import JAX_PRECISION
    from vln_jax.model import flops as flops_mod
    from vln_jax.model import navigator
    from vln_jax.model.navigator import preset
    from vln_jax.train import optim, parallel
    from vln_jax.train.config import OptimConfig
    from vln_jax.train.loop import train_step

    _jax_setup()
    cfg, ocfg = preset(args.preset), OptimConfig()
    if args.precision == "bf16":
        cfg = dataclasses.replace(cfg, compute_dtype="bfloat16")
    mesh = parallel.data_mesh(jax.devices()[:n])
    row: dict[str, Any] = {"status": "ok", "part": "train", "n": n, "devices_seen": jax.device_count(),
                           "precision": args.precision, "steps": args.steps}
    with jax.default_matmul_precision(JAX_PRECISION[args.precision]):
        p0 = navigator.init(jax.random.key(0), cfg)
        o0 = optim.init(p0, ocfg)
        # (a) throughput: train-batch episodes per device
        gb = args.train_batch * n
        params, opt = parallel.replicate((p0, o0), mesh)
        b = parallel.shard_batch(synthetic_batch(cfg, gb, args.steps, seed=1), mesh)
        key = jax.random.key(1)
        step = functools.partial(train_step, cfg=cfg, ocfg=ocfg)  # the jitted step (its cache serves the curve)
        t0 = time.perf_counter()
        jax.block_until_ready(step(params, opt, b, key))
        compile_s = time.perf_counter() - t0  # first call: compile + one step
        for _ in range(args.warmup - 1):
            jax.block_until_ready(step(params, opt, b, key))
        ts = []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(step(params, opt, b, key))
            ts.append(time.perf_counter() - t0)
        st = float(np.median(ts))
        fl = flops_mod.navigator_flops(cfg, args.steps)["train"] * gb
        row.update(global_batch=gb, batch_per_device=args.train_batch, step_s=st, min_step_s=float(min(ts)),
                   iter_per_s=1.0 / st, samples_per_s=gb * args.steps / st, episodes_per_s=gb / st,
                   tflops=fl / st / 1e12, first_call_s=compile_s)
        del b, step
        # (b) loss curve at one global batch for every device count
        cb = args.curve_batch
        if cb % n:
            row["curve"] = {"status": "skipped", "error": f"curve batch {cb} not divisible by {n} devices"}
        else:
            params, opt = parallel.replicate((p0, o0), mesh)
            bc = parallel.shard_batch(synthetic_batch(cfg, cb, args.steps, seed=2), mesh)
            losses = []
            for i in range(args.curve_iters):
                params, opt, s = train_step(params, opt, bc, jax.random.key(100 + i), cfg=cfg, ocfg=ocfg)
                losses.append(float(s["loss"]))
            row["curve"] = {"status": "ok", "global_batch": cb, "losses": losses}
    mem = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in mem:
        row["peak_gib_device0"] = mem["peak_bytes_in_use"] / 2**30
    return row


# ------------------------------------------------------------------------------ parent


def efficiencies(rows: list[dict[str, Any]], part: str, keys: tuple[str, ...]) -> None:
    """Adds ``<key>_efficiency`` = rate_N / (N x rate_1) to every ok row of ``part`` (in place)."""
    base = next((r for r in rows if r.get("part") == part and r.get("n") == 1 and r.get("status") == "ok"), None)
    for r in rows:
        if r.get("part") != part or r.get("status") != "ok":
            continue
        for k in keys:
            b = None if base is None else base.get(k)
            r[f"{k}_efficiency"] = (r[k] / (r["n"] * b)) if b else None


def curve_diffs(rows: list[dict[str, Any]]) -> None:
    base = next((r for r in rows if r.get("part") == "train" and r.get("n") == 1 and r.get("status") == "ok"
                 and r.get("curve", {}).get("status") == "ok"), None)
    for r in rows:
        c = r.get("curve") if r.get("part") == "train" else None
        if base is None or not c or c.get("status") != "ok":
            continue
        a, b = c["losses"], base["curve"]["losses"]
        c["max_abs_loss_diff_vs_1"] = max(abs(x - y) for x, y in zip(a, b))


def table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for r in rows:
        t = {"part": r.get("part"), "n": r.get("n"), "status": r.get("status")}
        if r.get("part") == "gen":
            t.update(throughput=r.get("episodes_per_hour"), unit="episodes/h",
                     efficiency=r.get("episodes_per_hour_efficiency"),
                     alt=r.get("attempts_per_hour_efficiency"), target=f">= {GEN_TARGET:.0%}",
                     host_s=r.get("host_finish_write_s"), wall_s=r.get("wall_s"))
        else:
            c = r.get("curve") or {}
            t.update(throughput=r.get("samples_per_s"), unit="samples/s", efficiency=r.get("samples_per_s_efficiency"),
                     target=f">= {TRAIN_TARGET:.0%}", curve_diff=c.get("max_abs_loss_diff_vs_1"))
        e = t.get("efficiency")
        t["meets_target"] = None if e is None else bool(e >= (GEN_TARGET if r.get("part") == "gen" else TRAIN_TARGET))
        out.append(t)
    return out


def write_json(path: str, doc: dict[str, Any]) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(path + ".tmp", path)


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                                 allow_abbrev=False)
    ap.add_argument("--devices", default="1,2,4,8", help="comma-separated device counts (1 is always measured)")
    ap.add_argument("--parts", default="gen,train", help=f"comma-separated of {PARTS}")
    ap.add_argument("--preset", default="paper", help="world + navigator preset: paper | small")
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--name", default="scaling", help="JSON file prefix")
    ap.add_argument("--timeout-s", type=float, default=600.0, help="per subprocess")
    ap.add_argument("--seed", type=int, default=0)
    # generation
    ap.add_argument("--gen-batch", type=int, default=1024, help="envs per device")
    ap.add_argument("--gen-chunk-factor", type=int, default=2, help="attempts per chunk = gen-batch x this")
    ap.add_argument("--gen-groups", type=int, default=2, help="timed groups (one chunk per device each)")
    ap.add_argument("--houses", type=int, default=16)
    ap.add_argument("--res", type=int, default=224)
    ap.add_argument("--task", default="r2r")
    ap.add_argument("--policy", default="data/policies/go2_joystick/policy.npz", help="locomotion policy or 'standing'")
    ap.add_argument("--gen-set", action="append", default=[], metavar="KEY=VALUE",
                    help="DatasetConfig override, e.g. task.max_distance=10 (repeatable)")
    # training
    ap.add_argument("--train-batch", type=int, default=2, help="episodes per device")
    ap.add_argument("--steps", type=int, default=64, help="steps per episode")
    ap.add_argument("--precision", default="tf32", help="fp32 | tf32 | bf16")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--curve-batch", type=int, default=0, help="global batch of the loss curve (0: train-batch x lcm)")
    ap.add_argument("--curve-iters", type=int, default=5)
    ap.add_argument("--_child", help=argparse.SUPPRESS)
    ap.add_argument("--_n", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.action_scale = None
    try:
        args.device_counts = sorted({1, *(int(x) for x in args.devices.split(",") if x)})
    except ValueError:
        ap.error(f"--devices {args.devices!r}: comma-separated integers")
    if min(args.device_counts) < 1:
        ap.error("--devices: every count must be >= 1")
    args.part_list = [p for p in args.parts.split(",") if p]
    bad = [p for p in args.part_list if p not in PARTS]
    if bad or not args.part_list:
        ap.error(f"--parts {args.parts!r}: accepted {list(PARTS)}")
    if args.precision not in ("fp32", "tf32", "bf16"):
        ap.error(f"--precision {args.precision!r}: accepted fp32, tf32, bf16")
    for k in ("gen_batch", "gen_chunk_factor", "gen_groups", "houses", "res", "train_batch", "steps", "reps",
              "curve_iters"):
        if getattr(args, k) < 1:
            ap.error(f"--{k.replace('_', '-')}={getattr(args, k)}: must be >= 1")
    for kv in args.gen_set:
        if "=" not in kv:
            ap.error(f"--gen-set {kv!r}: KEY=VALUE")
    if args.curve_batch == 0:
        args.curve_batch = args.train_batch * math.lcm(*args.device_counts)
    return args


def main(argv: list[str] | None = None) -> dict[str, Any] | None:
    args = parse(argv)
    if args._child:  # one part at one device count, in this (restricted) process
        fn = {"probe": lambda: child_probe(), "gen": lambda: child_gen(args, args._n),
              "train": lambda: child_train(args, args._n)}[args._child]
        try:
            r = fn()
        except Exception as e:  # noqa: BLE001 - recorded as the row's status
            import traceback

            traceback.print_exc()
            msg = f"{type(e).__name__}: {str(e)[:600]}"
            oom = "out of memory" in msg.lower() or "resource_exhausted" in msg.lower()
            r = {"status": "oom" if oom else "error", "part": args._child, "n": args._n, "error": msg}
        print(TAG + json.dumps(r), flush=True)
        return r

    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # (the parent never starts JAX anyway)
    passthrough = [a for a in (argv if argv is not None else sys.argv[1:])]
    probe = run_child(["--_child", "probe", *passthrough], child_env(None, ""), min(args.timeout_s, 300))
    if probe.get("status") != "ok":
        raise SystemExit(f"device probe failed: {probe.get('error')}")
    platform = probe["platform"]
    avail = probe["cpu_count"] if platform == "cpu" else probe["local_devices"]
    from bench.common import git_commit

    doc: dict[str, Any] = {
        "benchmark": args.name,
        "device": {"platform": platform, "device_kind": probe["device_kind"], "count": probe["local_devices"],
                   "jax": probe["jax"], "available_for_scaling": avail},
        "commit": git_commit(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "config": {k: v for k, v in vars(args).items() if not k.startswith("_")},
        "targets": {"gen_efficiency": GEN_TARGET, "train_efficiency": TRAIN_TARGET},
        "notes": ("weak scaling: per-device batch fixed; efficiency = throughput_N / (N x throughput_1); each "
                  "(part, N) in its own subprocess restricted to N devices "
                  + ("(CPU: forced host devices sharing the same cores: a code-path check, not a scaling "
                     "measurement)" if platform == "cpu" else "(CUDA_VISIBLE_DEVICES)")
                  + "; NCCL_NVLS_ENABLE=0 in every subprocess"),
        "rows": [],
    }
    tag = probe["device_kind"].replace(" ", "_")
    path = os.path.join(args.out, f"{args.name}_{tag}.json")
    rows = doc["rows"]
    for part in args.part_list:
        for n in args.device_counts:
            if n > avail:
                rows.append({"part": part, "n": n, "status": "skipped",
                             "error": f"only {avail} {'CPU cores' if platform == 'cpu' else 'devices'}"})
                continue
            r = run_child(["--_child", part, "--_n", str(n), *passthrough], child_env(n, platform), args.timeout_s)
            r.setdefault("part", part)
            r.setdefault("n", n)
            rows.append(r)
            print(f"{part} n={n}: {r.get('status')} "
                  + (f"{r.get('episodes_per_hour', r.get('samples_per_s'))!s:.10}" if r.get("status") == "ok"
                     else str(r.get("error", ""))[:300]), flush=True)
            efficiencies(rows, "gen", ("episodes_per_hour", "attempts_per_hour"))
            efficiencies(rows, "train", ("samples_per_s",))
            curve_diffs(rows)
            doc["table"] = table(rows)
            write_json(path, doc)
    from bench.common import print_table

    print_table(doc["table"], ("part", "n", "status", "throughput", "unit", "efficiency", "target", "meets_target",
                               "alt", "curve_diff", "host_s", "wall_s"),
                f"scaling ({platform}, {probe['device_kind']}; gen alt = attempts/h efficiency)")
    print(f"wrote {path}")
    return doc


if __name__ == "__main__":
    main()
