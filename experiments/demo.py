"""The end-to-end demo on CPU (``make demo``): houses, camera frames, a geodesic route, the Go2 in
MJX, then the whole loop: an expert dataset in two houses walked by the shipped locomotion policy,
a short navigator training run, closed-loop evaluation in two unseen houses, and a report.

    python -m experiments.demo --out outputs/demo [--seeds 3,11] [--frames 4] [--preset small]
                               [--episodes 8] [--iterations 30] [--no-pipeline] [--camera.width 128 ...]

Writes, under --out:
  config.json                       the full config used
  scene_<seed>/house.xml|map.png|house.json|frames/   (see experiments/scene.py)
  scene_<seed>/route.png            top-down map with the geodesic route between two objects
  physics.json / physics.png        the Go2 standing in the first house in MJX (trunk height over
                                    time) and pushed into a wall (it stops at the wall)
  dataset/                          expert episodes (native shards, stats.json/png) in 2 houses
  eval_dataset/                     evaluation episodes in 2 other (unseen) houses
  navigator/                        the small-preset training run (checkpoints, log, loss.png)
  eval_<agent>/                     closed-loop results per agent (results.md/json, maps, video,
                                    attention plot for the navigator)
  report.md                         one table: navigator vs oracle / forward baselines
  summary.json                      what was made, timings
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
from tqdm import tqdm

from vln_jax.config import ConfigError, WorldConfig, apply_overrides, preset, save_json


def parse(argv: list[str]) -> tuple[argparse.Namespace, WorldConfig]:
    p = argparse.ArgumentParser(prog="python -m experiments.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="outputs/demo")
    p.add_argument("--seeds", default="3,11", help="comma-separated house seeds")
    p.add_argument("--frames", type=int, default=4, help="frames rendered per house")
    p.add_argument("--preset", default="small")
    p.add_argument("--physics-seconds", type=float, default=2.0)
    p.add_argument("--episodes", type=int, default=8, help="expert training episodes")
    p.add_argument("--eval-episodes", type=int, default=4)
    p.add_argument("--iterations", type=int, default=30, help="navigator training iterations")
    p.add_argument("--policy", default="data/policies/go2_joystick/policy.npz")
    p.add_argument("--no-pipeline", action="store_true", help="only houses, frames and physics")
    args, rest = p.parse_known_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        p.error(f"--seeds={args.seeds!r}: must be comma-separated integers >= 0")
    if not seeds or min(seeds) < 0:
        p.error(f"--seeds={args.seeds!r}: must be comma-separated integers >= 0")
    if args.frames < 0:
        p.error(f"--frames={args.frames}: must be >= 0")
    if not 0 < args.physics_seconds <= 60:
        p.error(f"--physics-seconds={args.physics_seconds}: must be in (0, 60]")
    for name in ("episodes", "eval_episodes", "iterations"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)}: must be >= 1")
    args.seed_list = seeds
    cfg = preset(args.preset)
    if not rest:  # the small preset renders 64 px for tests; the demo shows 128 px frames
        rest = ["camera.width=128", "camera.height=128"]
    return args, apply_overrides(cfg, rest)


def route(house, cfg: WorldConfig, out_png: str) -> dict:
    """Geodesic route from the first object to the farthest reachable object, drawn on the map."""
    import jax.numpy as jnp

    from vln_jax.viz.topdown import save_map
    from vln_jax.world import geodesic

    geo = cfg.geodesic
    grid = geodesic.occupancy_grid(house.to_arrays(), geo)
    objs = house.objects
    a = objs[0]
    goal = geodesic.goal_mask_object(grid, jnp.asarray(a.center), jnp.asarray(a.half), 1.0, geo)
    field = geodesic.distance_field(grid, goal, geo)
    best, best_d, best_xy = None, -1.0, None
    f = np.asarray(field)
    centers = np.asarray(geodesic.cell_centers(grid.origin, geo))
    for o in objs[1:]:
        near = np.asarray(geodesic.goal_mask_object(grid, jnp.asarray(o.center), jnp.asarray(o.half), 1.0, geo))
        vals = np.where(near, f, np.inf)
        k = np.unravel_index(np.argmin(vals), vals.shape)
        if np.isfinite(vals[k]) and vals[k] > best_d:
            best, best_d, best_xy = o, float(vals[k]), centers[k]
    if best is None:
        raise RuntimeError(f"house {house.seed}: no object reachable from {a.name}")
    path = geodesic.shortest_path(field, grid, jnp.asarray(best_xy), geo)
    pts = np.asarray(path.waypoints)[np.asarray(path.valid)]
    save_map(house, out_png, paths=[pts], path_labels=[f"{best.name} -> {a.name}: {float(path.length):.1f} m"],
             free=np.asarray(grid.free), origin=np.asarray(grid.origin), cell_size=geo.cell_size,
             title=f"house {house.seed}: geodesic route")
    return {"from": best.name, "to": a.name, "geodesic_m": float(path.length), "waypoints": int(len(pts))}


def physics_demo(house, cfg: WorldConfig, seconds: float, out: str) -> dict:
    """The Go2 standing in the house in MJX, and pushed at the nearest wall."""
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vln_jax.sim_jit import sim_jit
    from vln_jax.world import physics, robot
    from vln_jax.world.export import free_poses

    world = physics.make_world(cfg.physics)
    scene = house.to_arrays()
    boxes = physics.collision_boxes(scene)
    pose = free_poses(house, cfg, 1, np.random.default_rng(house.seed))[0]
    n = max(1, int(round(seconds / (cfg.physics.timestep * cfg.physics.substeps))))
    ctrl = jnp.asarray(robot.HOME_CTRL, jnp.float32)
    trunk = world.mj_model.body(robot.TRUNK_BODY).id

    @sim_jit
    def run(xy, yaw, push):
        d = physics.reset_data(world, xy, yaw)
        d = d.replace(xfrc_applied=d.xfrc_applied.at[trunk, :3].set(push))

        def body(dd, _):
            dd = physics.control_step(world, dd, ctrl, boxes)
            return dd, dd.qpos[:3]

        return jax.lax.scan(body, d, None, length=n)

    xy, yaw = jnp.asarray(pose[:2], jnp.float32), jnp.asarray(pose[2], jnp.float32)
    t0 = time.perf_counter()
    _, stand = run(xy, yaw, jnp.zeros(3))
    stand = np.asarray(stand)
    wall_time = time.perf_counter() - t0
    push_dir = np.array([np.cos(pose[2]), np.sin(pose[2]), 0.0])
    _, pushed = run(xy, yaw, jnp.asarray(100.0 * push_dir, jnp.float32))
    pushed = np.asarray(pushed)
    t = np.arange(1, n + 1) * cfg.physics.timestep * cfg.physics.substeps
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2), dpi=120)
    ax[0].plot(t, stand[:, 2], label="standing")
    ax[0].plot(t, pushed[:, 2], label="pushed (100 N forward)")
    ax[0].set_xlabel("time (s)")
    ax[0].set_ylabel("trunk height (m)")
    ax[0].legend(fontsize=7)
    travel = (pushed[:, :2] - pose[:2]) @ push_dir[:2]
    ax[1].plot(t, travel)
    ax[1].set_xlabel("time (s)")
    ax[1].set_ylabel("travel along the push (m)")
    fig.suptitle(f"Go2 in MJX, house {house.seed} ({cfg.physics.n_proxies} proxy boxes)", fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "physics.png"))
    plt.close(fig)
    rec = {"house": house.seed, "start_pose": pose.tolist(), "seconds": float(t[-1]),
           "stand_trunk_height_min_max": [float(stand[:, 2].min()), float(stand[:, 2].max())],
           "push_travel_m": float(travel.max()), "first_call_s_incl_compile": wall_time}
    with open(os.path.join(out, "physics.json"), "w") as f:
        json.dump(rec, f, indent=1)
    return rec


def demo_dataset_config(episodes: int, seed: int, policy_sha256: str):  # noqa: ANN201
    """Two small houses, short routes (1-2.5 m, so the CPU demo stays a few minutes), 32 px frames."""
    from vln_jax.config import CameraConfig, GeodesicConfig, SceneConfig
    from vln_jax.data.generate import DatasetConfig
    from vln_jax.nav.env import NavConfig
    from vln_jax.nav.tasks import TaskConfig

    return DatasetConfig(
        episodes=episodes, seed=seed, batch=8, chunk=16, houses=2, policy_sha256=policy_sha256,
        scene=SceneConfig(min_rooms=3, max_rooms=4),
        task=TaskConfig(min_distance=1.0, max_distance=2.5),
        nav=NavConfig(camera=CameraConfig(width=32, height=32), geodesic=GeodesicConfig(grid_size=128),
                      max_control_steps=400))


def pipeline(args: argparse.Namespace, timings: dict) -> dict:
    """Dataset -> navigator training -> closed-loop evaluation -> report (all on CPU)."""
    import dataclasses

    from vln_jax.data import generate as G
    from vln_jax.data import shards as S
    from vln_jax.eval import run as eval_run
    from vln_jax.eval.report import write_markdown  # noqa: F401  (the per-agent reports)
    from vln_jax.locomotion.env import OBS_SIZE
    from vln_jax.locomotion.policy import load_policy
    from vln_jax.model import navigator
    from vln_jax.train import loop
    from vln_jax.train.config import OptimConfig, default_lr

    out = {}
    params, meta = load_policy(args.policy, obs_size=OBS_SIZE)
    sha = S.sha256_file(args.policy)
    for name, n, seed in (("dataset", args.episodes, 0), ("eval_dataset", args.eval_episodes, 1)):
        t0 = time.perf_counter()
        cfg = demo_dataset_config(n, seed, sha)
        cfg = dataclasses.replace(cfg, nav=dataclasses.replace(cfg.nav, action_scale=float(meta["action_scale"])))
        m = G.generate(cfg, os.path.join(args.out, name), params, progress=True,
                       log=lambda msg: tqdm.write(str(msg)))
        out[name] = {"episodes": m.episodes if hasattr(m, "episodes") else n,
                     "expert_success_rate": m.successes / max(m.attempts, 1), "attempts": m.attempts}
        timings[name] = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_dir = os.path.join(args.out, "navigator")
    from vln_jax.train.interrupt import TrainingStopped

    try:
        res = loop.train(navigator.preset("small"), os.path.join(args.out, "dataset"), run_dir,
                         iterations=args.iterations, batch_size=4, val_every=10, ckpt_every=10,
                         seed=0, optim_cfg=OptimConfig(lr=default_lr("small")))
    except TrainingStopped as e:  # SIGTERM: checkpointed; make demo again resumes there
        print(e)
        sys.exit(e.exit_code)
    out["navigator"] = {"run": run_dir, "val": res.get("val")}
    timings["train_navigator"] = time.perf_counter() - t0
    rows = {}
    for agent in ("navigator", "oracle", "forward"):
        t0 = time.perf_counter()
        ecfg = eval_run.EvalConfig(
            data=os.path.join(args.out, "eval_dataset"), split="unseen", agent=agent,
            checkpoint=run_dir if agent == "navigator" else "", episodes=args.eval_episodes, batch=4,
            out=os.path.join(args.out, f"eval_{agent}"), videos=1 if agent == "navigator" else 0, maps=2,
            policy=args.policy)
        r = eval_run.evaluate(ecfg, log=lambda msg: tqdm.write(str(msg)), progress=True)
        rows[agent] = r
        timings[f"eval_{agent}"] = time.perf_counter() - t0
    out["eval"] = {a: _headline(r) for a, r in rows.items()}
    out["report"] = write_demo_report(os.path.join(args.out, "report.md"), out, timings)
    print(f"report: {out['report']}")
    return out


def _headline(r: dict) -> dict:
    """SR / OSR / SPL / progress / NE of one evaluate() result (first mount)."""
    summ = r.get("summary") or {}
    if isinstance(summ, dict) and summ and all(isinstance(v, dict) for v in summ.values()):
        summ = next(iter(summ.values()))
    keys = ("sr", "osr", "spl", "progress", "ne", "success", "oracle_success", "episodes")
    return {k: summ[k] for k in keys if k in summ}


def write_demo_report(path: str, out: dict, timings: dict) -> str:
    lines = ["# vln_jax demo report", "",
             "Expert data in 2 houses walked by the shipped locomotion policy, a short small-preset",
             "navigator training run, closed-loop evaluation in unseen houses (CPU). Tiny on",
             "purpose: this shows the pipeline, not a result.", ""]
    for name in ("dataset", "eval_dataset"):
        d = out[name]
        lines.append(f"- {name}: {d['episodes']} episodes, expert success "
                     f"{100 * d['expert_success_rate']:.0f}% over {d['attempts']} attempts")
    lines += ["", "| agent | " + " | ".join(sorted({k for r in out["eval"].values() for k in r})) + " |"]
    keys = sorted({k for r in out["eval"].values() for k in r})
    lines.append("| --- |" + " --- |" * len(keys))
    for agent, r in out["eval"].items():
        lines.append(f"| {agent} | " + " | ".join(f"{r[k]:.3g}" if isinstance(r.get(k), float) else str(r.get(k, ""))
                                                  for k in keys) + " |")
    ev = out["eval"]
    if ev.get("forward", {}).get("success") is not None and ev.get("forward", {}).get("success") >= max(
            r.get("success", 0.0) for r in ev.values()):
        lines += ["", "Always-forward does as well as every agent here: the demo's routes are 1-2.5 m",
                  "and the navigator trains for a few iterations, so this shows the pipeline, not a result."]
    lines += ["", "Per-agent reports, maps, the navigator's video and attention plot: `eval_<agent>/`.",
              "", "Timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()), ""]
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> dict:
    try:
        args, cfg = parse(sys.argv[1:] if argv is None else argv)
    except ConfigError as e:
        sys.exit(f"config error: {e}")
    from vln_jax.world.export import write_scene

    os.makedirs(args.out, exist_ok=True)
    save_json(cfg, os.path.join(args.out, "config.json"))
    summary: dict = {"out": args.out, "scenes": [], "timings_s": {}}
    t0 = time.perf_counter()
    houses = []
    for seed in tqdm(args.seed_list, desc="houses (MJCF, map, frames)", unit="house"):
        d = os.path.join(args.out, f"scene_{seed}")
        os.makedirs(d, exist_ok=True)
        res = write_scene(seed, cfg, d, n_frames=args.frames)
        house = res.pop("house")
        houses.append(house)
        res["route"] = route(house, cfg, os.path.join(d, "route.png"))
        res.update(rooms=[r.name for r in house.rooms], objects=len(house.objects))
        summary["scenes"].append(res)
    summary["timings_s"]["scenes"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with tqdm(total=1, desc="MJX: Go2 in the first house", unit="run") as bar:
        summary["physics"] = physics_demo(houses[0], cfg, args.physics_seconds, args.out)
        bar.update()
    summary["timings_s"]["physics"] = time.perf_counter() - t0
    if not args.no_pipeline:
        summary["pipeline"] = pipeline(args, summary["timings_s"])
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps(summary, indent=1))
    return summary


if __name__ == "__main__":
    main()
