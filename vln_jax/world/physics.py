"""The MJX world: the Go2 plus a house's static geometry, batched over envs in different houses.

Contact between the robot and a house goes through a fixed number of *proxy* boxes in the MJX
model (``PhysicsConfig.n_proxies``): before every control step each env copies the house boxes
nearest to its trunk into its proxies (``geom_pos`` / ``geom_size`` are per-env model fields).
The candidate collision pairs are therefore (body spheres) x (proxies) + (all spheres) x (floor),
whatever the house holds, so the compile time and the step cost do not grow with the house
(MJX evaluates every candidate pair every step). Cylinders collide as their bounding boxes.
``benchmark world`` measures this against putting every house geom into the model.

Collision bits: feet contype 3, body spheres contype 2 (robot.py); floor conaffinity 3,
proxies conaffinity 2, so every robot sphere touches the floor and the house, never itself.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from vln_jax.config import PhysicsConfig
from vln_jax.world import robot
from vln_jax.world.scene_arrays import PAD_Z, SceneArrays

PROXY_PREFIX = "house_proxy_"
# Only house geometry whose bottom is below this can touch the robot (trunk top ~0.45 m when
# standing, ~0.6 m in a rear-up); higher geometry (table tops, wall cupboards) is skipped.
ROBOT_TOP = 0.65
PROXY_CULL = 3.0  # metres: boxes farther than this from the trunk are never proxies


class CollisionBoxes(NamedTuple):
    """House geometry as the robot's contact sees it."""

    center: jax.Array  # [NP, 3] metres
    half: jax.Array  # [NP, 3] half extents
    mask: jax.Array  # [NP] bool


class World(NamedTuple):
    """Static handles of the MJX world (not a pytree of per-env state)."""

    mj_model: mujoco.MjModel
    model: mjx.Model
    proxy_ids: np.ndarray  # [K] int geom ids of the proxies
    cfg: PhysicsConfig


def proxy_geoms_xml(k: int) -> list[str]:
    return [
        f'<geom name="{PROXY_PREFIX}{i}" type="box" pos="0 0 {PAD_Z}" size="0.01 0.01 0.01" '
        f'contype="0" conaffinity="2" group="4" rgba="0.9 0.2 0.2 0.0" friction="0.6 0.005 0.0001"/>'
        for i in range(k)
    ]


def world_xml(cfg: PhysicsConfig, extra_worldbody: list[str] | None = None) -> str:
    opt = (
        f'<option timestep="{cfg.timestep}" iterations="{cfg.solver_iterations}" '
        f'ls_iterations="{cfg.ls_iterations}"/>'
    )
    sections = [opt]
    if cfg.max_contacts > 0:
        # after the narrow phase MJX keeps only the max_contact_points deepest contacts, so the
        # solver's size stays fixed however many proxy pairs are candidates
        sections.append(f'<custom><numeric name="max_contact_points" data="{cfg.max_contacts}"/></custom>')
    return robot.go2_world_xml(
        extra_worldbody=proxy_geoms_xml(cfg.n_proxies) + list(extra_worldbody or []),
        floor=True,
        extra_sections=sections,
    )


def make_world(cfg: PhysicsConfig | None = None, extra_worldbody: list[str] | None = None) -> World:
    cfg = cfg or PhysicsConfig()
    mj_model = mujoco.MjModel.from_xml_string(world_xml(cfg, extra_worldbody))
    ids = np.array(
        [
            mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, f"{PROXY_PREFIX}{i}")
            for i in range(cfg.n_proxies)
        ],
        dtype=np.int32,
    )
    return World(mj_model, mjx.put_model(mj_model), ids, cfg)


def collision_boxes(scene: SceneArrays) -> CollisionBoxes:
    """Boxes and cylinders (as bounding boxes) that can touch the robot."""
    cyl_half = jnp.stack([scene.cyl_radius, scene.cyl_radius, scene.cyl_half_height], axis=-1)
    center = jnp.concatenate([scene.box_center, scene.cyl_center], axis=-2)
    half = jnp.concatenate([scene.box_half, cyl_half], axis=-2)
    mask = jnp.concatenate([scene.box_mask, scene.cyl_mask], axis=-1)
    mask = mask & (center[..., 2] - half[..., 2] < ROBOT_TOP)
    return CollisionBoxes(center, half, mask)


def nearest_boxes(boxes: CollisionBoxes, xy: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """The ``k`` boxes nearest (xy distance to their footprint) to ``xy`` [2].

    Returns (center [k, 3], half [k, 3]); slots with no box within PROXY_CULL are parked far
    below the floor with a tiny size.
    """
    gap = jnp.maximum(jnp.abs(xy - boxes.center[:, :2]) - boxes.half[:, :2], 0.0)  # [NP, 2]
    dist = jnp.where(boxes.mask, jnp.linalg.norm(gap, axis=-1), jnp.inf)  # [NP]
    neg, idx = jax.lax.top_k(-dist, k)
    ok = (-neg < PROXY_CULL)[:, None]
    park_c = jnp.array([0.0, 0.0, PAD_Z], dtype=boxes.center.dtype)
    center = jnp.where(ok, boxes.center[idx], park_c)
    half = jnp.where(ok, boxes.half[idx], 0.01)
    return center, half


def with_proxies(world: World, model: mjx.Model, center: jax.Array, half: jax.Array) -> mjx.Model:
    """The model with its proxies moved onto the given boxes ([K, 3] each)."""
    ids = jnp.asarray(world.proxy_ids)
    return model.replace(
        geom_pos=model.geom_pos.at[ids].set(center),
        geom_size=model.geom_size.at[ids].set(half),
        geom_rbound=model.geom_rbound.at[ids].set(jnp.linalg.norm(half, axis=-1)),
    )


def control_step(world: World, data: mjx.Data, ctrl: jax.Array, boxes: CollisionBoxes) -> mjx.Data:
    """One 50 Hz control step for ONE env: refresh proxies, then ``substeps`` MJX steps.

    data: one env's mjx.Data; ctrl: [12] joint position targets; boxes: that env's house.
    vmap over (data, ctrl, boxes) for a batch of envs in different houses.
    """
    model = world.model
    if world.cfg.n_proxies > 0:
        center, half = nearest_boxes(boxes, data.qpos[:2], world.cfg.n_proxies)
        model = with_proxies(world, model, center, half)
    data = data.replace(ctrl=ctrl)

    def sub(d: mjx.Data, _: None) -> tuple[mjx.Data, None]:
        return mjx.step(model, d), None

    data, _ = jax.lax.scan(sub, data, None, length=world.cfg.substeps)
    return data


def position_stage(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """The position-dependent part of ``mjx.forward`` that a fresh state is read through: body and
    site poses (kinematics, com_pos), camera poses (camlight) and the contacts (collision).

    Used instead of ``mjx.forward`` at reset: ``mjx.step`` recomputes every derived quantity from
    (qpos, qvel, ctrl, act, qacc_warmstart, time) before integrating, so the first step after this
    equals the first step after a full forward bit for bit (tests/world/test_physics.py), while the
    compiled reset skips the mass matrix, constraint build, solver and sensors (the MJX forward
    program is 6.9 s of CPU compile against 2.6 s for this one). Fields it leaves at their
    ``make_data`` values (qacc, efc_*, qfrc_*, sensordata, ...) are only valid after a step."""
    data = mjx.kinematics(model, data)
    data = mjx.com_pos(model, data)
    data = mjx.camlight(model, data)
    return mjx.collision(model, data)


def reset_data(world: World, base_xy: jax.Array, yaw: jax.Array) -> mjx.Data:
    """Go2 in its home pose standing at ``base_xy`` [2] facing ``yaw`` (radians); poses and contacts
    computed (:func:`position_stage`), the rest by the first step."""
    qpos = jnp.asarray(robot.HOME_QPOS, dtype=jnp.float32)
    qpos = qpos.at[0:2].set(base_xy)
    qpos = qpos.at[3:7].set(jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
    data = mjx.make_data(world.model)
    data = data.replace(qpos=qpos, ctrl=jnp.asarray(robot.HOME_CTRL, dtype=jnp.float32))
    return position_stage(world.model, data)
