"""Closed-loop rollouts: baselines, freezing after the end, and the navigator's stepwise decisions
equal to its teacher-forced ``apply`` on the frames re-rendered from the recorded poses."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from examples import research_script
from tests import helpers
from tests.helpers import GEO, standing_policy
from vln_jax.config import CameraConfig, PhysicsConfig
from vln_jax.eval import closed_loop as cl
from vln_jax.locomotion.policy import load_policy
from vln_jax.model import navigator
from vln_jax.nav import env as nav
from vln_jax.nav import expert
from vln_jax.sim_jit import sim_jit
from vln_jax.world import camera, geodesic, physics, render

CAM = CameraConfig(width=16, height=16)
T = 3  # decisions per test rollout


@pytest.fixture(scope="module")
def setup():
    g = helpers.goal_house(2)  # house 2, goal field to its first object (tests/helpers.py)
    starts = helpers.far_starts(g, yaw=lambda i: 0.3 * i)
    ncfg = navigator.preset("small")
    ids = np.zeros((2, ncfg.language.max_len), np.int32)
    ids[:, :5] = [2, 10, 11, 12, 3]
    eps = helpers.two_episodes(g, starts, ids)
    world = physics.make_world(PhysicsConfig())
    env = nav.NavEnv(world, standing_policy(), nav.NavConfig(camera=CAM, max_control_steps=20 * T))
    return env, eps, ncfg


@pytest.fixture(scope="module")
def baseline_runs(setup):
    """The three baselines through one compiled rollout (cl.baseline_agent, index at run time)."""
    env, eps, _ = setup
    run = cl.make_rollout(env, cl.baseline_agent(env.cfg))
    return {name: run(jnp.int32(i), eps, jax.random.key(0)) for i, name in enumerate(cl.BASELINES)}


@pytest.fixture(scope="module")
def oracle_run(baseline_runs):
    return baseline_runs["oracle"]


def test_baselines_run_and_record(setup, baseline_runs):
    env, eps, _ = setup
    s0, s_t, recs = baseline_runs["oracle"]
    assert recs.action.shape == (2, T)
    assert recs.probs.shape == (2, T, 4)
    a = np.asarray(recs.action)
    assert np.all(a != expert.STOP), "3-action mode never stops"
    assert np.all(np.asarray(s_t.control_steps) == 20 * T)
    assert np.all(np.asarray(s_t.done)), "the step budget ends the episode"
    assert s_t.frame.rgb.shape == (2,), "baselines do not look: no frame is rendered (blank_frame)"
    res = cl.episode_results(s0, s_t, recs, np.ones(2))
    assert res[0]["dist"].shape == (T + 1,) and res[0]["valid"].all()
    # the same program with index "forward": forward every decision
    _, _, fwd = baseline_runs["forward"]
    assert np.all(np.asarray(fwd.action) == expert.FORWARD) and np.all(np.asarray(fwd.probs).max(-1) == 1.0)
    # index "random": the draws of random_agent with the rollout's per-episode, per-decision keys
    _, _, rnd = baseline_runs["random"]
    ra = cl.random_agent(long_horizon=False)
    for i, k_ep in enumerate(jax.random.split(jax.random.key(0), 2)):
        want = [int(np.argmax(ra.act(None, (), None, k)[1])) for k in jax.random.split(k_ep, T)]
        assert np.asarray(rnd.action[i]).tolist() == want
    assert not np.array_equal(np.asarray(rnd.action), np.asarray(fwd.action))


def test_oracle_matches_expert_action_at_start(setup, oracle_run):
    env, eps, _ = setup
    s0, _, recs = oracle_run
    for i in range(2):
        grid = geodesic.Grid(free=eps.free[i], origin=s0.grid_origin[i])
        want = expert.expert_action(eps.fields[i, 0], grid, s0.data.qpos[i, :3], s0.data.qpos[i, 3:7],
                                    expert.ExpertConfig(), GEO, with_stop=False)
        assert int(recs.action[i, 0]) == int(want)


def navigator_frame(eps, i: int, ncfg):  # noqa: ANN001, ANN201
    """Jitted ``(trunk pos, quat) -> navigator_frame_inputs`` of the camera at that pose in episode
    ``i``'s house (the scene is a constant of the program): one compile for every frame (eager
    op-by-op rendering compiles each primitive and took 3x longer on CPU)."""
    scene = jax.tree.map(lambda x: x[i], eps.scene)

    @sim_jit
    def frame(p, q):  # noqa: ANN001, ANN202
        cp, cq = camera.camera_pose(p, q, CAM.mount)
        return cl.navigator_frame_inputs(render.render(scene, cp, cq, CAM), ncfg)

    return frame


def test_navigator_stepwise_equals_teacher_forced_apply(setup):
    standing, eps, ncfg = setup
    # the shipped walking policy, so every decision sees a new pose (the standing robot would see
    # its start frame T times); its env is examples/research_script.py's at --size 16 --decisions
    # 3 (tests/test_examples.py), so the two files share one compiled rollout
    policy, meta = load_policy(research_script.POLICY)
    env = standing._replace(policy=policy, cfg=dataclasses.replace(
        standing.cfg, action_scale=float(meta["action_scale"])))
    params = navigator.init(jax.random.key(1), ncfg)
    agent = cl.navigator_agent(ncfg, long_horizon=False)
    s0, _, recs = cl.make_rollout(env, agent, record_attention=True)(params, eps, jax.random.key(0))
    i = 1
    # the frame seen before decision t: the start pose, then the pose after each earlier action
    pos = np.concatenate([np.asarray(s0.data.qpos[i, :3])[None], np.asarray(recs.pos[i, :-1])])
    quat = np.concatenate([np.asarray(s0.data.qpos[i, 3:7])[None], np.asarray(recs.quat[i, :-1])])
    frame = navigator_frame(eps, i, ncfg)
    rgb, depth = [], []
    for p, q in zip(pos, quat):
        r, d = frame(jnp.asarray(p), jnp.asarray(q))
        rgb.append(r[0])
        depth.append(d[0])
    apply = jax.jit(lambda *a: navigator.apply(*a, ncfg, return_attention=True))
    out = apply(params, eps.ids[i], eps.lang_mask[i], jnp.stack(rgb), jnp.stack(depth))
    want = np.asarray(jax.nn.softmax(out.logits))  # [T, 3] navigator order
    moved = np.linalg.norm(pos[1:, :2] - pos[:1, :2], axis=-1).max() + np.abs(quat[1:] - quat[:1]).max()
    assert moved > 1e-3, "the frames are re-rendered at different poses"
    got = np.asarray(recs.probs[i])[:, list(cl.NAVIGATOR_TO_ENV[:3])]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.asarray(recs.lang_attention[i]), np.asarray(out.lang_attention),
                               rtol=1e-4, atol=1e-6)


def test_prev_action_navigator_is_fed_its_own_previous_choice(setup):
    """A ``prev_action`` navigator in the closed loop: the standing robot sees its start frame at
    every decision, so only the recurrent state and the previous action (its own argmax, "none"
    first) change its decisions; teacher forcing on that frame with ``previous_actions`` of the
    recorded actions reproduces every decision's probabilities."""
    env, eps, ncfg = setup
    cfg = dataclasses.replace(ncfg, prev_action=True)
    params = navigator.init(jax.random.key(2), cfg)
    # a large embedding, so the previous action moves the decision visibly
    params["prev_action"] = 3.0 * params["prev_action"] / jnp.std(params["prev_action"])
    s0, _, recs = cl.make_rollout(env, cl.navigator_agent(cfg, long_horizon=False))(params, eps, jax.random.key(0))
    i = 0
    # [1, ...]; the stepwise test's frame program (both episodes are house 2: the same program)
    rgb, depth = navigator_frame(eps, i, cfg)(s0.data.qpos[i, :3], s0.data.qpos[i, 3:7])
    to_nav = {e: k for k, e in enumerate(cl.NAVIGATOR_TO_ENV)}
    chosen = np.array([to_nav[int(a)] for a in np.asarray(recs.action[i])])  # navigator indices
    prev = navigator.previous_actions(jnp.asarray(chosen), cfg.num_actions)
    out = jax.jit(lambda p: navigator.apply(p, eps.ids[i], eps.lang_mask[i], jnp.repeat(rgb, T, 0),
                                            jnp.repeat(depth, T, 0), cfg, prev_actions=prev))(params)
    got = np.asarray(recs.probs[i])[:, list(cl.NAVIGATOR_TO_ENV[:3])]
    np.testing.assert_allclose(got, np.asarray(jax.nn.softmax(out.logits)), rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(chosen, np.argmax(got, -1))


def test_action_space_mismatch_is_an_error(setup):
    _, _, ncfg = setup
    with pytest.raises(ValueError, match="num_actions=3"):
        cl.navigator_agent(ncfg, long_horizon=True)
    with pytest.raises(ValueError, match="navigator.memory='topological'; a memory navigator steps"):
        cl.navigator_agent(dataclasses.replace(ncfg, memory="topological"), long_horizon=False)
