"""Dataset benchmark: expert episodes per hour end to end, vs bare physics in the same run.

    python -m experiments.benchmark dataset [--batches 1024,4096,8192] [--chunk-factor 2]
        [--houses 16] [--res 224] [--task r2r] [--policy PATH|standing] [--chunks 1]
        [--out bench/results] [--preset paper] [config overrides, e.g. --task.max_distance 10]

Per batch B (envs stepped together): one Generator (the house pool is shared by all batches)
compiled ahead of time (``compile_s``), then ``--chunks`` chunks of ``B x chunk-factor`` attempts
through the same pipeline as ``generate_dataset`` (task sampling on the host while the device
rolls out the previous chunk; physics + policy + the PD expert + rendering at ``res`` x ``res``
+ semantic tags + depth statistics on device; instruction writing, tokenising and shard
writing on the host), timed wall clock from the first launch to the last shard on disk:

  episodes_per_hour   kept (successful) expert episodes / wall time
  attempts_per_hour   attempts / wall time; expert_success_rate = episodes / attempts
  ctrl_steps_per_s    50 Hz control steps simulated for the attempts / wall time
  utilisation         slot-iterations that stepped an env / (loop iterations x B): the tail of a
                      chunk (its last attempts, failures run to the budget) leaves slots idle

Bare physics, same B and houses, same run: a jitted scan of ``--physics-decisions`` decisions
of the nav env's step (locomotion policy + MJX, the env's own frame dropped, so no rendering and
no expert) and of MJX alone (home joint targets, no policy):

  frac_of_policy_physics  ctrl_steps_per_s / (policy + physics control steps/s)
  frac_of_bare_physics    ctrl_steps_per_s / (MJX-only control steps/s)

With ``--policy standing`` (no trained policy) nothing walks: the numbers are the pipeline's
cost per attempt/decision, not expert episodes (R2R attempts then fail and run to the budget).
JSON: ``bench/results/dataset_<device>.json``, rewritten after every batch.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import device_info, print_table, write_result


def _cfg(args, rest, batch: int):  # noqa: ANN001, ANN202
    from experiments.generate_dataset import build_config

    ns = argparse.Namespace(episodes=10**8, seed=args.seed, batch=batch, chunk=batch * args.chunk_factor,
                            houses=args.houses, store_images=False, task=args.task, preset=args.preset)
    from vln_jax import config as C

    cfg = build_config(ns, rest)
    cam = dataclasses.replace(cfg.nav.camera, width=args.res, height=args.res)
    return dataclasses.replace(cfg, nav=dataclasses.replace(cfg.nav, camera=cam)), C


def bare_physics(gen, decisions: int, reps: int = 2) -> dict:  # noqa: ANN001
    """Control steps/s of (policy + MJX) and of MJX alone for the generator's B slots."""
    from vln_jax.data.generate import _strip
    from vln_jax.nav import env as nav
    from vln_jax.nav.expert import FORWARD
    from vln_jax.world import physics, robot

    cfg, b = gen.cfg, gen.cfg.slots
    atts, arr = gen.chunk_inputs(0)
    arr = jax.tree.map(lambda x: jnp.asarray(x[:b]), arr)
    env = nav.NavEnv(gen.world, gen.policy, cfg.nav)

    def init(tables, att):
        def one(i):
            scene = jax.tree.map(lambda x: x[att.house[i]], tables.scenes)
            return _strip(nav.reset(env, scene, tables.fields[att.rows[i]], att.n_subtasks[i], att.start[i],
                                    with_frame=False))

        return jax.vmap(one)(jnp.arange(b))

    @jax.jit
    def with_policy(tables, att, st):
        full = st._replace(fields=tables.fields[att.rows])

        def dec(s, _):
            s = jax.vmap(lambda x: _strip(nav.step(env, x._replace(done=jnp.bool_(False)), jnp.int32(FORWARD),
                                                   with_frame=False)))(s)
            return s._replace(fields=full.fields), None

        s, _ = jax.lax.scan(dec, full, None, length=decisions)
        return s.data.qpos

    @jax.jit
    def mjx_only(st):
        ctrl = jnp.asarray(robot.HOME_CTRL, jnp.float32)

        def ctl(d, _):
            return jax.vmap(lambda dd, bx: physics.control_step(gen.world, dd, ctrl, bx))(d, st.boxes), None

        d, _ = jax.lax.scan(ctl, st.data, None, length=decisions * cfg.nav.steps_per_action)
        return d.qpos

    st = jax.jit(init)(gen.tables, arr)
    out = {}
    for name, fn, args in (("policy_physics", with_policy, (gen.tables, arr, st)), ("mjx_only", mjx_only, (st,))):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        first = time.perf_counter() - t0
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            ts.append(time.perf_counter() - t0)
        steps = b * decisions * cfg.nav.steps_per_action
        out[name] = {"ctrl_steps_per_s": steps / min(ts), "compile_s": first - min(ts), "median_s": float(np.median(ts))}
    return out


def run_batch(args, rest, batch: int, pool, policy) -> dict:  # noqa: ANN001
    from vln_jax.data import generate as G
    from vln_jax.data import shards as S
    from vln_jax.model.tokenizer import Tokenizer

    cfg, _ = _cfg(args, rest, batch)
    tmp = tempfile.mkdtemp(prefix="bench_dataset_")
    try:
        vocab = G.ensure_vocab(tmp, None)
        gen = G.Generator(cfg, policy, pool, tokenizer=Tokenizer.from_vocab(vocab), live_progress=False)
        atts0, arr0 = gen.chunk_inputs(0)
        t0 = time.perf_counter()
        dev_arr = jax.tree.map(jnp.asarray, arr0)
        compiled = gen._rollout.lower(gen.policy, gen.tables, dev_arr, jnp.int32(0),
                                        G.need_arg(cfg, None)).compile()
        compile_s = time.perf_counter() - t0
        print(f"  B={batch}: rollout compiled in {compile_s:.1f} s; running {cfg.attempts_per_chunk} attempts x "
              f"{args.chunks} chunk(s)", flush=True)
        gen._rollout = compiled
        # the timed pipeline: launch k, sample k + 1 on the host, wait, launch k + 1, finish + write k
        t_start = time.perf_counter()
        sample_s = 0.0
        pending = (atts0, gen.launch(arr0))
        kept = attempts = succ = decisions = ctrl = iters = busy = kept_actions = 0
        host_s = 0.0
        for k in range(args.chunks):
            atts, dev = pending
            t1 = time.perf_counter()
            nxt = gen.chunk_inputs(k + 1) if k + 1 < args.chunks else None
            sample_s += time.perf_counter() - t1
            jax.block_until_ready(dev)
            pending = (nxt[0], gen.launch(nxt[1])) if nxt is not None else None
            t1 = time.perf_counter()
            eps, st = gen.finish(atts, dev, kept, 10**9)
            if eps:
                S.write_shard(os.path.join(tmp, G.shard_name(k)), eps)
            host_s += time.perf_counter() - t1
            oc = jax.device_get(dev.outcome)
            kept += len(eps)
            kept_actions += sum(e.num_actions for e in eps)
            attempts += st["attempts"]
            succ += st["successes"]
            decisions += int(np.sum(oc.n_actions))
            ctrl += int(np.sum(oc.control_steps))
            iters += st["iterations"]
            busy += int(dev.busy)
        wall = time.perf_counter() - t_start
        row = {
            "batch": batch, "chunk": cfg.attempts_per_chunk, "chunks": args.chunks, "res": args.res,
            "episodes": kept, "attempts": attempts, "expert_success_rate": succ / max(attempts, 1),
            "episodes_per_hour": kept / wall * 3600, "attempts_per_hour": attempts / wall * 3600,
            "decisions_per_s": decisions / wall, "ctrl_steps_per_s": ctrl / wall, "wall_s": wall,
            "compile_s": compile_s, "host_sample_s": sample_s, "host_finish_write_s": host_s,
            "iterations": iters, "utilisation": busy / max(1, iters * cfg.slots),
            "mean_actions_per_episode": kept_actions / kept if kept else None,
        }
        print(f"  B={batch}: {attempts} attempts, {kept} kept in {wall:.1f} s; timing bare physics", flush=True)
        phys = bare_physics(gen, args.physics_decisions)
        row["policy_physics_ctrl_steps_per_s"] = phys["policy_physics"]["ctrl_steps_per_s"]
        row["mjx_only_ctrl_steps_per_s"] = phys["mjx_only"]["ctrl_steps_per_s"]
        row["frac_of_policy_physics"] = row["ctrl_steps_per_s"] / row["policy_physics_ctrl_steps_per_s"]
        row["frac_of_bare_physics"] = row["ctrl_steps_per_s"] / row["mjx_only_ctrl_steps_per_s"]
        row["bare_physics"] = phys
        mem = jax.devices()[0].memory_stats() or {}
        row["peak_gib"] = mem.get("peak_bytes_in_use", 0) / 2**30
        return row
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def check_determinism(args, rest, pool, policy) -> dict:  # noqa: ANN001
    """On this device: the same small dataset twice (same seed) -> the same dataset_hash?, and its
    stored frames == frames re-rendered from the stored poses? (keep_failures, so a standing
    policy also gives episodes.)"""
    from vln_jax.data import generate as G
    from vln_jax.data import rerender
    from vln_jax.data import shards as S

    cfg, _ = _cfg(args, rest, args.check_batch)
    cfg = dataclasses.replace(cfg, episodes=args.check_batch * 2, chunk=args.check_batch * 2, store_images=True,
                              keep_failures=True)
    hashes, roots = [], []
    tmp = tempfile.mkdtemp(prefix="bench_det_")
    try:
        t0 = time.perf_counter()
        for i in range(2):
            root = os.path.join(tmp, f"run{i}")
            m = G.generate(cfg, root, policy, progress=False, pool=pool, log=lambda *_: None)
            hashes.append(m.dataset_hash())
            roots.append(root)
        stored, _ = S.load_dataset(roots[0], images=True)
        bare, _ = S.load_dataset(roots[0], images=False)
        rerender.attach_images(bare, cfg.scene, cfg.nav.geodesic, cfg.nav.camera, batch=256)
        same = {k: float(np.mean([np.array_equal(a.images[k], b.images[k]) for a, b in zip(stored, bare)]))
                for k in ("rgb", "depth", "semantic")}
        diff_px = {k: int(sum(int(np.sum(a.images[k] != b.images[k])) for a, b in zip(stored, bare)))
                   for k in ("rgb", "depth", "semantic")}
        return {"batch": args.check_batch, "episodes": len(stored), "same_hash": hashes[0] == hashes[1],
                "hashes": hashes, "rerender_equal_fraction": same, "rerender_differing_values": diff_px,
                "seconds": time.perf_counter() - t0}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                                 allow_abbrev=False)
    ap.add_argument("--batches", default="1024,4096,8192")
    ap.add_argument("--chunk-factor", type=int, default=2, help="attempts per chunk = batch x this")
    ap.add_argument("--chunks", type=int, default=1, help="timed chunks per batch")
    ap.add_argument("--houses", type=int, default=16)
    ap.add_argument("--res", type=int, default=224)
    ap.add_argument("--task", default="r2r")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--policy", default="data/policies/go2_joystick/policy.npz")
    ap.add_argument("--physics-decisions", type=int, default=4)
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--check-batch", type=int, default=0,
                    help="also check determinism and bit-identical re-rendering on this device at this batch")
    args, rest = ap.parse_known_args(argv)
    jax.config.update("jax_default_matmul_precision", "highest")
    from experiments.generate_dataset import load_policy
    from vln_jax.data import generate as G

    policy, sha, scale = load_policy(args.policy)
    if scale is not None:
        rest = [*rest, "--nav.action_scale", str(scale)]
    batches = [int(b) for b in args.batches.split(",") if b]
    cfg0, C = _cfg(args, rest, batches[0])
    t0 = time.perf_counter()
    pool = G.build_pool(cfg0, print)
    pool_s = time.perf_counter() - t0
    info = device_info()
    print(f"device {info['device_kind']}; policy {args.policy} ({sha[:12]}); house pool {pool_s:.1f} s")
    rows = []
    cols = ["batch", "chunk", "res", "episodes", "attempts", "expert_success_rate", "episodes_per_hour",
            "attempts_per_hour", "ctrl_steps_per_s", "utilisation", "frac_of_policy_physics", "frac_of_bare_physics",
            "compile_s", "wall_s", "peak_gib"]
    for b in batches:
        rows.append(run_batch(args, rest, b, pool, policy))
        print_table(rows, cols, "dataset generation, end to end")
        payload = {"config": C.to_dict(_cfg(args, rest, b)[0]), "args": vars(args), "overrides": rest,
                   "policy_sha256": sha, "house_pool_s": pool_s, "rows": rows}
        write_result("dataset", payload, args.out)
    if args.check_batch:
        payload["device_checks"] = check_determinism(args, rest, pool, policy)
        print("device checks:", payload["device_checks"])
        write_result("dataset", payload, args.out)
