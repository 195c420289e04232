"""Closed-loop evaluation benchmark: episodes/s with the navigator in the loop, and where the time goes.

    python -m experiments.benchmark eval [--batches 256,1024,4096] [--navigator paper|small]
        [--preset paper|small] [--res 224] [--houses 8] [--decisions 8] [--reps 3]
        [--policy PATH|standing] [--precision float32|bfloat16] [--out bench/results]
        [config overrides of the dataset config, e.g. --task.max_distance 10]

Per batch B (episodes rolled out together, each in one of ``--houses`` houses, R2R tasks
sampled as the dataset generator samples them), with a randomly initialised navigator of the
``--navigator`` preset (throughput does not depend on the weights):

  whole       the evaluation rollout (``closed_loop.make_rollout``: language encoding, then per
              decision the navigator step, 20 control steps of the locomotion policy + MJX, the
              env's bookkeeping and the camera render) over ``--decisions`` decisions, timed;
              ``s_per_decision`` = its time / decisions
  model       jit(vmap(navigator agent ``act``)) on B observations: preprocessing, ResNet +
              depth CNN, one LXRT step, the action head
  physics     jit(vmap(nav.step)) with the env's frame dropped (XLA removes its render): policy
              + MJX + bookkeeping
  render      jit(vmap(nav.observe)): RGB, depth and semantic at the camera pose
  language    jit(vmap(agent init)): BERT over the instruction, once per episode

A rollout always runs the full decision budget T (``closed_loop.num_decisions``, 160 for
3200 control steps; finished episodes are frozen, not skipped), so the episodes/s of an
evaluation is ``B / (s_per_decision * T + language)`` (``episodes_per_s``), and
``s_for_1000_episodes`` is 1000 divided by it (the issue's target: <= 600 s on one H100).
``split`` gives model / physics / render as fractions of their sum, and ``overhead_frac`` the
part of the whole decision not in the three (scan, gathers, fusion differences; negative when
fusion makes the whole cheaper than its parts). ``--skip-whole`` times only the parts (a short
GPU call); ``s_per_decision`` is then their sum. A row that fails (e.g. out of memory) records
its error and the other rows go on; JSON ``bench/results/eval_<device>.json`` after every row.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import device_info, peak_fp32, print_table, time_fn, write_result


def _cfg(args, rest, batch: int):  # noqa: ANN001, ANN202
    from experiments.generate_dataset import build_config
    from vln_jax import config as C

    ns = argparse.Namespace(episodes=10**8, seed=args.seed, batch=batch, chunk=batch, houses=args.houses,
                            store_images=False, task="r2r", preset=args.preset)
    cfg = build_config(ns, rest)
    cam = dataclasses.replace(cfg.nav.camera, width=args.res, height=args.res)
    return dataclasses.replace(cfg, nav=dataclasses.replace(cfg.nav, camera=cam)), C


def episode_tables(pool, cfg, batch: int, max_len: int):  # noqa: ANN001, ANN201
    """Evaluation tables of ``batch`` R2R attempts sampled as the generator samples them."""
    from vln_jax.data import generate as G
    from vln_jax.eval import episodes as E

    atts = [G.sample_attempt(pool, cfg, i) for i in range(batch)]
    arr = G.attempt_arrays(pool, cfg, atts)
    rng = np.random.default_rng(0)
    ids = rng.integers(5, 100, (batch, max_len)).astype(np.int32)
    n_tok = rng.integers(12, max_len, batch)
    mask = np.arange(max_len)[None] < n_tok[:, None]
    ids[:, 0] = 2
    ids = np.where(mask, ids, 0)
    return E.Tables(jax.tree.map(jnp.asarray, pool.scenes), jnp.asarray(pool.free), jnp.asarray(pool.fields),
                    jnp.asarray(arr.house), jnp.asarray(arr.rows), jnp.asarray(arr.n_subtasks),
                    jnp.asarray(arr.start), jnp.asarray(ids), jnp.asarray(mask))


_PARTS: dict[tuple, dict] = {}


def part_fns(cfg, policy, policy_sha: str, ncfg) -> dict:  # noqa: ANN001
    """The env, the agent and the jitted parts (reset, init, model, physics, render, language),
    built once per (physics, nav, policy, navigator) config: a second run in the same process (a
    --skip-whole call after a whole one, or another batch) reuses their traces."""
    from vln_jax.eval import closed_loop as cl
    from vln_jax.nav import env as nav
    from vln_jax.nav.expert import FORWARD
    from vln_jax.sim_jit import sim_jit
    from vln_jax.world import physics

    key = (cfg.physics, cfg.nav, policy_sha, ncfg)
    if key not in _PARTS:
        env = nav.NavEnv(physics.make_world(cfg.physics), policy, cfg.nav)
        agent = cl.navigator_agent(ncfg, long_horizon=False)
        _PARTS[key] = {
            "env": env, "agent": agent,
            # the simulation parts with sim_jit's options, as the whole rollout (closed_loop's)
            "reset": sim_jit(jax.vmap(lambda e: nav.reset(env, e.scene, e.fields, e.n_subtasks, e.start))),
            # the navigator's params are arguments (as in the whole rollout), not constants folded in
            "init": jax.jit(jax.vmap(agent.init, in_axes=(None, 0))),
            "model": jax.jit(jax.vmap(lambda p, c, s, k: agent.act(p, c, s, k)[1], in_axes=(None, 0, 0, 0))),
            "physics": sim_jit(jax.vmap(lambda s: nav.step(env, s, jnp.int32(FORWARD), with_frame=False).data.qpos)),
            "render": sim_jit(jax.vmap(lambda s: nav.observe(env, s.data, s.scene, s.cam_offset))),
            "language": jax.jit(jax.vmap(lambda p, e: agent.init(p, e)[0], in_axes=(None, 0))),
        }
    return _PARTS[key]


def model_flops(ncfg) -> dict[str, int]:  # noqa: ANN001
    """Analytic forward FLOPs per episode (``vln_jax.model.flops``) of the two navigator parts the
    benchmark times: ``model`` = one decision of the closed-loop agent (ResNet + depth CNN on one
    frame, one LXRT step with its language key / value projections, which the closed-loop agent
    recomputes every decision, pooler and action head), ``language`` = the episode's init (BERT
    over the instruction)."""
    from vln_jax.model import flops as F

    one = F.navigator_flops(ncfg, 1)
    return {"model": one["resnet"] + one["depth"] + one["fusion"], "language": one["language"]}


def add_flop_rates(row: dict, flops: dict[str, int], info: dict, precision: str) -> dict:
    """Achieved TFLOP/s of the timed model and language parts (B x FLOPs per episode / time) and,
    in float32 (JAX_DEFAULT_MATMUL_PRECISION=highest, no TF32), their fraction of the device's fp32
    datasheet peak (None off the known GPUs or in bfloat16)."""
    peak = peak_fp32(info) if precision == "float32" else None
    for part in ("model", "language"):
        achieved = flops[part] * row["batch"] / row[f"{part}_s"]
        row[f"{part}_gflop_per_episode"] = flops[part] / 1e9
        row[f"{part}_tflop_per_s"] = achieved / 1e12
        row[f"{part}_fp32_peak_frac"] = None if peak is None else achieved / peak
    return row


def run_batch(args, cfg, pool, policy, ncfg, params, batch: int, partial=None, policy_sha: str = "") -> dict:  # noqa: ANN001
    """One row; ``partial(row)`` is called with the whole-rollout numbers before the parts are
    compiled (a run cut by a time limit then still has them)."""
    from vln_jax.eval import closed_loop as cl
    from vln_jax.eval import episodes as E
    from vln_jax.eval.run import slim_rollout

    fns = part_fns(cfg, policy, policy_sha or str(id(policy)), ncfg)
    env, agent = fns["env"], fns["agent"]
    tb = episode_tables(pool, cfg, batch, ncfg.language.max_len)
    idx = jnp.arange(batch, dtype=jnp.int32)
    key = jax.random.key(0)
    budget = cl.num_decisions(cfg.nav)
    row: dict = {"batch": batch, "res": args.res, "decisions": args.decisions, "budget_decisions": budget}

    if not args.skip_whole:
        whole = slim_rollout(cl.make_rollout(env, agent, decisions=args.decisions))
        t = time_fn(lambda: whole(params, tb, idx, key), reps=args.reps, label=f"B={batch} whole rollout")
        row["whole_s"] = t["min_s"]
        row["whole_compile_s"] = t["first_call_s"] - t["min_s"]
        row["s_per_decision"] = t["min_s"] / args.decisions
        if partial is not None:
            partial({**row, "status": "partial (whole rollout only)",
                     "episodes_per_s_without_language": batch / (row["s_per_decision"] * budget)})

    ep = E.gather(tb, idx)
    states = fns["reset"](ep)
    carry = fns["init"](params, ep)
    keys = jax.random.split(key, batch)
    model, phys, rend, lang = fns["model"], fns["physics"], fns["render"], fns["language"]
    for name, fn in (("model", lambda: model(params, carry, states, keys)), ("physics", lambda: phys(states)),
                     ("render", lambda: rend(states)), ("language", lambda: lang(params, ep))):
        tt = time_fn(fn, reps=args.reps, label=f"B={batch} {name}")
        row[f"{name}_s"] = tt["min_s"]
        row[f"{name}_compile_s"] = tt["first_call_s"] - tt["min_s"]
    parts = row["model_s"] + row["physics_s"] + row["render_s"]
    row["split"] = {k: row[f"{k}_s"] / parts for k in ("model", "physics", "render")}
    row["model_frac"], row["physics_frac"], row["render_frac"] = (row["split"][k] for k in ("model", "physics",
                                                                                           "render"))
    if args.skip_whole:  # no whole rollout timed: the parts' sum stands in for a decision (said in the row)
        row["s_per_decision"] = parts
        row["s_per_decision_from"] = "sum of the parts (--skip-whole; no whole rollout timed)"
    else:
        row["overhead_frac"] = (row["s_per_decision"] - parts) / row["s_per_decision"]
    ep_s = batch / (row["s_per_decision"] * budget + row["language_s"])
    row["episodes_per_s"] = ep_s
    row["s_for_1000_episodes"] = 1000.0 / ep_s
    row["decisions_per_s"] = batch / row["s_per_decision"]
    row["ctrl_steps_per_s"] = row["decisions_per_s"] * cfg.nav.steps_per_action
    mem = jax.devices()[0].memory_stats() or {}
    row["peak_gib"] = mem.get("peak_bytes_in_use", 0) / 2**30
    add_flop_rates(row, model_flops(ncfg), device_info(), args.precision)
    row["status"] = "ok"
    return row


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                                 allow_abbrev=False)
    ap.add_argument("--batches", default="256,1024,4096")
    ap.add_argument("--navigator", default="paper", help="navigator preset: paper | small")
    ap.add_argument("--precision", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--preset", default="paper", help="world preset of the houses / camera: paper | small")
    ap.add_argument("--res", type=int, default=224)
    ap.add_argument("--houses", type=int, default=8)
    ap.add_argument("--decisions", type=int, default=8, help="decisions of the timed whole rollout")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--skip-whole", action="store_true",
                    help="time only the parts (model / physics / render / language), not the whole rollout; "
                         "s_per_decision is then their sum")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policy", default="data/policies/go2_joystick/policy.npz")
    ap.add_argument("--out", default="bench/results")
    args, rest = ap.parse_known_args(argv)
    jax.config.update("jax_default_matmul_precision", "highest")
    from experiments.generate_dataset import load_policy
    from vln_jax.data import generate as G
    from vln_jax.model import navigator

    policy, sha, scale = load_policy(args.policy)
    if scale is not None:
        rest = [*rest, "--nav.action_scale", str(scale)]
    batches = [int(b) for b in args.batches.split(",") if b]
    cfg, C = _cfg(args, rest, batches[0])
    t0 = time.perf_counter()
    pool = G.build_pool(cfg, print)
    pool_s = time.perf_counter() - t0
    ncfg = dataclasses.replace(navigator.preset(args.navigator), compute_dtype=args.precision)
    params = navigator.init(jax.random.key(0), ncfg)
    info = device_info()
    print(f"device {info['device_kind']}; policy {args.policy} ({sha[:12]}); navigator {args.navigator} "
          f"({args.precision}); house pool {pool_s:.1f} s")
    rows: list[dict] = []
    cols = ["batch", "res", "status", "episodes_per_s", "s_for_1000_episodes", "s_per_decision", "model_s",
            "physics_s", "render_s", "language_s", "model_tflop_per_s", "model_fp32_peak_frac", "model_frac", "physics_frac", "render_frac", "overhead_frac",
            "whole_compile_s", "peak_gib"]
    payload: dict = {}
    def save(rows: list[dict]) -> dict:
        doc = {"config": C.to_dict(cfg), "navigator": dataclasses.asdict(ncfg), "args": vars(args),
               "overrides": rest, "policy_sha256": sha, "house_pool_s": pool_s, "rows": rows}
        write_result("eval", doc, args.out)
        return doc

    for b in batches:
        try:
            rows.append(run_batch(args, cfg, pool, policy, ncfg, params, b, partial=lambda r: save([*rows, r]),
                                  policy_sha=sha))
        except Exception as e:  # noqa: BLE001  (an OOM at one batch must not lose the other rows)
            rows.append({"batch": b, "res": args.res, "status": "error", "error": repr(e)[:2000]})
        print_table(rows, cols, "closed-loop evaluation (navigator in the loop)")
        payload = save(rows)
    return payload


if __name__ == "__main__":
    main()
