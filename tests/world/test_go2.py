"""The Go2 asset: structure, a 5 s standing hold in C MuJoCo and in MJX, and MJX-vs-C parity.

Compile budget: one jitted ``lax.scan`` of ``mjx.step`` for the whole file (the MJX model is an
argument, so the nominal and the perturbed model share the compiled function).
"""

from __future__ import annotations

import re

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from vln_jax.sim_jit import sim_jit
from vln_jax.world import robot

DT = 0.004
HOLD_STEPS = 1250  # 5 s
PARITY_STEPS = 250  # 1 s of the hold
SAMPLE_EVERY = 25  # 0.1 s
MOTION_STEPS = 125  # 0.5 s of +0.3 rad on every thigh target, then back to HOME_CTRL

# MJX (float32) vs C MuJoCo (float64), measured on CPU. Hold: <= 2e-5 m / 3e-5 rad over 5 s.
# Thigh motion (0.5 s, compared at every step): <= 2e-4 m trunk position, <= 5.2e-3 rad joints;
# the joint gap stays ~1e-5 rad until the feet leave the ground at ~0.45 s (the robot hops),
# and the lift-off/touch-down steps then differ by float32 round-off (a different but equally
# valid XLA compilation of the same scan gave 5e-4 rad). After the release the feet chatter and
# the gap reaches 0.02 rad by 0.6 s, so parity is checked over the driven 0.5 s only. The bounds
# are ~3x (joints) and ~10x (position) the measured gap, while the motion is 0.7 rad / 0.25 m
# and a 10% kp change gives 0.036 rad / 6 mm, which fails (test_parity_detects_a_model_change).
POS_TOL = 2e-3  # m, trunk position
JOINT_TOL = 1.5e-2  # rad

# Standing hold criteria.
HEIGHT_TOL = 0.02  # m from STANDING_HEIGHT
TILT_MAX_DEG = 3.0
DRIFT_MAX = 0.02  # m, xy from the start
JOINT_HOLD_TOL = 0.05  # rad from HOME_JOINTS


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return robot.load_model()


def _home_data(model: mujoco.MjModel) -> mujoco.MjData:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    return data


def _hold_ctrls() -> np.ndarray:
    return np.tile(robot.HOME_CTRL, (HOLD_STEPS, 1))  # [T, 12]


def _motion_ctrls() -> np.ndarray:
    ctrls = _hold_ctrls()
    ctrls[:MOTION_STEPS, 1::3] += 0.3  # thigh joints of all four legs
    return ctrls


def _c_rollout(model: mujoco.MjModel, ctrls: np.ndarray) -> np.ndarray:
    """[T, 19] qpos after each C MuJoCo step from the home keyframe."""
    data = _home_data(model)
    out = np.empty((len(ctrls), model.nq))
    for t, c in enumerate(ctrls):
        data.ctrl[:] = c
        mujoco.mj_step(model, data)
        out[t] = data.qpos
    return out


@sim_jit  # the simulation programs' compile options (vln_jax.sim_jit), as the envs use
def _mjx_rollout(mx: mjx.Model, dx: mjx.Data, ctrls: jax.Array) -> jax.Array:
    """[T, 19] qpos after each MJX step; ctrls [T, 12]."""

    def step(dx: mjx.Data, ctrl: jax.Array):
        dx = mjx.step(mx, dx.replace(ctrl=ctrl))
        return dx, dx.qpos

    return jax.lax.scan(step, dx, ctrls)[1]


@pytest.fixture(scope="module")
def mjx_run(model):
    dx0 = mjx.put_data(model, _home_data(model))

    def run(mx: mjx.Model, ctrls: np.ndarray) -> np.ndarray:
        return np.asarray(_mjx_rollout(mx, dx0, np.asarray(ctrls, np.float32)), np.float64)

    return run


@pytest.fixture(scope="module")
def trajectories(model, mjx_run) -> dict[str, np.ndarray]:
    mx = mjx.put_model(model)
    return {
        "c_hold": _c_rollout(model, _hold_ctrls()),
        "c_motion": _c_rollout(model, _motion_ctrls()),
        "mjx_hold": mjx_run(mx, _hold_ctrls()),
        "mjx_motion": mjx_run(mx, _motion_ctrls()),
    }


def _assert_holds(qpos: np.ndarray, start_xy: np.ndarray, label: str) -> None:
    """qpos [T, 19]: the Go2 stands still at home."""
    z = qpos[:, 2]
    quat = qpos[:, 3:7]
    cos_tilt = 1.0 - 2.0 * (quat[:, 1] ** 2 + quat[:, 2] ** 2)  # z-axis of the trunk, world z
    tilt = np.degrees(np.arccos(np.clip(cos_tilt, -1.0, 1.0)))
    drift = np.linalg.norm(qpos[:, :2] - start_xy, axis=1)
    joint_err = np.abs(qpos[:, 7:] - robot.HOME_JOINTS).max(axis=1)
    dz = np.abs(z - robot.STANDING_HEIGHT).max()
    assert dz < HEIGHT_TOL, f"{label}: trunk height off STANDING_HEIGHT by {dz:.4f} m"
    assert tilt.max() < TILT_MAX_DEG, f"{label}: trunk tilt reached {tilt.max():.2f} deg"
    assert drift.max() < DRIFT_MAX, f"{label}: trunk drifted {drift.max():.4f} m in xy"
    assert joint_err.max() < JOINT_HOLD_TOL, (
        f"{label}: a joint moved {joint_err.max():.4f} rad from home"
    )


def _parity_errors(a: np.ndarray, b: np.ndarray, steps: np.ndarray) -> tuple[float, float]:
    pos = float(np.abs(a[steps, :3] - b[steps, :3]).max())
    joint = float(np.abs(a[steps, 7:] - b[steps, 7:]).max())
    return pos, joint


# ----------------------------------------------------------------------------- structure


def test_structure(model):
    assert model.njnt == 13 and model.nq == 19 and model.nv == 18 and model.nu == 12
    assert (
        model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE and model.joint(0).name == robot.ROOT_JOINT
    )
    assert model.body(model.jnt_bodyid[0]).name == robot.TRUNK_BODY
    assert [model.joint(i).name for i in range(1, 13)] == list(robot.JOINT_NAMES)
    assert all(model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE for i in range(1, 13))
    assert [model.actuator(i).name for i in range(12)] == list(robot.ACTUATOR_NAMES)
    for i in range(12):
        assert model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert model.actuator_trnid[i, 0] == i + 1, f"actuator {i} drives the wrong joint"
    # Position servos: force = kp * (ctrl - q) - kd * qdot.
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], robot.KP)
    np.testing.assert_allclose(model.actuator_biasprm[:, 1], -robot.KP)
    np.testing.assert_allclose(model.actuator_biasprm[:, 2], -robot.KD)
    assert model.actuator_forcelimited.all()
    np.testing.assert_allclose(model.actuator_forcerange[:, 0], -robot.TORQUE_LIMITS)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], robot.TORQUE_LIMITS)
    np.testing.assert_allclose(model.actuator_ctrlrange, model.jnt_range[1:13])
    assert model.jnt_limited[1:13].all()

    total = model.body_mass.sum()
    assert 14.0 < total < 16.0, f"total mass {total:.3f} kg outside the public 14-16 kg"
    assert abs(model.body("trunk").mass[0] - 6.921) < 1e-6
    assert model.opt.timestep == DT
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER


def test_collision_geoms(model):
    world = robot.load_model(
        robot.go2_world_xml(
            [
                '<geom name="box" type="box" size="0.5 0.5 0.5" pos="3 0 0.5" contype="0" conaffinity="2"/>'
            ]
        )
    )
    sphere, plane, box = (
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_PLANE,
        mujoco.mjtGeom.mjGEOM_BOX,
    )
    colliding = {}
    for g in range(world.ngeom):
        name = world.geom(g).name
        robot_geom = world.geom_bodyid[g] != 0
        collides = world.geom_contype[g] or world.geom_conaffinity[g]
        if robot_geom:
            assert world.geom_group[g] in (2, 3), (
                f"robot geom {name!r} in group {world.geom_group[g]}"
            )
            assert world.geom_conaffinity[g] == 0, (
                f"robot geom {name!r} could collide with the robot"
            )
            if collides:
                assert world.geom_type[g] == sphere, (
                    f"robot collision geom {name!r} is not a sphere"
                )
                assert world.geom_group[g] == 3, f"robot collision geom {name!r} not in group 3"
                colliding[name] = int(world.geom_contype[g])
            else:
                assert world.geom_group[g] == 2, f"robot visual geom {name!r} not in group 2"
    assert colliding == {**{n: 3 for n in robot.FOOT_GEOMS}, **{n: 2 for n in robot.BODY_GEOMS}}
    for name in robot.FOOT_GEOMS:
        g = world.geom(name)
        assert (
            g.size[0] == pytest.approx(robot.FOOT_RADIUS)
            and g.condim[0] == 3
            and g.priority[0] == 1
        )
        assert g.friction[0] == pytest.approx(0.8)
    floor = world.geom("floor")
    assert floor.type[0] == plane and floor.conaffinity[0] == 3 and floor.group[0] == 0

    # Every pair the collision filter admits: one robot sphere against the floor or the box.
    pairs = []
    for a in range(world.ngeom):
        for b in range(a + 1, world.ngeom):
            if world.geom_bodyid[a] == world.geom_bodyid[b]:
                continue
            ok = (world.geom_contype[a] & world.geom_conaffinity[b]) or (
                world.geom_contype[b] & world.geom_conaffinity[a]
            )
            if ok:
                pairs.append((world.geom(a).name, world.geom(b).name))
                types = {int(world.geom_type[a]), int(world.geom_type[b])}
                assert sphere in types and types <= {sphere, plane, box}, (
                    f"pair {pairs[-1]} is not sphere-x"
                )
    feet = set(robot.FOOT_GEOMS)
    assert {p for p in pairs if "floor" in p} == {
        ("floor", n) for n in robot.FOOT_GEOMS + robot.BODY_GEOMS
    }
    assert {p for p in pairs if "box" in p} == {
        ("box", n) for n in robot.FOOT_GEOMS + robot.BODY_GEOMS
    }, "feet and body spheres must touch house boxes"
    assert len(pairs) == 2 * len(feet) + 2 * len(robot.BODY_GEOMS)
    mjx.put_model(world)  # MJX accepts every pair type


def test_ray_group0_sees_only_the_world(model):
    data = _home_data(model)
    mujoco.mj_forward(model, data)
    geomid = np.zeros(1, np.int32)
    pnt, down = np.array([0.1, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
    group0 = np.array([1, 0, 0, 0, 0, 0], np.uint8)
    dist = mujoco.mj_ray(model, data, pnt, down, group0, 1, -1, geomid)
    assert model.geom(geomid[0]).name == "floor" and dist == pytest.approx(1.0)
    dist_all = mujoco.mj_ray(model, data, pnt, down, None, 1, -1, geomid)
    assert model.geom_bodyid[geomid[0]] != 0 and dist_all < 0.75, (
        "the unrestricted ray should hit the trunk"
    )


def test_sites_and_keyframe(model):
    data = _home_data(model)
    mujoco.mj_forward(model, data)
    trunk = model.body("trunk").id
    for name in (robot.IMU_SITE, robot.HEAD_CAMERA_SITE, robot.MAST_CAMERA_SITE, *robot.FOOT_SITES):
        assert model.site(name).id >= 0
    np.testing.assert_allclose(model.site(robot.IMU_SITE).pos, [0, 0, 0])
    head = model.site(robot.HEAD_CAMERA_SITE)
    assert head.bodyid[0] == trunk and 0.28 <= head.pos[0] <= 0.34 and 0.0 <= head.pos[2] <= 0.06
    np.testing.assert_allclose(head.quat, [1, 0, 0, 0])  # optical axis = trunk +x
    np.testing.assert_allclose(model.site(robot.MAST_CAMERA_SITE).pos, [0, 0, 0.5])
    for site, geom in zip(robot.FOOT_SITES, robot.FOOT_GEOMS):
        np.testing.assert_allclose(data.site(site).xpos, data.geom(geom).xpos, atol=1e-12)
        # Feet touch the floor in the home pose (within 0.1 mm).
        assert abs(data.geom(geom).xpos[2] - robot.FOOT_RADIUS) < 1e-4
    # Cameras for mujoco.Renderer look along the trunk's +x.
    np.testing.assert_allclose(
        -data.cam(robot.HEAD_CAMERA_SITE).xmat.reshape(3, 3)[:, 2], [1, 0, 0], atol=1e-9
    )

    key = model.key("home")
    np.testing.assert_allclose(key.qpos, robot.HOME_QPOS)
    np.testing.assert_allclose(key.ctrl, robot.HOME_CTRL)
    assert robot.HOME_QPOS.shape == (19,) and robot.HOME_CTRL.shape == (12,)
    # HOME_CTRL is the gravity feed-forward that holds the home pose.
    np.testing.assert_allclose(robot.standing_ctrl(model), robot.HOME_CTRL, atol=1e-4)


# ----------------------------------------------------------------------------- C MuJoCo hold


def test_c_hold_5s(trajectories):
    _assert_holds(trajectories["c_hold"], robot.HOME_QPOS[:2], "C MuJoCo hold")


def test_c_hold_recovers_from_a_kick(model):
    """Stable, not just balanced: dropped from 1 cm with a roll kick, it settles and stands."""
    data = _home_data(model)
    data.qpos[2] += 0.01
    data.qvel[1] = 0.1  # m/s sideways
    data.qvel[3] = 0.3  # rad/s roll
    data.ctrl[:] = robot.HOME_CTRL
    qpos = np.empty((HOLD_STEPS, model.nq))
    for t in range(HOLD_STEPS):
        mujoco.mj_step(model, data)
        qpos[t] = data.qpos
    _assert_holds(qpos[250:], robot.HOME_QPOS[:2], "C MuJoCo hold after a kick (from 1 s)")


# ----------------------------------------------------------------------------- MJX


def test_mjx_hold_5s(trajectories):
    _assert_holds(trajectories["mjx_hold"], robot.HOME_QPOS[:2], "MJX hold")


def test_mjx_matches_c_on_hold(trajectories):
    steps = np.arange(SAMPLE_EVERY - 1, PARITY_STEPS, SAMPLE_EVERY)  # every 0.1 s over 1 s
    pos, joint = _parity_errors(trajectories["mjx_hold"], trajectories["c_hold"], steps)
    assert pos < POS_TOL, f"hold: MJX trunk position off C by {pos:.2e} m"
    assert joint < JOINT_TOL, f"hold: MJX joints off C by {joint:.2e} rad"


def test_mjx_matches_c_on_thigh_motion(trajectories):
    c, m = trajectories["c_motion"], trajectories["mjx_motion"]
    steps = np.arange(MOTION_STEPS)  # every step of the driven 0.5 s
    # The motion is real: the thighs swing, the trunk lunges forward and dips.
    assert np.abs(c[steps, 7:] - robot.HOME_JOINTS).max() > 0.5
    assert c[steps, 0].max() > 0.15 and c[steps, 2].min() < robot.STANDING_HEIGHT - 0.05
    pos, joint = _parity_errors(m, c, steps)
    assert pos < POS_TOL, f"thigh motion: MJX trunk position off C by {pos:.2e} m"
    assert joint < JOINT_TOL, f"thigh motion: MJX joints off C by {joint:.2e} rad"


def test_parity_detects_a_model_change(model, trajectories, mjx_run):
    """The parity check can fail: MJX with kp 10% higher is outside the tolerance."""
    mx = mjx.put_model(model)
    stiffer = mx.replace(
        actuator_gainprm=mx.actuator_gainprm.at[:, 0].multiply(1.1),
        actuator_biasprm=mx.actuator_biasprm.at[:, 1].multiply(1.1),
    )
    perturbed = mjx_run(stiffer, _motion_ctrls())
    pos, joint = _parity_errors(perturbed, trajectories["c_motion"], np.arange(MOTION_STEPS))
    assert joint > JOINT_TOL and pos > POS_TOL, (
        f"a 10% kp change went unnoticed ({pos:.2e} m, {joint:.2e} rad)"
    )


# ----------------------------------------------------------------------------- world MJCF and errors


def test_world_xml_extras_and_no_floor():
    xml = robot.go2_world_xml(
        extra_worldbody=[
            '<geom name="wall" type="box" size="0.1 2 1" pos="2 0 1" contype="0" conaffinity="2"/>',
            '<body name="shelf" pos="-2 0 0"><geom type="box" size="0.2 0.2 0.5" contype="0" conaffinity="2"/></body>',
        ],
        extra_sections=['<custom><numeric name="house_seed" data="7"/></custom>'],
    )
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.geom("wall").id >= 0 and m.body("shelf").id >= 0 and m.geom("floor").id >= 0
    assert m.numeric("house_seed").data[0] == 7
    bare = robot.load_model(robot.go2_world_xml(floor=False))
    with pytest.raises(KeyError):
        bare.geom("floor")


def test_errors(tmp_path, monkeypatch, model):
    with pytest.raises(ValueError, match=r"extra_worldbody\[1\]"):
        robot.go2_world_xml(['<geom type="sphere" size="1"/>', "<geom type="])
    with pytest.raises(ValueError, match=r"extra_sections\[0\]"):
        robot.go2_world_xml(extra_sections=["<custom>"])
    with pytest.raises(TypeError):
        robot.go2_world_xml('<geom type="sphere" size="1"/>')
    with pytest.raises(ValueError, match="does not compile"):
        robot.load_model(robot.go2_world_xml(['<geom type="sphere" size="-1" bogus="1"/>']))
    with pytest.raises(ValueError, match="shape"):
        robot.standing_ctrl(model, np.zeros(3))

    missing = tmp_path / "go2.xml"
    monkeypatch.setattr(robot, "GO2_XML", missing)
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        robot.go2_world_xml()
    missing.write_text('<mujoco model="go2"><worldbody><body name="trunk">')  # truncated
    with pytest.raises(ValueError, match=re.escape(str(missing))):
        robot.load_model()
    missing.write_text("<robot/>")
    with pytest.raises(ValueError, match=re.escape(str(missing))):
        robot.go2_world_xml()


def test_camera_mounts_match_the_mjcf_sites(model):
    from vln_jax.world.camera import MOUNTS

    for mount, site in (("head", robot.HEAD_CAMERA_SITE), ("mast", robot.MAST_CAMERA_SITE)):
        np.testing.assert_allclose(model.site(site).pos, MOUNTS[mount], atol=1e-9, err_msg=mount)
