"""The navigation env: discrete actions on top of the locomotion policy in MJX (jittable, pure).

One env (vmap to many, each in its own house): ``reset(world, house, episode) -> NavState``,
``step(env, state, action) -> NavState``. An action is held for ``steps_per_action`` (20)
50 Hz control steps of the locomotion policy: move forward -> (0.6, 0, 0), turn left ->
(0, 0, 0.5), turn right -> (0, 0, -0.5), stop -> (0, 0, 0) and, in long-horizon mode, the end of
the current subtask. After each action the env renders the camera frame (RGB, depth, semantic)
at the Go2's real camera pose and updates the bookkeeping (geodesic distance to the goal, path
length, collisions, falls). Episodes end: within ``success_distance`` (xy, geodesic) of the goal
in 3-action mode, on the last subtask's stop in long-horizon mode, after ``max_control_steps``,
or on a fall.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from vln_jax.config import CameraConfig, GeodesicConfig, _check_float, _check_int
from vln_jax.locomotion import policy as loco_policy
from vln_jax.locomotion.env import policy_observation
from vln_jax.nav.expert import COMMANDS, STOP
from vln_jax.sim_jit import sim_jit
from vln_jax.world import camera, geodesic, physics, render
from vln_jax.world.scene_arrays import SceneArrays

MAX_SUBTASKS = 4  # fixed budget of navigation subtasks (long-horizon mode), masked


@dataclass(frozen=True)
class NavConfig:
    SECTION = "nav"
    long_horizon: bool = False  # 4 actions with stop (subtasks) instead of 3 ending on arrival
    steps_per_action: int = 20  # 50 Hz control steps per discrete action (0.4 s)
    max_control_steps: int = 3200
    success_distance: float = 1.0  # metres, geodesic
    fall_height: float = 0.15  # metres: trunk below this is a fall
    fall_tilt_deg: float = 60.0  # degrees of roll/pitch
    action_scale: float = 0.5  # of the locomotion policy (from its file's meta)
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    geodesic: GeodesicConfig = dataclasses.field(default_factory=GeodesicConfig)

    def __post_init__(self) -> None:
        _check_int(self, "steps_per_action", 1, 1000)
        _check_int(self, "max_control_steps", 1, 10**7)
        _check_float(self, "success_distance", 0.0, 10.0, lo_open=True)
        _check_float(self, "fall_height", 0.0, 1.0)
        _check_float(self, "fall_tilt_deg", 1.0, 180.0)
        _check_float(self, "action_scale", 0.0, 10.0, lo_open=True)


class NavEnv(NamedTuple):
    """Static parts: the MJX world, the policy weights, the config (closed over, not traced)."""

    world: physics.World
    policy: loco_policy.PolicyParams
    cfg: NavConfig


class NavState(NamedTuple):
    data: mjx.Data  # physics state of this env
    last_act: jax.Array  # [12] the locomotion policy's last action
    scene: SceneArrays  # this env's house (rendering)
    boxes: physics.CollisionBoxes  # this env's house (contact)
    grid_origin: jax.Array  # [2]
    fields: jax.Array  # [MAX_SUBTASKS, G, G] geodesic distance to each subtask's goal set
    n_subtasks: jax.Array  # [] int32 (1 in 3-action mode)
    subtask: jax.Array  # [] int32 index of the current subtask
    subtask_success: jax.Array  # [MAX_SUBTASKS] bool, set when a subtask ends within D_s
    subtask_ne: jax.Array  # [MAX_SUBTASKS] float32 geodesic distance when the subtask ended (inf: never)
    control_steps: jax.Array  # [] int32
    actions: jax.Array  # [] int32 decisions taken
    distance: jax.Array  # [] float32 geodesic distance to the current goal
    min_distance: jax.Array  # [] float32 (oracle success)
    path_length: jax.Array  # [] float32 metres walked (xy)
    collisions: jax.Array  # [] int32 decisions during which a body sphere touched the house
    fell: jax.Array  # [] bool
    done: jax.Array  # [] bool
    success: jax.Array  # [] bool (3-action: arrived; long-horizon: every subtask succeeded)
    frame: render.Frame  # observation after the last action (rgb, depth, semantic)
    cam_offset: jax.Array  # [3] float32 camera position in the trunk frame (camera.mount_offset)


def trunk_tilt_cos(data: mjx.Data) -> jax.Array:
    return data.xmat[1][2, 2]  # z-axis of the trunk vs world z


# ``render.render`` as a nested jit: the reset and every step of a program render one camera with
# the same shapes, so JAX traces the renderer once per program and reuses that trace (under vmap
# its batching rule traces the renderer three times a call: ~3 s a call on CPU). XLA inlines the
# call, so the compiled program computes the same values (checked bit for bit on a closed-loop
# navigator rollout: every output equal; tracing 19.2 -> 13.2 s).
_render = sim_jit(render.render, static_argnames=("cfg", "tiling"))


def observe(env: NavEnv, state_data: mjx.Data, scene: SceneArrays, cam_offset: jax.Array) -> render.Frame:
    """The frame of the camera at ``cam_offset`` [3] (trunk frame) on the robot of ``state_data``."""
    pos, quat = camera.camera_pose(state_data.qpos[:3], state_data.qpos[3:7], cam_offset)
    return _render(scene, pos, quat, cfg=env.cfg.camera)


def blank_frame() -> render.Frame:
    """The frame of an env that does not render (``with_frame=False``): scalar zeros, no pixels."""
    return render.Frame(rgb=jnp.zeros((), jnp.uint8), depth=jnp.zeros((), jnp.float32),
                        semantic=jnp.zeros((), jnp.int32), valid=jnp.zeros((), bool))


def reset(env: NavEnv, scene: SceneArrays, fields: jax.Array, n_subtasks: jax.Array, start: jax.Array,
          cam_offset: jax.Array | None = None, with_frame: bool = True) -> NavState:
    """start [3] (x, y, yaw); fields [MAX_SUBTASKS, G, G]; n_subtasks [] int32; cam_offset [3]:
    the camera's trunk-frame position for this episode (default: ``env.cfg.camera.mount``'s; an
    argument lets one compiled rollout render from any mount). ``with_frame=False`` (static): no
    frame is rendered (``blank_frame``), for agents that do not look (the baselines)."""
    if cam_offset is None:
        cam_offset = camera.mount_offset(env.cfg.camera.mount)
    cam_offset = jnp.asarray(cam_offset, jnp.float32)
    data = physics.reset_data(env.world, start[:2], start[2])
    origin = geodesic.grid_origin(scene, env.cfg.geodesic)
    d = geodesic.geodesic_distance(fields[0], origin, start[:2], env.cfg.geodesic)
    boxes = physics.collision_boxes(scene)
    return NavState(
        data=data, last_act=jnp.zeros(12, jnp.float32), scene=scene, boxes=boxes, grid_origin=origin,
        fields=fields, n_subtasks=jnp.asarray(n_subtasks, jnp.int32), subtask=jnp.int32(0),
        subtask_success=jnp.zeros(MAX_SUBTASKS, bool), subtask_ne=jnp.full(MAX_SUBTASKS, jnp.inf, jnp.float32),
        control_steps=jnp.int32(0), actions=jnp.int32(0), distance=d, min_distance=d,
        path_length=jnp.float32(0.0), collisions=jnp.int32(0), fell=jnp.bool_(False), done=jnp.bool_(False),
        success=jnp.bool_(False), frame=observe(env, data, scene, cam_offset) if with_frame else blank_frame(),
        cam_offset=cam_offset)


def _house_contact(env: NavEnv, data: mjx.Data) -> jax.Array:
    """[] bool: any contact with a proxy box closer than 1 mm."""
    c = data._impl.contact
    ids = jnp.asarray(env.world.proxy_ids)
    house = jnp.isin(c.geom1, ids) | jnp.isin(c.geom2, ids)
    return jnp.any(house & (c.dist < 1e-3))


def step(env: NavEnv, state: NavState, action: jax.Array, with_frame: bool = True) -> NavState:
    """One discrete action (int32 id, expert.STOP/FORWARD/LEFT/RIGHT) for one env. A done env
    does not move (its state is returned unchanged but for the frame). ``with_frame=False``
    (static): no frame is rendered (``blank_frame``)."""
    cfg = env.cfg
    cmd = jnp.asarray(COMMANDS, jnp.float32)[action]  # [3]
    is_stop = cfg.long_horizon & (action == STOP)

    def ctrl(carry, _):
        data, last, touched = carry
        obs = policy_observation(data, last, cmd)
        a = loco_policy.policy(env.policy, obs)
        data = physics.control_step(env.world, data, loco_policy.joint_targets(a, cfg.action_scale), state.boxes)
        return (data, a, touched | _house_contact(env, data)), None

    init = (state.data, state.last_act, jnp.bool_(False))
    (data, last, touched), _ = jax.lax.scan(ctrl, init, None, length=cfg.steps_per_action)
    # a stop (long-horizon) or a finished episode does not move the robot
    frozen = state.done | is_stop
    data = jax.tree.map(lambda new, old: jnp.where(frozen, old, new), data, state.data)
    last = jnp.where(frozen, state.last_act, last)
    touched = touched & ~frozen

    geo = cfg.geodesic
    xy = data.qpos[:2]
    moved = jnp.linalg.norm(xy - state.data.qpos[:2])
    field = state.fields[state.subtask]
    dist = geodesic.robot_distance(field, state.grid_origin, xy, geo)
    fell = (data.qpos[2] < cfg.fall_height) | (trunk_tilt_cos(data) < jnp.cos(jnp.deg2rad(cfg.fall_tilt_deg)))
    fell = (fell | ~jnp.all(jnp.isfinite(data.qpos))) & ~state.done
    steps = state.control_steps + jnp.where(frozen, 0, cfg.steps_per_action)

    # subtask bookkeeping (long-horizon): a stop ends the current subtask
    ended = is_stop & ~state.done
    ok_now = dist < cfg.success_distance
    k = state.subtask
    sub_success = state.subtask_success.at[k].set(jnp.where(ended, ok_now, state.subtask_success[k]))
    sub_ne = state.subtask_ne.at[k].set(jnp.where(ended, dist, state.subtask_ne[k]))
    next_k = jnp.where(ended, jnp.minimum(k + 1, MAX_SUBTASKS - 1), k)
    last_subtask_ended = ended & (k + 1 >= state.n_subtasks)
    next_field_dist = geodesic.robot_distance(state.fields[next_k], state.grid_origin, xy, geo)
    dist_now = jnp.where(ended & ~last_subtask_ended, next_field_dist, dist)

    if cfg.long_horizon:
        success = last_subtask_ended & jnp.all(jnp.where(jnp.arange(MAX_SUBTASKS) < state.n_subtasks, sub_success, True))
        arrived_done = last_subtask_ended
    else:
        success = ok_now & ~state.done
        arrived_done = success
    done = state.done | arrived_done | fell | (steps >= cfg.max_control_steps)
    new = state._replace(
        data=data, last_act=last, subtask=jnp.where(state.done, k, next_k), subtask_success=sub_success,
        subtask_ne=sub_ne, control_steps=steps, actions=state.actions + jnp.where(state.done, 0, 1),
        distance=jnp.where(state.done, state.distance, dist_now),
        min_distance=jnp.minimum(state.min_distance, jnp.where(state.done, jnp.inf, dist)),
        path_length=state.path_length + jnp.where(frozen, 0.0, moved),
        collisions=state.collisions + touched.astype(jnp.int32), fell=state.fell | fell, done=done,
        success=state.success | success)
    return new._replace(frame=observe(env, data, state.scene, state.cam_offset) if with_frame else blank_frame())
