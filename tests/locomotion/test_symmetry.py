"""Left-right symmetry of the Go2 policy (vln_jax/locomotion/symmetry.py).

The reflection tables are checked against the robot itself, not against themselves: a state
reflected in the x-z plane (qpos / qvel by the rules of 3-D reflection) must give the reflected
observation, and C MuJoCo stepping a reflected state under reflected controls must stay the
reflection of the original run. Then the symmetric policy is equivariant (pure JAX), and equals
brax's inference function on the same params when built by train.sagittal_policy."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tests.locomotion.test_sim2sim import mujoco_observation
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P
from vln_jax.locomotion import symmetry as S
from vln_jax.locomotion.config import ConfigError, PPOConfig
from vln_jax.world import physics, robot
from vln_jax.world.physics import PhysicsConfig

ACTION_SCALE = 0.5


def reflect_state(qpos: np.ndarray, qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Go2's (qpos [19], qvel [18]) reflected in the world's x-z plane (y -> -y).

    Position (x, -y, z). Orientation R -> S R S with S = diag(1, -1, 1), i.e. quaternion
    (w, x, y, z) -> (w, -x, y, -z). World linear velocity (vx, -vy, vz); the free joint's angular
    velocity (body frame, a pseudo-vector) (-wx, wy, -wz). Joints: legs swapped left <-> right,
    hip angles negated (written out here, not taken from symmetry.JOINT_PERM)."""
    legs = {"FL": "FR", "FR": "FL", "RL": "RR", "RR": "RL"}
    names = list(robot.JOINT_NAMES)
    perm = [names.index(legs[n[:2]] + n[2:]) for n in names]
    sign = np.array([-1.0 if "hip" in n else 1.0 for n in names])
    q, v = np.array(qpos, np.float64), np.array(qvel, np.float64)
    q_r = np.concatenate([[q[0], -q[1], q[2]], [q[3], -q[4], q[5], -q[6]], q[7:][perm] * sign])
    v_r = np.concatenate([[v[0], -v[1], v[2]], [-v[3], v[4], -v[5]], v[6:][perm] * sign])
    return q_r, v_r


@pytest.fixture(scope="module")
def go2():
    return mujoco.MjModel.from_xml_string(physics.world_xml(PhysicsConfig()))


def trunk_inertia_asymmetry(m: mujoco.MjModel) -> float:
    """|I - S I S| / |I| of the trunk's inertia tensor (body frame), S = diag(1, -1, 1)."""
    t = _trunk_tensor(m)
    return float(np.abs(t - _S @ t @ _S).max() / np.abs(t).max())


_S = np.diag([1.0, -1.0, 1.0])


def _trunk_tensor(m: mujoco.MjModel) -> np.ndarray:
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.TRUNK_BODY)
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, m.body_iquat[b])
    r = r.reshape(3, 3)
    return r @ np.diag(m.body_inertia[b]) @ r.T


def symmetric_trunk(m: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``m`` whose trunk inertia is replaced by its mirror-symmetric part (I + S I S) / 2
    (every other body of the Go2 MJCF is already the exact mirror of its partner)."""
    m = copy.copy(m)  # an independent MjModel (its arrays are copied)
    tensor = _trunk_tensor(m)
    vals, vecs = np.linalg.eigh(0.5 * (tensor + _S @ tensor @ _S))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] *= -1.0
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, vecs.reshape(-1))
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.TRUNK_BODY)
    m.body_inertia[b], m.body_iquat[b] = vals, quat
    return m


def _random_state(m: mujoco.MjModel, rng: np.random.Generator) -> mujoco.MjData:
    d = mujoco.MjData(m)
    d.qpos[:] = robot.HOME_QPOS
    d.qpos[0:3] += rng.normal(0.0, [0.3, 0.3, 0.01])
    quat = np.concatenate([[1.0], rng.normal(0.0, 0.15, 3)])
    d.qpos[3:7] = quat / np.linalg.norm(quat)
    d.qpos[7:19] += rng.normal(0.0, 0.1, 12)
    d.qvel[:] = rng.normal(0.0, 0.5, m.nv)
    mujoco.mj_forward(m, d)
    return d


def test_tables_are_involutions_and_match_the_layouts():
    assert P.OBS_LAYOUT == E.OBS_LAYOUT
    x = jnp.arange(1.0, 46.0)
    twice = S.reflect(S.reflect(x, P.OBS_PERM, P.OBS_SIGN), P.OBS_PERM, P.OBS_SIGN)
    np.testing.assert_array_equal(twice, x)
    a = jnp.arange(1.0, 13.0)
    np.testing.assert_array_equal(S.reflect_action(S.reflect_action(a)), a)
    # FL hip (index 0) <- minus FR hip (index 3); FL thigh <- FR thigh
    np.testing.assert_array_equal(S.reflect_action(a)[:6], [-4.0, 5.0, 6.0, -1.0, 2.0, 3.0])
    logits = jnp.arange(1.0, 25.0)
    r = S.reflect_logits(logits)
    np.testing.assert_array_equal(r[12:], logits[12:][S.JOINT_PERM])  # scales: no sign
    np.testing.assert_array_equal(r[:3], [-4.0, 5.0, 6.0])  # locs: as actions


def test_home_control_is_symmetric():
    # the action reflects like a joint target only if HOME_CTRL is its own reflection
    np.testing.assert_allclose(np.asarray(S.reflect_action(jnp.asarray(robot.HOME_CTRL))),
                               robot.HOME_CTRL, atol=1e-6)
    np.testing.assert_allclose(np.asarray(S.reflect_action(jnp.asarray(robot.HOME_JOINTS))),
                               robot.HOME_JOINTS, atol=1e-6)


def test_bad_layouts_and_names_raise():
    with pytest.raises(ValueError, match="'camera' has no sagittal reflection"):
        S.obs_reflection([("gyro", 3), ("camera", 5)])
    with pytest.raises(ValueError, match="'command' has size 2"):
        S.obs_reflection([("command", 2)])
    with pytest.raises(ValueError, match="symmetry 'radial'"):
        S.check_symmetry("radial")
    with pytest.raises(ConfigError, match="ppo.policy_symmetry='mirror'"):
        PPOConfig(policy_symmetry="mirror")


def test_reflected_state_gives_the_reflected_observation(go2):
    rng = np.random.default_rng(0)
    for _ in range(5):
        d = _random_state(go2, rng)
        last_act = rng.uniform(-1, 1, 12)
        cmd = rng.uniform(-1, 1, 3)
        d_r = mujoco.MjData(go2)
        d_r.qpos[:], d_r.qvel[:] = reflect_state(d.qpos, d.qvel)
        mujoco.mj_forward(go2, d_r)
        obs = mujoco_observation(d, last_act, cmd)
        obs_r = mujoco_observation(
            d_r,
            np.asarray(S.reflect_action(jnp.asarray(last_act))),
            cmd * np.array([1.0, -1.0, -1.0]),
        )
        want = np.asarray(S.reflect(jnp.asarray(obs), P.OBS_PERM, P.OBS_SIGN))
        np.testing.assert_allclose(obs_r, want, atol=1e-5, err_msg="observation of the reflected state")


def test_c_mujoco_dynamics_commute_with_the_reflection(go2):
    """0.4 s of random joint targets from a standing start: the reflected run stays the
    reflection of the run (to ~1e-8) once the trunk's inertia is made symmetric. The
    MJCF's trunk inertia (Menagerie's products of inertia) is 0.23% off its mirror image, the
    only asymmetry of the model; with it the two runs drift apart by ~1e-4 rad in 0.3 s and
    then, through contact, by ~0.02 rad at 0.4 s (not tested; see NOTES, session 27)."""
    asym = trunk_inertia_asymmetry(go2)
    assert 1e-3 < asym < 5e-3, f"the trunk inertia's asymmetry changed: {asym:.2e}"
    go2 = symmetric_trunk(go2)
    assert trunk_inertia_asymmetry(go2) < 1e-12
    rng = np.random.default_rng(1)
    d = mujoco.MjData(go2)
    d.qpos[:] = robot.HOME_QPOS
    d.qpos[3:7] = [np.cos(0.2), 0.0, 0.0, np.sin(0.2)]  # yawed, so y -> -y is not trivial
    mujoco.mj_forward(go2, d)
    d_r = mujoco.MjData(go2)
    d_r.qpos[:], d_r.qvel[:] = reflect_state(d.qpos, d.qvel)
    mujoco.mj_forward(go2, d_r)
    actions = rng.uniform(-0.6, 0.6, (20, 12))
    for a in actions:  # 20 control steps of 5 x 4 ms
        d.ctrl[:] = robot.HOME_CTRL + ACTION_SCALE * a
        d_r.ctrl[:] = robot.HOME_CTRL + ACTION_SCALE * np.asarray(S.reflect_action(jnp.asarray(a)))
        for _ in range(5):
            mujoco.mj_step(go2, d)
            mujoco.mj_step(go2, d_r)
    q_want, v_want = reflect_state(d.qpos, d.qvel)
    moved = np.abs(d.qpos[7:19] - robot.HOME_QPOS[7:19]).max()
    assert moved > 0.05, f"the joints hardly moved ({moved:.3f} rad): the test would be vacuous"
    np.testing.assert_allclose(d_r.qpos, q_want, atol=1e-6, err_msg="qpos of the reflected run")
    np.testing.assert_allclose(d_r.qvel, v_want, atol=1e-5, err_msg="qvel of the reflected run")


def _random_params(symmetry: str, seed: int = 0) -> P.PolicyParams:
    k = jax.random.split(jax.random.PRNGKey(seed), 8)
    sizes = [45, 32, 16, 24]
    kernels = tuple(
        jax.random.normal(k[i], (a, b)) / np.sqrt(a) for i, (a, b) in enumerate(zip(sizes, sizes[1:]))
    )
    biases = tuple(0.1 * jax.random.normal(k[4 + i], (b,)) for i, b in enumerate(sizes[1:]))
    mean = jax.random.normal(k[7], (45,))
    std = 0.5 + jax.random.uniform(k[6], (45,))
    return P.PolicyParams(mean, std, kernels, biases, "swish", symmetry)


def test_sagittal_policy_is_equivariant_and_the_plain_one_is_not():
    obs = jax.random.normal(jax.random.PRNGKey(5), (16, 45))
    obs_r = S.reflect(obs, P.OBS_PERM, P.OBS_SIGN)
    run = jax.jit(jax.vmap(P.policy, in_axes=(None, 0)))
    sym = _random_params("sagittal")
    np.testing.assert_allclose(run(sym, obs_r), S.reflect_action(run(sym, obs)), atol=1e-6)
    plain = dataclasses.replace(sym, symmetry="none")
    gap = float(jnp.abs(run(plain, obs_r) - S.reflect_action(run(plain, obs))).max())
    assert gap > 0.05, "an unconstrained random MLP should not be equivariant"
    # the symmetric policy is the average of the plain one's logits, so it differs from it
    assert float(jnp.abs(run(sym, obs) - run(plain, obs)).max()) > 0.01


def test_brax_sagittal_network_equals_the_pure_jax_policy(tmp_path):
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import networks as ppo_networks

    from vln_jax.locomotion import train as T
    from vln_jax.locomotion.config import preset

    sizes = {"state": (E.OBS_SIZE,), "privileged_state": (E.PRIVILEGED_SIZE,)}
    cfg = preset("smoke")
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(
        cfg.ppo, policy_symmetry="sagittal", policy_hidden_layer_sizes=(32, 16)))
    norm_fn = running_statistics.normalize
    nets = T.network_factory(cfg)(sizes, 12, preprocess_observations_fn=norm_fn)
    plain_cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, policy_symmetry="none"))
    plain = T.network_factory(plain_cfg)(sizes, 12, preprocess_observations_fn=norm_fn)
    kp, kv, kd = jax.random.split(jax.random.PRNGKey(2), 3)
    pol, val = nets.policy_network.init(kp), nets.value_network.init(kv)
    spec = {k: specs.Array(v, jnp.dtype("float32")) for k, v in sizes.items()}
    norm = running_statistics.update(
        running_statistics.init_state(spec),
        {k: 2.0 * jax.random.normal(jax.random.fold_in(kd, i), (128, v[0])) + 0.7
         for i, (k, v) in enumerate(sizes.items())},
    )
    rng = np.random.default_rng(4)
    obs = {k: jnp.asarray(rng.normal(0.5, 2.0, (32, v[0])), jnp.float32) for k, v in sizes.items()}
    # the wrapped network's full logits (loc and scale, which drive sampling and log-probs) are
    # equivariant, also with PPO's [T, B] leading dims; the plain factory's are not
    tb = {k: v.reshape(4, 8, -1) for k, v in obs.items()}
    tb_r = dict(tb, state=S.reflect(tb["state"], P.OBS_PERM, P.OBS_SIGN))
    logits = nets.policy_network.apply(norm, pol, tb)  # [4, 8, 24]
    assert logits.shape == (4, 8, 24)
    np.testing.assert_allclose(nets.policy_network.apply(norm, pol, tb_r), S.reflect_logits(logits),
                               atol=1e-5)
    plain_logits = plain.policy_network.apply(norm, pol, tb)
    gap = plain.policy_network.apply(norm, pol, tb_r) - S.reflect_logits(plain_logits)
    assert float(jnp.abs(gap).max()) > 0.05
    ref, _ = ppo_networks.make_inference_fn(nets)((norm, pol, val), deterministic=True)(
        obs, jax.random.PRNGKey(0))
    params = P.from_brax(norm, pol, cfg.ppo.activation, symmetry="sagittal")
    ours = jax.vmap(P.policy, in_axes=(None, 0))(params, obs["state"])
    np.testing.assert_allclose(ours, ref, atol=1e-6, err_msg="sagittal policy vs brax")
    # the file keeps the symmetry; a file claiming an unknown one is refused by name
    path = str(tmp_path / "sym.npz")
    P.save_policy(path, params, {"obs_layout": [list(b) for b in E.OBS_LAYOUT]})
    loaded, meta = P.load_policy(path, obs_size=E.OBS_SIZE)
    assert loaded.symmetry == "sagittal" and meta["symmetry"] == "sagittal"
    again = jax.vmap(P.policy, in_axes=(None, 0))(loaded, obs["state"])
    np.testing.assert_allclose(again, ours, atol=1e-7)
    bad = dataclasses.replace(params, symmetry="radial")
    P.save_policy(str(tmp_path / "bad.npz"), bad, {})
    with pytest.raises(P.PolicyFileError, match="bad.npz: unknown symmetry 'radial'"):
        P.load_policy(str(tmp_path / "bad.npz"))
    P.save_policy(str(tmp_path / "layout.npz"), params, {"obs_layout": [["gyro", 3], ["x", 42]]})
    with pytest.raises(P.PolicyFileError, match="layout.npz: a sagittal-symmetric policy needs"):
        P.load_policy(str(tmp_path / "layout.npz"))
