"""Sim-to-sim: the locomotion policy in C MuJoCo (CPU) against MJX, on the same Go2 MJCF.

``mujoco_observation`` is a numpy mirror of ``env.policy_observation`` for a ``mujoco.MjData``;
the first test checks it equals ``policy_observation`` (through ``mjx.put_data``) on states a
randomly initialised policy drives C MuJoCo through, and that ``policy_observation`` equals the
env's own (noise-free) training observation. The second runs the shipped policy under the
forward 0.6 m/s command in both simulators and requires the C-MuJoCo tracking error to be
within 2x of MJX's (skipped only while the shipped policy file does not exist).

Both simulators read the observation after the last substep, when ``xmat`` (hence the gravity
direction) is the one computed at the start of that substep (4 ms stale): MuJoCo's ``mj_step``
and ``mjx.step`` both integrate after the forward pass, so the mirror keeps that too.
"""

import os
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from bench import locomotion as L
from tests import helpers
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P
from vln_jax.locomotion.config import LocomotionConfig
from vln_jax.sim_jit import sim_jit
from vln_jax.world import robot

# VLN_LOCOMOTION_POLICY points the tests at another policy file (a checkpoint before shipping)
SHIPPED = pathlib.Path(
    os.environ.get(
        "VLN_LOCOMOTION_POLICY", pathlib.Path(__file__).resolve().parents[2] / L.DEFAULT_POLICY
    )
)
# forward run of 4 s, the first second (from standstill) not scored: the MJX side is
# test_shipped_policy's rollout (tests.helpers.shipped_flat_rollout: 4 envs per command, forward
# first), one compile
N_MJX = helpers.SHIPPED_PER_COMMAND  # the forward envs, rerun in C MuJoCo


def mujoco_observation(d: mujoco.MjData, last_act: np.ndarray, command: np.ndarray) -> np.ndarray:
    """[45] numpy mirror of ``env.policy_observation`` (OBS_LAYOUT) from C MuJoCo's data."""
    rot = d.xmat[1].reshape(3, 3)  # trunk body -> world (body 1, as policy_observation)
    gyro = d.qvel[3:6]  # free-joint angular velocity: body frame
    gravity = rot.T @ np.array([0.0, 0.0, -1.0])
    jpos = d.qpos[7:19] - robot.HOME_JOINTS
    return np.concatenate([gyro, gravity, jpos, d.qvel[6:18], last_act, command]).astype(np.float32)


def mujoco_model(env: E.JoystickEnv, dom: E.DomainParams) -> mujoco.MjModel:
    """C-MuJoCo model of ``env.model_for(dom)`` (one env's friction, masses, motor strength)."""
    m = mujoco.MjModel.from_xml_string(E.physics.world_xml(env.cfg.physics))
    kp = m.actuator_gainprm[:, 0] * np.asarray(dom.kp_scale, np.float64)
    m.geom_friction[:, 0] = float(dom.friction)
    m.body_mass[:] = np.asarray(dom.body_mass, np.float64)
    m.actuator_gainprm[:, 0] = kp
    m.actuator_biasprm[:, 1] = -kp
    return m


def mujoco_rollout(m, qpos0, params, command, steps: int, cfg: LocomotionConfig, pol, check=None):
    """The policy in the loop in C MuJoCo; returns per-step (body vx, yaw rate, fell)."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    d.ctrl[:] = robot.HOME_CTRL
    mujoco.mj_forward(m, d)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    last = np.zeros(12, np.float32)
    cmd = np.asarray(command, np.float32)
    cos_tilt = np.cos(np.deg2rad(cfg.max_tilt_deg))
    out = []
    for t in range(steps):
        obs = mujoco_observation(d, last, cmd)
        if check is not None:
            check(t, d, last, cmd, obs)
        act = np.asarray(pol(params, jnp.asarray(obs)), np.float32)
        d.ctrl[:] = np.clip(robot.HOME_CTRL + cfg.action_scale * act, lo, hi)
        for _ in range(cfg.physics.substeps):
            mujoco.mj_step(m, d)
        last = act
        rot = d.xmat[1].reshape(3, 3)
        vx = (rot.T @ d.qvel[0:3])[0]
        gz = -(rot.T @ np.array([0.0, 0.0, -1.0]))[2]
        fell = d.qpos[2] < cfg.min_height or gz < cos_tilt or not np.all(np.isfinite(d.qpos))
        out.append((vx, d.qvel[5], fell))
    return np.array(out, np.float64)


@pytest.fixture(scope="module")
def obs_fn():
    return jax.jit(E.policy_observation)


@pytest.fixture(scope="module")
def pol():
    return jax.jit(P.policy)


def test_observation_mirror_equals_policy_observation(obs_fn, pol):
    cfg = L.eval_config(LocomotionConfig(), "flat", 0)
    env = L.flat_env(cfg)
    m = env.world.mj_model
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.TRUNK_BODY) == 1
    # the env's own training observation (noise level 0) is policy_observation
    s = sim_jit(env.reset)(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(
        s.obs["state"],
        obs_fn(s.pipeline_state, s.info["last_act"], s.info["command"]),
        err_msg="JoystickEnv observation (noise off) vs policy_observation at reset",
    )
    # a random policy (large outputs: the robot flails) drives C MuJoCo; compare every 7 steps
    params = L.random_policy(jax.random.PRNGKey(1), hidden=(32, 32), out_scale=1.0)
    dom = E.DomainParams(np.float32(m.geom_friction[0, 0]), np.ones(12), m.body_mass)
    checked = []

    def check(t, d, last, cmd, obs):
        if t % 7:
            return
        ref = obs_fn(mjx.put_data(m, d), jnp.asarray(last), jnp.asarray(cmd))
        np.testing.assert_allclose(
            obs, ref, rtol=1e-5, atol=1e-5, err_msg=f"numpy observation vs MJX's at step {t}"
        )
        checked.append(float(np.abs(obs[:30]).max()))

    mujoco_rollout(
        mujoco_model(env, dom), robot.HOME_QPOS, params, (0.6, 0.0, 0.0), 30, cfg, pol, check
    )
    assert len(checked) == 5 and max(checked) > 1.0, f"states too trivial: {checked}"
    # an arbitrary tilted, moving state
    rng = np.random.default_rng(0)
    d = mujoco.MjData(m)
    q = rng.normal(size=4)
    d.qpos[:] = robot.HOME_QPOS
    d.qpos[3:7] = q / np.linalg.norm(q)
    d.qpos[7:19] += rng.uniform(-0.5, 0.5, 12)
    d.qvel[:] = rng.normal(0.0, 2.0, m.nv)
    mujoco.mj_forward(m, d)
    last, cmd = rng.uniform(-1, 1, 12).astype(np.float32), np.array([0.3, -0.1, 0.5], np.float32)
    np.testing.assert_allclose(
        mujoco_observation(d, last, cmd),
        obs_fn(mjx.put_data(m, d), jnp.asarray(last), jnp.asarray(cmd)),
        rtol=1e-5,
        atol=1e-5,
        err_msg="numpy observation vs MJX's on a tilted, moving state",
    )


def test_shipped_policy_tracks_forward_in_c_mujoco_like_mjx(pol):
    if not SHIPPED.is_file():
        pytest.fail(f"shipped locomotion policy {SHIPPED} is missing: it must be committed")
    params, meta = P.load_policy(str(SHIPPED), obs_size=E.OBS_SIZE)
    cfg, env, carry, batch, end, steps, warm = helpers.shipped_flat_rollout(params, meta)
    table = L.command_table(cfg)
    assert list(helpers.SHIPPED_MODES[:N_MJX]) == [0] * N_MJX  # the forward envs come first
    fell = np.asarray(end.fell)[:N_MJX]
    assert not fell.any(), f"MJX: the shipped policy fell under forward 0.6 m/s: {fell}"
    # the forward command's statistics (the stats are kept per command, so the turning envs of
    # the batch do not enter them)
    fwd = L.summarize(end.stats, fell, np.asarray(end.fell_env)[:N_MJX], "forward", table)["per_command"]["forward"]
    err_mjx = fwd["tracking_err"]

    errs = []
    for i in range(N_MJX):
        dom = jax.tree.map(lambda x, i=i: np.asarray(x[i]), batch.dom)
        m = mujoco_model(env, dom)
        traj = mujoco_rollout(
            m, np.asarray(carry.data.qpos[i], np.float64), params, table[0], steps, cfg, pol
        )
        assert not traj[:, 2].any(), f"C MuJoCo: env {i} fell at step {np.argmax(traj[:, 2])}"
        errs.append(abs(traj[warm:, 0].mean() - table[0, 0]) / table[0, 0])
    err_c = float(np.mean(errs))
    # 2x of MJX's error, with a floor of 2.5% of the command under MJX's (a near-perfect MJX
    # tracker must not make float noise between the simulators fail the test)
    assert err_c <= 2.0 * max(err_mjx, 0.025), (
        f"C-MuJoCo forward tracking error {err_c:.3f} (per env {np.round(errs, 3)}) is more "
        f"than 2x MJX's {err_mjx:.3f} (mean body vx MJX {fwd['mean_vx_m_s']:.3f} m/s)"
    )
