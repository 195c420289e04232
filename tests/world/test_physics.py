"""The MJX world: Go2 + house geometry through per-env proxy boxes, batched over houses.

A hand-built room (4 m x 4 m, a wall at x = 2 m, a sofa-like box in the corner) is the test
house; the Go2 stands 0.8 m from the wall, facing it, and is pushed at the wall.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.config import PhysicsConfig
from vln_jax.sim_jit import sim_jit
from vln_jax.world import physics, robot
from vln_jax.world.scene import generate_house
from vln_jax.world.scene_arrays import from_primitives, stack

WALL_X = 2.0  # wall centre line; its face towards the robot is at x = 1.94
WALL_FACE = WALL_X - 0.06


def _room(extra_box_y: float) -> object:
    wall = lambda c, h: dict(
        center=c, half=h, rgb=(0.8, 0.8, 0.8), pattern=0, obj=-1, cat=2, region=-1
    )
    boxes = [
        wall((WALL_X, 0.0, 1.25), (0.06, 2.0, 1.25)),
        wall((-2.0, 0.0, 1.25), (0.06, 2.0, 1.25)),
        wall((0.0, 2.0, 1.25), (2.0, 0.06, 1.25)),
        wall((0.0, -2.0, 1.25), (2.0, 0.06, 1.25)),
        dict(
            center=(-1.5, extra_box_y, 0.3),
            half=(0.4, 0.4, 0.3),
            rgb=(0.5, 0.2, 0.2),
            pattern=0,
            obj=0,
            cat=11,
            region=0,
        ),
    ]
    room = dict(
        rect=(-2.0, -2.0, 2.0, 2.0),
        type=3,
        floor_rgb=(0.5, 0.4, 0.3),
        floor_pattern=0,
        wall_rgb=(0.9, 0.9, 0.9),
        wall_pattern=0,
    )
    obj = dict(
        center=(-1.5, extra_box_y, 0.3), half=(0.4, 0.4, 0.3), cat=11, room=0, portable=False
    )
    return from_primitives(
        boxes=boxes,
        cylinders=[],
        rooms=[room],
        objects=[obj],
        bounds=(-2, -2, 2, 2),
        ceiling_height=2.5,
        max_boxes=16,
        max_cylinders=4,
        max_objects=4,
    )


PUSH_STEPS = 100  # 2 s of control steps


@pytest.fixture(scope="module")
def world():
    return physics.make_world(PhysicsConfig(n_proxies=4))


def _sphere_ids(world):
    import mujoco

    names = robot.FOOT_GEOMS + robot.BODY_GEOMS
    ids = np.array([mujoco.mj_name2id(world.mj_model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names])
    return ids, world.mj_model.geom_size[ids, 0]


@pytest.fixture(scope="module")
def rollout(world):
    """Jitted: B envs, each in its own house, n control steps with a trunk push force [B, 3].
    Returns (final data, trunk xyz [n, B, 3], robot collision sphere centres [n, B, S, 3])."""
    ids, _ = _sphere_ids(world)

    def run(data, boxes, force, n):
        ctrl = jnp.broadcast_to(jnp.asarray(robot.HOME_CTRL, jnp.float32), (data.qpos.shape[0], 12))
        trunk = world.mj_model.body(robot.TRUNK_BODY).id
        xfrc = jnp.zeros(data.xfrc_applied.shape).at[:, trunk, :3].set(force)
        data = data.replace(xfrc_applied=xfrc)

        def body(d, _):
            d = jax.vmap(lambda x, b, c: physics.control_step(world, x, c, b))(d, boxes, ctrl)
            return d, (d.qpos[:, :3], d.geom_xpos[:, ids])

        return jax.lax.scan(body, data, None, length=n)

    return sim_jit(run, static_argnums=3)


_RESETS = {}  # one jitted reset per world (both batched tests reuse its compile)


def _reset(world, xy, yaw):
    if id(world) not in _RESETS:
        _RESETS[id(world)] = (world, sim_jit(jax.vmap(lambda p, y: physics.reset_data(world, p, y))))
    return _RESETS[id(world)][1](jnp.asarray(xy, jnp.float32), jnp.asarray(yaw, jnp.float32))


def test_nearest_boxes_match_brute_force():
    h = generate_house(4)
    boxes = physics.collision_boxes(h.to_arrays())
    rng = np.random.default_rng(0)
    c, m = np.asarray(boxes.center), np.asarray(boxes.mask)
    half = np.asarray(boxes.half)
    for xy in rng.uniform([0, 0], h.bounds[2:], size=(5, 2)):
        got_c, _ = physics.nearest_boxes(boxes, jnp.asarray(xy, jnp.float32), 6)
        gap = np.maximum(np.abs(xy - c[:, :2]) - half[:, :2], 0)
        d = np.where(m, np.linalg.norm(gap, axis=1), np.inf)
        got_c = np.asarray(got_c)
        near = got_c[:, 2] > -50  # parked slots are below the floor
        # every chosen proxy is a real box, and their distances are the 6 smallest (ties allowed)
        got_d = []
        for gc in got_c[near]:
            k = np.argmin(np.linalg.norm(c - gc, axis=1))
            assert np.allclose(c[k], gc, atol=1e-5) and m[k]
            got_d.append(d[k])
        want_d = np.sort(d)[:6]
        want_d = want_d[want_d < physics.PROXY_CULL]
        np.testing.assert_allclose(np.sort(got_d), want_d, atol=1e-5)
    # geometry high above the robot (wall cupboards, table tops) never becomes a proxy
    assert not np.any(m & (c[:, 2] - half[:, 2] >= physics.ROBOT_TOP))


def test_go2_stands_in_two_different_houses_batched(world, rollout):
    scenes = stack([_room(-1.5), _room(1.5)])
    boxes = jax.vmap(physics.collision_boxes)(scenes)
    data = _reset(world, [[0.0, 0.0], [0.5, -0.5]], [0.0, 1.0])
    # the push test's scan length (n is static: one compile for both tests); checked: the first 1 s
    _, (traj, _) = rollout(data, boxes, jnp.zeros((2, 3)), PUSH_STEPS)
    traj = traj[:50]  # 1 s
    z = np.asarray(traj[:, :, 2])
    assert np.all(np.abs(z - robot.STANDING_HEIGHT) < 0.02), (
        f"trunk height left the stance: {z.min()}..{z.max()}"
    )
    drift = np.linalg.norm(
        np.asarray(traj[-1, :, :2]) - np.array([[0.0, 0.0], [0.5, -0.5]]), axis=1
    )
    assert np.all(drift < 0.03), drift


def test_go2_cannot_be_pushed_through_a_wall(world, rollout):
    scenes = stack([_room(-1.5), _room(-1.5)])
    boxes = jax.vmap(physics.collision_boxes)(scenes)
    data = _reset(world, [[WALL_FACE - 0.8, 0.0], [WALL_FACE - 0.8, 0.0]], [0.0, 0.0])
    push = jnp.array([[120.0, 0.0, 0.0], [120.0, 0.0, 0.0]])  # ~0.8 g on a 15 kg robot, 2 s
    _, (traj, spheres) = rollout(data, boxes, push, PUSH_STEPS)
    _, radius = _sphere_ids(world)
    front = np.asarray(spheres[..., 0]) + radius  # [n, B, S] leading edge of every robot sphere
    # soft contacts allow a little penetration (MuJoCo's default solref gives ~mm at this load)
    assert front.max() < WALL_FACE + 0.02, (
        f"a robot sphere reached x={front.max():.3f}, wall face {WALL_FACE}"
    )
    assert front.max() > WALL_FACE - 0.05, (
        "the push never brought the robot to the wall: test is vacuous"
    )
    assert np.asarray(traj[..., 0]).max() < WALL_FACE


def test_without_house_contact_the_same_push_goes_through(rollout):
    """Control: with no proxies the same push carries the robot past the wall (the test can fail)."""
    bare = physics.make_world(PhysicsConfig(n_proxies=0))
    scenes = stack([_room(-1.5)])
    boxes = jax.vmap(physics.collision_boxes)(scenes)
    data = sim_jit(jax.vmap(lambda p, y: physics.reset_data(bare, p, y)))(
        jnp.asarray([[WALL_FACE - 0.8, 0.0]], jnp.float32), jnp.zeros((1,), jnp.float32)
    )
    ctrl = jnp.asarray(robot.HOME_CTRL, jnp.float32)[None]
    trunk = bare.mj_model.body(robot.TRUNK_BODY).id
    data = data.replace(xfrc_applied=data.xfrc_applied.at[:, trunk, 0].set(120.0))
    step = sim_jit(jax.vmap(lambda x, b, c: physics.control_step(bare, x, c, b)))
    for _ in range(100):
        data = step(data, boxes, ctrl)
    assert float(data.qpos[0, 0]) > WALL_FACE, "without contact the robot should pass the wall line"


def test_position_stage_reset_steps_like_a_full_forward():
    """Reset computes only poses and contacts (physics.position_stage); the first mjx.step after it
    equals the first step after a full mjx.forward bit for bit, and the fields a reset is read
    through (body/site poses, contacts) equal forward's."""
    from mujoco import mjx

    world = physics.make_world(PhysicsConfig(n_proxies=0))
    m = world.model
    qpos = jnp.asarray(robot.HOME_QPOS, jnp.float32).at[0:3].set(jnp.array([0.3, -0.2, 0.36]))
    qpos = qpos.at[3:7].set(jnp.array([np.cos(0.35), 0.0, 0.0, np.sin(0.35)], jnp.float32))
    d0 = mjx.make_data(m).replace(qpos=qpos, qvel=jnp.full(m.nv, 0.05, jnp.float32),
                                  ctrl=jnp.asarray(robot.HOME_CTRL, jnp.float32))
    full = sim_jit(lambda d: mjx.forward(m, d))(d0)
    lite = sim_jit(lambda d: physics.position_stage(m, d))(d0)
    for name in ("xpos", "xquat", "xmat", "site_xpos", "geom_xpos", "cam_xpos"):
        np.testing.assert_array_equal(getattr(lite, name), getattr(full, name), err_msg=name)
    np.testing.assert_array_equal(lite._impl.contact.dist, full._impl.contact.dist)
    assert float(jnp.abs(full.qacc).max()) > 0 and float(jnp.abs(lite.qacc).max()) == 0  # lite skips dynamics
    step = sim_jit(lambda d: mjx.step(m, d))
    a, b = step(full), step(lite)
    for name in ("qpos", "qvel", "qacc", "xpos", "sensordata"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
