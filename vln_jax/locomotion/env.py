"""Velocity-command (joystick) env of the Go2 in MJX, with brax's ``Env`` interface.

One env (vmap to many; brax's training wrappers do): 50 Hz control through
``vln_jax.world.physics.control_step`` (0.004 s x 5 MJX substeps, house contact through the
per-env proxy boxes). Actions a [12] in [-1, 1] are joint position targets
``HOME_CTRL + action_scale * a``.

Each env carries its own house (``physics.CollisionBoxes``, from a stack of pre-generated houses,
or all masked for flat floor), a start pose, domain-randomisation factors, the command and
its timers in ``state.info``. brax's AutoResetWrapper restores the first pipeline state and
observation on a fall, so an env keeps its house, start pose and randomisation until the next
full reset (``PPOConfig.num_resets_per_eval``); commands are resampled on timers.

Observations: ``{"state": [45], "privileged_state": [102]}`` (see ``OBS_LAYOUT`` /
``PRIVILEGED_LAYOUT``); the policy reads ``state`` (what a real Go2 measures), the critic
``privileged_state``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from vln_jax.locomotion import policy as policy_lib
from vln_jax.locomotion.config import REWARD_TERMS, LocomotionConfig
from vln_jax.world import physics, robot

# (name, size) in order; the policy observation "state" (defined beside the policy, brax-free)
OBS_LAYOUT: tuple[tuple[str, int], ...] = policy_lib.OBS_LAYOUT
# the critic's "privileged_state": the policy observation followed by these (noise free)
PRIVILEGED_EXTRA: tuple[tuple[str, int], ...] = (
    ("gyro_clean", 3),
    ("gravity_clean", 3),
    ("base_lin_vel", 3),  # m/s, body frame
    ("joint_pos_clean", 12),
    ("joint_vel_clean", 12),
    ("actuator_force", 12),  # Nm
    ("foot_contact", 4),  # 0/1, FL FR RL RR
    ("feet_air_time", 4),  # seconds
    ("trunk_height", 1),  # metres above the floor
    ("friction", 1),  # randomised sliding friction
    ("kp_scale_mean", 1),  # mean randomised motor strength factor
    ("trunk_mass_delta", 1),  # kg
)
OBS_SIZE = sum(n for _, n in OBS_LAYOUT)  # 45
PRIVILEGED_LAYOUT = OBS_LAYOUT + PRIVILEGED_EXTRA
PRIVILEGED_SIZE = sum(n for _, n in PRIVILEGED_LAYOUT)  # 102

FOOT_CONTACT_DIST = 0.005  # metres: a foot with a contact closer than this is "in contact"
POSE_WEIGHTS = np.array([1.0, 1.0, 0.1] * 4, dtype=np.float32)  # [12] hip, thigh, calf


class DomainParams(NamedTuple):
    """One env's randomised model parameters."""

    friction: jax.Array  # [] sliding friction of every geom
    kp_scale: jax.Array  # [12] motor strength factors
    body_mass: jax.Array  # [nbody] kg


class Houses(NamedTuple):
    """A stack of houses for the env constructor (numpy or jax leaves)."""

    boxes: physics.CollisionBoxes  # center/half [H, NP, 3], mask [H, NP]
    starts: np.ndarray  # [H, P, 3] (x, y, yaw) reachable free-floor start poses


def nav_commands(cfg: LocomotionConfig) -> np.ndarray:
    """[3, 3] the navigator's commands: forward, turn left, turn right."""
    c = cfg.command
    return np.array(
        [[c.nav_forward, 0.0, 0.0], [0.0, 0.0, c.nav_yaw_rate], [0.0, 0.0, -c.nav_yaw_rate]],
        dtype=np.float32,
    )


def sample_command(key: jax.Array, cfg: LocomotionConfig, switching: jax.Array) -> jax.Array:
    """[3] a command: standing (stand_prob), a navigation triple (nav_prob, always when
    ``switching``, bar standing; drawn with odds ``nav_weights``) or uniform in the command box."""
    c = cfg.command
    k_mode, k_nav, k_u = jax.random.split(key, 3)
    u = jax.random.uniform(k_mode)
    lo = jnp.array([c.min_vx, -c.max_vy, -c.max_yaw_rate], dtype=jnp.float32)
    hi = jnp.array([c.max_vx, c.max_vy, c.max_yaw_rate], dtype=jnp.float32)
    uniform = jax.random.uniform(k_u, (3,), minval=lo, maxval=hi)
    logits = jnp.log(jnp.asarray(c.nav_weights, jnp.float32))  # [3]; weight 0 -> never
    nav = jnp.asarray(nav_commands(cfg))[jax.random.categorical(k_nav, logits)]
    stand = u < c.stand_prob
    use_nav = switching | (u < c.stand_prob + c.nav_prob)
    cmd = jnp.where(use_nav, nav, uniform)
    return jnp.where(stand, jnp.zeros(3, jnp.float32), cmd)


def _body_frame(data: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(gyro [3], gravity [3], base linear velocity [3]) in the trunk frame."""
    rot = data.xmat[1]  # [3, 3] trunk body -> world
    gyro = data.qvel[3:6]  # free joint angular velocity is in the body frame
    gravity = rot.T @ jnp.array([0.0, 0.0, -1.0])
    linvel = rot.T @ data.qvel[0:3]  # free joint linear velocity is in the world frame
    return gyro, gravity, linvel


def policy_observation(data: mjx.Data, last_act: jax.Array, command: jax.Array) -> jax.Array:
    """The policy's noise-free observation ``state`` [45] (OBS_LAYOUT) for one robot: what the
    navigation env feeds the shipped policy. last_act [12] in [-1, 1]; command [3]."""
    gyro, gravity, _ = _body_frame(data)
    jpos = data.qpos[7:19] - jnp.asarray(robot.HOME_JOINTS, jnp.float32)
    return jnp.concatenate([gyro, gravity, jpos, data.qvel[6:18], last_act, command]).astype(jnp.float32)


class JoystickEnv(Env):
    """Go2 velocity tracking on flat floor and in furnished houses."""

    def __init__(self, cfg: LocomotionConfig, houses: Houses | None = None):
        self.cfg = cfg
        self.world = physics.make_world(cfg.physics)
        self.sys = self.world.model  # brax's DomainRandomizationVmapWrapper swaps this
        mj = self.world.mj_model
        self._mj = mj
        self._dt = float(cfg.ctrl_dt)
        self._foot_geoms = np.array([mj.geom(g).id for g in robot.FOOT_GEOMS], np.int32)
        self._body_geoms = np.array([mj.geom(g).id for g in robot.BODY_GEOMS], np.int32)
        self._foot_sites = np.array(
            [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, s) for s in robot.FOOT_SITES],
            np.int32,
        )
        self._floor = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._trunk_body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, robot.TRUNK_BODY)
        self._home_ctrl = jnp.asarray(robot.HOME_CTRL, jnp.float32)
        self._home_joints = jnp.asarray(robot.HOME_JOINTS, jnp.float32)
        self._lo = jnp.asarray(mj.actuator_ctrlrange[:, 0], jnp.float32)
        self._hi = jnp.asarray(mj.actuator_ctrlrange[:, 1], jnp.float32)
        if houses is None or cfg.num_houses == 0:
            np_ = max(1, cfg.physics.n_proxies)  # control_step asks for the n_proxies nearest boxes
            self._houses = physics.CollisionBoxes(
                np.zeros((1, np_, 3), np.float32),
                np.zeros((1, np_, 3), np.float32),
                np.zeros((1, np_), bool),
            )
            self._starts = np.zeros((1, 1, 3), np.float32)
            self._flat_prob = 1.0
        else:
            b = houses.boxes
            if np.ndim(b.center) != 3 or np.ndim(houses.starts) != 3:
                raise ValueError(
                    "houses: boxes.center must be [H, NP, 3] and starts [H, P, 3]; got "
                    f"{np.shape(b.center)} and {np.shape(houses.starts)}"
                )
            self._houses = physics.CollisionBoxes(
                np.asarray(b.center, np.float32),
                np.asarray(b.half, np.float32),
                np.asarray(b.mask, bool),
            )
            self._starts = np.asarray(houses.starts, np.float32)
            self._flat_prob = float(cfg.flat_prob)
        self._resample_steps = max(1, int(round(cfg.command.resample_s / self._dt)))
        self._switch_steps = max(1, int(round(cfg.command.switch_s / self._dt)))
        r = cfg.randomization
        self._push_lo = max(1, int(round(r.push_interval_min_s / self._dt)))
        self._push_hi = max(self._push_lo + 1, int(round(r.push_interval_max_s / self._dt)))

    # ----------------------------------------------------------------- brax Env interface
    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {"state": (OBS_SIZE,), "privileged_state": (PRIVILEGED_SIZE,)}

    @property
    def action_size(self) -> int:
        return 12

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self._dt

    # ----------------------------------------------------------------- reset
    def _sample_domain(self, key: jax.Array) -> DomainParams:
        r = self.cfg.randomization
        mass0 = jnp.asarray(self._mj.body_mass, jnp.float32)  # [nbody]
        if not r.enable:
            return DomainParams(jnp.float32(self._mj.geom_friction[0, 0]), jnp.ones(12), mass0)
        kf, kk, km, kt = jax.random.split(key, 4)
        friction = jax.random.uniform(kf, (), minval=r.friction_min, maxval=r.friction_max)
        kp = jax.random.uniform(kk, (12,), minval=1 - r.kp_scale, maxval=1 + r.kp_scale)
        scale = jax.random.uniform(
            km, mass0.shape, minval=1 - r.link_mass_scale, maxval=1 + r.link_mass_scale
        )
        mass = mass0 * scale
        dm = jax.random.uniform(kt, (), minval=-r.trunk_mass_delta, maxval=r.trunk_mass_delta)
        mass = mass.at[self._trunk_body].add(dm)
        return DomainParams(friction, kp, mass)

    def model_for(self, dom: DomainParams) -> mjx.Model:
        """The MJX model with one env's randomised friction, masses and motor strength."""
        m = self.sys
        kp = m.actuator_gainprm[:, 0] * dom.kp_scale  # [12]
        return m.replace(
            geom_friction=m.geom_friction.at[:, 0].set(dom.friction),
            body_mass=dom.body_mass,
            actuator_gainprm=m.actuator_gainprm.at[:, 0].set(kp),
            actuator_biasprm=m.actuator_biasprm.at[:, 1].set(-kp),
        )

    def reset(self, rng: jax.Array) -> State:
        (k_house, k_flat, k_start, k_fxy, k_fyaw, k_dom, k_q, k_cmd, k_sw, k_push, k_next) = (
            jax.random.split(rng, 11)
        )
        h = jax.random.randint(k_house, (), 0, self._houses.mask.shape[0])
        flat = jax.random.uniform(k_flat) < self._flat_prob
        house = jax.tree.map(lambda x: jnp.asarray(x)[h], self._houses)
        boxes = house._replace(mask=house.mask & ~flat)  # [NP] masks: empty house on flat floor
        p = jax.random.randint(k_start, (), 0, self._starts.shape[1])
        start = jnp.asarray(self._starts)[h, p]  # [3]
        rad = self.cfg.flat_spawn_radius
        flat_xy = jax.random.uniform(k_fxy, (2,), minval=-rad, maxval=rad)
        flat_yaw = jax.random.uniform(k_fyaw, (), minval=-jnp.pi, maxval=jnp.pi)
        xy = jnp.where(flat, flat_xy, start[:2])
        yaw = jnp.where(flat, flat_yaw, start[2])

        dom = self._sample_domain(k_dom)
        world = self.world._replace(model=self.model_for(dom))
        n = self.cfg.randomization.init_joint_noise if self.cfg.randomization.enable else 0.0
        dq = jax.random.uniform(k_q, (12,), minval=-n, maxval=n)  # [12] rad
        qpos = jnp.asarray(robot.HOME_QPOS, jnp.float32)  # [19]
        qpos = qpos.at[0:2].set(xy).at[7:19].add(dq)
        qpos = qpos.at[3:7].set(jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
        data = mjx.make_data(world.model).replace(qpos=qpos, ctrl=self._home_ctrl)
        data = physics.position_stage(world.model, data)  # (as physics.reset_data, plus joint noise)

        switching = jax.random.uniform(k_sw) < self.cfg.command.switch_prob
        cmd = sample_command(k_cmd, self.cfg, switching)
        info: dict[str, Any] = {
            "rng": k_next,
            "command": cmd,  # [3]
            "switching": switching,  # [] bool
            "block_left": jnp.int32(self._resample_steps),  # steps to a new command block
            "cmd_left": jnp.where(switching, self._switch_steps, self._resample_steps).astype(
                jnp.int32
            ),
            "push_left": jax.random.randint(k_push, (), self._push_lo, self._push_hi),
            "last_act": jnp.zeros(12, jnp.float32),  # [12]
            "feet_air_time": jnp.zeros(4, jnp.float32),  # [4] seconds
            "last_contact": jnp.ones(4, bool),  # [4]
            "boxes": boxes,  # CollisionBoxes [NP, ...]
            "domain": dom,
            "flat": flat,  # [] bool
            "fell": jnp.float32(0.0),
        }
        contact = self._foot_contact(data)
        obs = self._obs(data, info, contact, jax.random.fold_in(k_next, 1))
        metrics = {name: jnp.float32(0.0) for name in REWARD_TERMS}
        return State(data, obs, jnp.float32(0.0), jnp.float32(0.0), metrics, info)

    # ----------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.cfg
        info = dict(state.info)
        rng, k_cmd, k_sw, k_push, k_pdir, k_pmag, k_noise = jax.random.split(info["rng"], 7)
        action = jnp.clip(action, -1.0, 1.0)  # [12]
        data: mjx.Data = state.pipeline_state
        dom: DomainParams = info["domain"]

        # random pushes: a horizontal velocity kick every push_interval seconds
        if cfg.randomization.enable and cfg.randomization.push_enable:
            push_left = info["push_left"] - 1
            kick = push_left <= 0
            ang = jax.random.uniform(k_pdir, (), minval=-jnp.pi, maxval=jnp.pi)
            mag = jax.random.uniform(k_pmag, (), maxval=cfg.randomization.push_max_vel)
            dv = jnp.where(kick, mag, 0.0) * jnp.array([jnp.cos(ang), jnp.sin(ang)])
            data = data.replace(qvel=data.qvel.at[0:2].add(dv))
            info["push_left"] = jnp.where(
                kick, jax.random.randint(k_push, (), self._push_lo, self._push_hi), push_left
            )

        feet_before = data.site_xpos[self._foot_sites]  # [4, 3]
        ctrl = jnp.clip(self._home_ctrl + cfg.action_scale * action, self._lo, self._hi)
        world = self.world._replace(model=self.model_for(dom))
        data = physics.control_step(world, data, ctrl, info["boxes"])
        foot_vel = (data.site_xpos[self._foot_sites] - feet_before) / self._dt  # [4, 3]

        contact = self._foot_contact(data)  # [4] bool
        contact_filt = contact | info["last_contact"]
        first_contact = (info["feet_air_time"] > 0.0) & contact_filt
        air_time = info["feet_air_time"] + self._dt

        done = self._fell(data)
        terms = self._reward_terms(
            data, action, info, contact, first_contact, air_time, foot_vel, done
        )
        scaled = {k: v * getattr(cfg.reward, k) * self._dt for k, v in terms.items()}
        reward = sum(scaled.values())
        if cfg.reward.clip_negative:
            reward = jnp.maximum(reward, 0.0)

        # bookkeeping
        info["feet_air_time"] = jnp.where(contact_filt, 0.0, air_time)
        info["last_contact"] = contact
        info["last_act"] = action
        info["fell"] = done.astype(jnp.float32)
        # command timers: blocks of resample_s; a switching block changes command every switch_s
        block_left = info["block_left"] - 1
        new_block = block_left <= 0
        switching = jnp.where(
            new_block, jax.random.uniform(k_sw) < cfg.command.switch_prob, info["switching"]
        )
        cmd_left = jnp.where(new_block, 0, info["cmd_left"] - 1)
        new_cmd = cmd_left <= 0
        info["command"] = jnp.where(new_cmd, sample_command(k_cmd, cfg, switching), info["command"])
        info["cmd_left"] = jnp.where(
            new_cmd, jnp.where(switching, self._switch_steps, self._resample_steps), cmd_left
        ).astype(jnp.int32)
        info["block_left"] = jnp.where(new_block, self._resample_steps, block_left).astype(
            jnp.int32
        )
        info["switching"] = switching
        info["rng"] = rng

        obs = self._obs(data, info, contact, k_noise)
        return state.replace(
            pipeline_state=data,
            obs=obs,
            reward=reward.astype(jnp.float32),
            done=done.astype(jnp.float32),
            metrics={**state.metrics, **scaled},  # keeps keys wrappers added
            info=info,
        )

    # ----------------------------------------------------------------- pieces
    def _foot_contact(self, data: mjx.Data) -> jax.Array:
        """[4] bool: a contact of each foot sphere (floor or house) closer than 5 mm."""
        geom = data.contact.geom  # [C, 2]
        near = data.contact.dist < FOOT_CONTACT_DIST  # [C]
        hit = (geom[:, None, 0] == self._foot_geoms) | (geom[:, None, 1] == self._foot_geoms)
        return jnp.any(hit & near[:, None], axis=0)

    def body_floor_contact(self, data: mjx.Data) -> jax.Array:
        """[] bool: a body (non-foot) sphere penetrates the floor."""
        geom = data.contact.geom  # [C, 2]
        pen = data.contact.dist < 0.0
        body = jnp.any(
            (geom[:, None, 0] == self._body_geoms) | (geom[:, None, 1] == self._body_geoms),
            axis=1,
        )
        floor = (geom[:, 0] == self._floor) | (geom[:, 1] == self._floor)
        return jnp.any(pen & body & floor)

    def _fell(self, data: mjx.Data) -> jax.Array:
        _, gravity, _ = _body_frame(data)
        tilt_cos = -gravity[2]  # cos of the angle between trunk z and world z
        low = data.qpos[2] < self.cfg.min_height
        tilted = tilt_cos < np.cos(np.deg2rad(self.cfg.max_tilt_deg))
        bad = jnp.any(~jnp.isfinite(data.qpos)) | jnp.any(~jnp.isfinite(data.qvel))
        return low | tilted | self.body_floor_contact(data) | bad

    def _reward_terms(
        self, data, action, info, contact, first_contact, air_time, foot_vel, done
    ) -> dict[str, jax.Array]:
        rc = self.cfg.reward
        cmd = info["command"]  # [3]
        gyro, gravity, linvel = _body_frame(data)
        q = data.qpos[7:19]  # [12]
        moving = jnp.linalg.norm(cmd) > 0.05
        still = jnp.linalg.norm(cmd) < 0.01
        tau = data.actuator_force  # [12]
        return {
            "tracking_lin_vel": jnp.exp(-jnp.sum((cmd[:2] - linvel[:2]) ** 2) / rc.tracking_sigma),
            "tracking_ang_vel": jnp.exp(-((cmd[2] - gyro[2]) ** 2) / rc.tracking_ang_sigma),
            "lin_vel_z": linvel[2] ** 2,
            "ang_vel_xy": jnp.sum(gyro[:2] ** 2),
            "orientation": jnp.sum(gravity[:2] ** 2),
            "torques": jnp.sum(tau**2),
            "action_rate": jnp.sum((action - info["last_act"]) ** 2),
            "feet_air_time": jnp.sum((air_time - rc.air_time_target) * first_contact) * moving,
            "feet_slip": jnp.sum(jnp.sum(foot_vel[:, :2] ** 2, axis=-1) * contact),
            "stand_still": jnp.sum(jnp.abs(q - self._home_joints)) * still,
            "termination": done.astype(jnp.float32),
            "pose": jnp.exp(-jnp.sum(POSE_WEIGHTS * (q - self._home_joints) ** 2)),
        }

    def _obs(self, data: mjx.Data, info: dict, contact: jax.Array, key: jax.Array) -> dict:
        nc = self.cfg.noise
        gyro, gravity, linvel = _body_frame(data)
        jpos = data.qpos[7:19] - self._home_joints
        jvel = data.qvel[6:18]
        k1, k2, k3, k4 = jax.random.split(key, 4)

        def noisy(k, x, s):
            return x + nc.level * s * jax.random.uniform(k, x.shape, minval=-1.0, maxval=1.0)

        state = jnp.concatenate(
            [
                noisy(k1, gyro, nc.gyro),
                noisy(k2, gravity, nc.gravity),
                noisy(k3, jpos, nc.joint_pos),
                noisy(k4, jvel, nc.joint_vel),
                info["last_act"],
                info["command"],
            ]
        )  # [45]
        dom: DomainParams = info["domain"]
        mass0 = float(self._mj.body_mass[self._trunk_body])
        priv = jnp.concatenate(
            [
                state,
                gyro,
                gravity,
                linvel,
                jpos,
                jvel,
                data.actuator_force,
                contact.astype(jnp.float32),
                info["feet_air_time"],
                data.qpos[2:3],
                dom.friction[None],
                jnp.mean(dom.kp_scale)[None],
                (dom.body_mass[self._trunk_body] - mass0)[None],
            ]
        )  # [102]
        return {"state": state.astype(jnp.float32), "privileged_state": priv.astype(jnp.float32)}


def start_open_cells(cfg: LocomotionConfig, geo) -> int:  # noqa: ANN001
    """Free grid cells all around a start cell (``export.free_poses``' ``open_cells``) so that
    the start is ``cfg.start_clearance`` m from obstacles: the grid's ``geo.clearance`` plus
    whole cells."""
    extra = (cfg.start_clearance - geo.clearance) / geo.cell_size
    return max(0, int(np.ceil(extra - 1e-6)))


def make_houses(cfg: LocomotionConfig, geodesic=None) -> Houses | None:  # noqa: ANN001
    """Generate ``cfg.num_houses`` houses on the host with reachable start poses on open floor
    (``cfg.start_clearance`` m from every obstacle, so no start touches the house at any yaw)."""
    if cfg.num_houses == 0:
        return None
    from vln_jax.config import WorldConfig
    from vln_jax.world.export import free_poses
    from vln_jax.world.scene import generate_house

    wcfg = WorldConfig(scene=cfg.scene, physics=cfg.physics)
    if geodesic is not None:
        wcfg = WorldConfig(scene=cfg.scene, physics=cfg.physics, geodesic=geodesic)
    open_cells = start_open_cells(cfg, wcfg.geodesic)
    boxes, starts = [], []
    for i in range(cfg.num_houses):
        seed = cfg.house_seed + i
        house = generate_house(seed, wcfg.scene, wcfg.geodesic)
        b = physics.collision_boxes(house.to_arrays())
        boxes.append(jax.tree.map(np.asarray, b))
        starts.append(
            free_poses(
                house,
                wcfg,
                cfg.starts_per_house,
                np.random.default_rng([seed, 11]),
                open_cells=open_cells,
            )
        )
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *boxes)
    return Houses(stacked, np.stack(starts).astype(np.float32))
