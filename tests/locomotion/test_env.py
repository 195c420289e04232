"""Joystick env: shapes, reward terms, falls, commands, house contact, jit/vmap consistency.

One module-scoped env with 4 envs; every MJX compile (batched reset, batched step, one
unbatched step) happens once per module.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import ConfigError
from vln_jax.locomotion import env as E
from vln_jax.locomotion.config import REWARD_TERMS, CommandConfig, LocomotionConfig, preset
from vln_jax.sim_jit import sim_jit
from vln_jax.world import physics

N = 4


@pytest.fixture(scope="module")
def setup():
    cfg = preset("smoke").env
    houses = E.make_houses(cfg)
    env = E.JoystickEnv(cfg, houses)
    reset = sim_jit(jax.vmap(env.reset))
    step = sim_jit(jax.vmap(env.step))
    # keys chosen so that the batch holds both flat-floor and in-house envs
    for seed in range(50):
        s0 = reset(jax.random.split(jax.random.PRNGKey(seed), N))
        flat = np.asarray(s0.info["flat"])
        if flat.any() and (~flat).any():
            break
    assert flat.any() and (~flat).any(), "no key gave both flat and house envs"
    act = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, (N, 12)), jnp.float32)
    s1 = step(s0, act)
    return dict(cfg=cfg, env=env, reset=reset, step=step, s0=s0, s1=s1, act=act)


def test_shapes_and_sizes(setup):
    env, s0, s1 = setup["env"], setup["s0"], setup["s1"]
    assert env.observation_size == {"state": (45,), "privileged_state": (102,)}
    assert env.action_size == 12 and env.backend == "mjx"
    for s in (s0, s1):
        assert s.obs["state"].shape == (N, E.OBS_SIZE) == (N, 45)
        assert s.obs["privileged_state"].shape == (N, E.PRIVILEGED_SIZE) == (N, 102)
        assert s.reward.shape == (N,) and s.done.shape == (N,)
        assert s.pipeline_state.qpos.shape == (N, 19)
    # the privileged observation starts with the policy observation
    np.testing.assert_array_equal(s1.obs["privileged_state"][:, :45], s1.obs["state"])
    assert np.isclose(env.dt, 0.02)


def test_reward_terms_present_and_finite(setup):
    s1 = setup["s1"]
    assert set(s1.metrics) == set(REWARD_TERMS)
    for k, v in s1.metrics.items():
        assert v.shape == (N,), k
        assert np.all(np.isfinite(v)), f"reward term {k} not finite: {v}"
    assert np.all(np.isfinite(s1.reward)) and np.all(s1.reward >= 0.0)  # clip_negative
    assert np.all(s1.done == 0.0), "a standing robot must not terminate"
    # total = clip(sum of the scaled terms)
    total = sum(np.asarray(v) for v in s1.metrics.values())
    np.testing.assert_allclose(s1.reward, np.maximum(total, 0.0), rtol=1e-5, atol=1e-6)


def test_fall_terminates(setup):
    s1, step, act = setup["s1"], setup["step"], setup["act"]
    ps = s1.pipeline_state
    # env 0: trunk dropped to 0.1 m; env 1: upside down (quaternion 180 deg about x)
    qpos = ps.qpos.at[0, 2].set(0.10)
    qpos = qpos.at[1, 3:7].set(jnp.array([0.0, 1.0, 0.0, 0.0]))
    qpos = qpos.at[1, 2].set(0.5)
    s = s1.replace(pipeline_state=ps.replace(qpos=qpos))
    s2 = step(s, act)
    done = np.asarray(s2.done)
    assert done[0] == 1.0 and done[1] == 1.0, f"falls not terminated: done={done}"
    assert np.all(done[2:] == 0.0)
    assert s2.metrics["termination"][0] < 0.0  # the penalty term fires (before clipping)


def test_command_sampling_covers_navigation_and_standing():
    cfg = LocomotionConfig(command=CommandConfig())
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    cmds = np.asarray(jax.jit(jax.vmap(lambda k: E.sample_command(k, cfg, jnp.bool_(False))))(keys))
    nav = E.nav_commands(cfg)
    np.testing.assert_allclose(nav, [[0.6, 0, 0], [0, 0, 0.5], [0, 0, -0.5]])
    frac = lambda c: np.mean(np.all(np.isclose(cmds, c, atol=1e-6), axis=1))
    stand = frac(np.zeros(3))
    assert 0.10 < stand < 0.20, stand  # stand_prob 0.15
    for c in nav:
        assert frac(c) > 0.10, (c, frac(c))  # nav_prob 0.4 over 3 commands ~ 0.133 each
    assert cmds[:, 0].max() >= 0.8 and np.abs(cmds[:, 2]).max() >= 0.8  # margin over nav
    # switching mode: only navigation commands or standing
    sw = np.asarray(jax.jit(jax.vmap(lambda k: E.sample_command(k, cfg, jnp.bool_(True))))(keys[:500]))
    allowed = np.concatenate([nav, np.zeros((1, 3))])
    assert np.all(np.any(np.all(np.isclose(sw[:, None], allowed[None], atol=1e-6), -1), -1))


def test_nav_weights_set_the_odds_of_each_navigation_command():
    cfg = LocomotionConfig(command=CommandConfig(stand_prob=0.0, nav_prob=1.0, nav_weights=(1.0, 0.0, 3.0)))
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    cmds = np.asarray(jax.jit(jax.vmap(lambda k: E.sample_command(k, cfg, jnp.bool_(False))))(keys))
    frac = [np.mean(np.all(np.isclose(cmds, c, atol=1e-6), axis=1)) for c in E.nav_commands(cfg)]
    assert frac[1] == 0.0  # weight 0: never turn left
    assert abs(frac[0] - 0.25) < 0.03 and abs(frac[2] - 0.75) < 0.03, frac
    with pytest.raises(ConfigError, match="env.command.nav_weights"):
        CommandConfig(nav_weights=(0.0, 0.0, 0.0))


def test_switching_block_changes_command_every_0p4_s(setup):
    env, s0, step = setup["env"], setup["s0"], setup["step"]
    assert int(round(env.cfg.command.switch_s / env.dt)) == 20  # the navigator's 0.4 s
    info = dict(s0.info)
    info["switching"] = jnp.ones(N, bool)
    info["cmd_left"] = jnp.ones(N, jnp.int32)  # a new command on the first step
    info["block_left"] = jnp.full(N, 1000, jnp.int32)
    s = s0.replace(info=info)
    cmds = []
    for _ in range(41):
        s = step(s, jnp.zeros((N, 12)))
        cmds.append(np.asarray(s.info["command"]))
    cmds = np.stack(cmds)  # [41, N, 3]; command k applies from step 20 k + 1
    np.testing.assert_array_equal(cmds[0:20], np.broadcast_to(cmds[0], cmds[0:20].shape))
    np.testing.assert_array_equal(cmds[20:40], np.broadcast_to(cmds[20], cmds[20:40].shape))
    allowed = np.concatenate([E.nav_commands(env.cfg), np.zeros((1, 3))])
    flat = cmds.reshape(-1, 3)
    assert np.all(np.any(np.all(np.isclose(flat[:, None], allowed[None], atol=1e-6), -1), -1))
    assert np.all(np.asarray(s.info["cmd_left"]) == 20)


def test_house_contact_proxies(setup):
    env, s0 = setup["env"], setup["s0"]
    k = env.cfg.physics.n_proxies
    flat = np.asarray(s0.info["flat"])
    for i in range(N):
        boxes = jax.tree.map(lambda x, i=i: x[i], s0.info["boxes"])
        center, half = physics.nearest_boxes(boxes, s0.pipeline_state.qpos[i, :2], k)
        filled = np.asarray(center[:, 2] > -50.0)
        if flat[i]:
            assert not np.any(np.asarray(boxes.mask)), "flat floor env must have an empty house"
            assert not filled.any(), f"env {i} on flat floor has proxies {center}"
        else:
            assert np.asarray(boxes.mask).sum() > 10
            assert filled.any(), (
                f"env {i} in a house has no active proxy near {s0.pipeline_state.qpos[i, :2]}"
            )


def test_batched_step_equals_single_env_steps(setup):
    env, s0, s1, act = setup["env"], setup["s0"], setup["s1"], setup["act"]
    one = sim_jit(env.step)
    for i in (0, N - 1):
        si = jax.tree.map(lambda x, i=i: np.asarray(x)[i], s0)  # on the host (eager slices: ~2 s of compiles)
        out = one(si, act[i])
        np.testing.assert_allclose(
            out.pipeline_state.qpos,
            s1.pipeline_state.qpos[i],
            atol=1e-5,
            err_msg=f"env {i}: qpos batched vs single",
        )
        np.testing.assert_allclose(
            out.obs["privileged_state"],
            s1.obs["privileged_state"][i],
            atol=1e-4,
            err_msg=f"env {i}: obs batched vs single",
        )
        np.testing.assert_allclose(out.reward, s1.reward[i], atol=1e-6)
