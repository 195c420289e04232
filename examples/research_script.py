"""A research script on the jitted pieces of vln_jax (the README shows it; tests/test_examples.py
runs it, so the documented API cannot rot).

    python examples/research_script.py [--houses 2] [--decisions 4] [--size 32]

Generates houses, builds geodesic goal fields, renders what the robots see, resets a batch of
navigation envs (one house each) and steps them, runs an (untrained) navigator in closed loop,
and scores the episodes with the benchmark metrics.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.config import CameraConfig, GeodesicConfig, PhysicsConfig
from vln_jax.eval import closed_loop
from vln_jax.locomotion.policy import load_policy
from vln_jax.model import navigator
from vln_jax.nav import env as nav
from vln_jax.nav import metrics
from vln_jax.sim_jit import sim_jit
from vln_jax.world import geodesic, physics, render
from vln_jax.world.scene import generate_house
from vln_jax.world.scene_arrays import stack

POLICY = "data/policies/go2_joystick/policy.npz"


def open_floor_start(grid: geodesic.Grid, field: jax.Array, geo: GeodesicConfig) -> np.ndarray:
    """A start (x, y, yaw) on open floor (11x11 free neighbourhood), 3+ m from the goal."""
    clear = geodesic.open_floor(grid.free)  # [G, G] free cells with a free 11x11 neighbourhood
    f = np.asarray(field)
    ij = np.argwhere(clear & np.isfinite(f) & (f > 3.0))[0]
    xy = np.asarray(geodesic.cell_centers(grid.origin, geo))[tuple(ij)]
    return np.array([xy[0], xy[1], 0.0], np.float32)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--houses", type=int, default=2)
    ap.add_argument("--decisions", type=int, default=4)
    ap.add_argument("--size", type=int, default=32, help="camera resolution (pixels)")
    ap.add_argument("--policy", default=POLICY, help="locomotion policy .npz")
    args = ap.parse_args(argv)
    geo = GeodesicConfig()
    cam = CameraConfig(width=args.size, height=args.size)

    # 1. houses -> arrays, occupancy grids, a goal field to each house's first object
    houses = [generate_house(seed) for seed in range(args.houses)]
    scenes = [h.to_arrays() for h in houses]
    grids = [geodesic.occupancy_grid(s, geo) for s in scenes]
    fields, starts = [], []
    for h, g in zip(houses, grids):
        o = h.objects[0]
        goal = geodesic.goal_mask_object(g, jnp.asarray(o.center), jnp.asarray(o.half), 1.0, geo)
        field = geodesic.distance_field(g, goal, geo)  # [G, G] metres
        fields.append(jnp.stack([field] * nav.MAX_SUBTASKS))
        starts.append(open_floor_start(g, field, geo))

    # 2. the renderer on its own: what each robot would see at its start
    from vln_jax.world import camera

    pos, quat = jax.vmap(lambda s: camera.camera_pose(
        jnp.array([s[0], s[1], 0.3]), jnp.array([jnp.cos(s[2] / 2), 0, 0, jnp.sin(s[2] / 2)]), cam.mount))(
        jnp.asarray(np.stack(starts)))
    frames = render.render_batch_jit(stack(scenes), pos, quat, cam)
    print("frames:", frames.rgb.shape, frames.depth.shape, "valid:", np.asarray(frames.valid))

    # 3. nav env + shipped locomotion policy; a batch of episodes
    policy, meta = load_policy(args.policy)
    cfg = nav.NavConfig(camera=cam, action_scale=float(meta["action_scale"]),
                        max_control_steps=20 * args.decisions)
    env = nav.NavEnv(physics.make_world(PhysicsConfig()), policy, cfg)
    ncfg = navigator.preset("small")
    ids = np.zeros((args.houses, ncfg.language.max_len), np.int32)
    ids[:, :4] = [2, 100, 101, 3]  # [CLS] two tokens [SEP] (an untrained navigator, any ids do)
    episodes = closed_loop.EpisodeInputs(
        scene=stack(scenes), free=jnp.stack([g.free for g in grids]), fields=jnp.stack(fields),
        n_subtasks=jnp.ones(args.houses, jnp.int32), start=jnp.asarray(np.stack(starts)),
        ids=jnp.asarray(ids), lang_mask=jnp.asarray(ids > 0))

    # 4. one-by-one reset / step (pure functions, jit + vmap)
    reset = sim_jit(jax.vmap(lambda sc, fi, n, st: nav.reset(env, sc, fi, n, st)))
    step = sim_jit(jax.vmap(lambda s, a: nav.step(env, s, a)))
    state = reset(episodes.scene, episodes.fields, episodes.n_subtasks, episodes.start)
    state = step(state, jnp.full(args.houses, 1, jnp.int32))  # everyone: move forward
    print("after one forward action: trunk xy", np.asarray(state.data.qpos[:, :2]).round(2).tolist())

    # 5. closed loop: an (untrained) navigator drives every robot, scored with the metrics
    #    (closed_loop.oracle_agent / random_agent / forward_agent plug in the same way);
    #    record_attention keeps each decision's attention weights in the record
    params = navigator.init(jax.random.key(0), ncfg)
    agent = closed_loop.navigator_agent(ncfg, long_horizon=False)
    run = closed_loop.make_rollout(env, agent, record_attention=True)
    s0, s_t, recs = run(params, episodes, jax.random.key(1))
    att = np.asarray(recs.lang_attention[0, 0]).mean(axis=(0, 1))[:4]  # episode 0, decision 0: layer / head mean
    print("first decision's attention on [CLS] two tokens [SEP]:", att.round(3).tolist())
    rows = closed_loop.episode_results(s0, s_t, recs, gt_length=np.asarray(s0.distance))
    scores = [metrics.episode_metrics(r["dist"], r["xy"], r["valid"], r["gt_length"]) for r in rows]
    out = {"navigator": metrics.aggregate(scores)}
    print("navigator", {k: round(v, 3) for k, v in out["navigator"].items()})
    return out


if __name__ == "__main__":
    main()
