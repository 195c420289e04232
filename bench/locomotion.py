"""Locomotion benchmark: the trained joystick policy in the loop on the MJX Go2, pure JAX.

    python -m experiments.benchmark locomotion --part quality|throughput|all [flags]

Quality (``--part quality``): for each command -- forward (0.6, 0, 0), turn left (0, 0, +0.5),
turn right (0, 0, -0.5), stand (0, 0, 0) and "switching" (a random one of the three navigation
commands every 0.4 s, the navigator's action length) -- over ``--envs`` envs x ``--seconds`` s,
under three conditions: ``flat`` (empty floor, nominal model), ``furnished`` (the env's houses,
envs at the pre-sampled free-floor starts, nominal model) and ``randomized`` (flat floor, the
env's domain randomisation: friction, link / trunk masses, motor strength, initial joint noise).
``forward_steered`` is forward with a wall reflex: while a house box is within ``STEER_REACH``
m ahead of the trunk (``STEER_REACH + STEER_HYSTERESIS`` once turning) the robot is commanded to
turn left in place, then forward again -- how the navigator uses the gait (forward through free
space, turns at walls); in ``furnished`` it measures forward tracking and falls in free
corridors rather than pressed into a wall, and equals ``forward`` on the flat floor.
Observation noise and pushes are off. Reported per row (after a ``--warmup`` s start-up that
only counts towards falls; envs that fell are dropped from the velocity statistics, and so are
the steps on which a robot touches house geometry and the ``--contact-recovery`` s (default: the
warm-up) after each touch: a robot walking into a wall cannot track 0.6 m/s, and one just off
it is stopped there, rebounding, as at the start; the furnished condition tests that the gait
stays upright and tracks the command in the free space between walls; ``blocked_frac`` and
``recovering_frac`` report the shares left out, ``tracking_err_contact_only`` the error with
only the touching steps left out, the rule before session 26):
  tracking_err   moving commands: |mean tracked velocity - cmd| / |cmd| (forward: body vx;
                 turns: body yaw rate), for switching averaged over the three commands by the
                 steps each was in force (the response lag after every switch counts)
  step_err       the per-step version: mean over steps of |v_t - cmd_t| / |cmd_t| (includes the
                 gait's within-stride oscillation, so it is never 0; reported, not a target)
  drift_m_s      mean |body vy|
  stand_speed_m_s, stand_yaw_rad_s   stand: mean |v_xy| and mean |yaw rate|
  falls          fraction of envs whose trunk went below ``min_height`` or tilted beyond
                 ``max_tilt_deg`` at any time; falls_env also counts the env's body-floor
                 contact termination
Targets (``TARGETS``): tracking_err <= 10% of the command (stand: speed <= 10% of 0.6 m/s and
yaw rate <= 10% of 0.5 rad/s), drift <= 0.05 m/s, falls <= 0.5%; pass/fail per row.

Throughput (``--part throughput``): env (control) steps/s, each = ``substeps`` MJX steps, with
the policy in the loop vs bare physics (the home ctrl held, no policy forward) at ``--batches``,
flat and furnished, same run; plus the policy MLP alone, its FLOPs per step (counted, and XLA's
cost analysis) and achieved / fp32 peak.

Everything is one jitted ``lax.scan`` over control steps in chunks of ``--chunk`` steps, with the
statistics accumulated in the carry (no trajectories are stored), so 16384 envs x 1000 steps
fit. JSON (``bench/results/locomotion_<part>_<device>.json``) is rewritten after every row.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import device_info, peak_fp32, print_table, time_fn, write_result
from vln_jax.config import from_dict, to_dict
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P
from vln_jax.locomotion.config import LocomotionConfig, LocomotionTrainConfig, PPOConfig
from vln_jax.sim_jit import sim_jit
from vln_jax.world import physics, robot

DEFAULT_POLICY = "data/policies/go2_joystick/policy.npz"
MODES: tuple[str, ...] = (
    "forward",
    "turn_left",
    "turn_right",
    "stand",
    "switching",
    "forward_steered",
)
N_CMD = 4  # fixed commands: forward, turn left, turn right, stand (rows of command_table)
SWITCHING = 4  # mode index of "switching"
STEERED = 5  # mode index of "forward_steered"
STEER_REACH = 0.5  # m ahead of the trunk centre a house box makes a steered robot turn
STEER_HYSTERESIS = 0.25  # m added to the reach while turning (turns past the corner)
STEER_HALF_WIDTH = 0.15  # m: the probe's lateral offsets (the Go2 body is ~0.3 m wide)
STEER_PROBE_Z = 0.2  # m above the floor: the probe's height (legs and trunk)
CONDITIONS: tuple[str, ...] = ("flat", "furnished", "randomized")
TARGETS: dict[str, float] = {
    "tracking_err": 0.10,  # fraction of the command
    "drift_m_s": 0.05,  # mean |body vy|
    "falls": 0.005,  # fraction of envs
    "stand_speed_m_s": 0.06,  # 10% of the 0.6 m/s forward command
    "stand_yaw_rad_s": 0.05,  # 10% of the 0.5 rad/s turn command
}


# ----------------------------------------------------------------------------- config / policy
def command_table(cfg: LocomotionConfig) -> np.ndarray:
    """[4, 3] forward, turn left, turn right (the navigator's), stand."""
    return np.concatenate([E.nav_commands(cfg), np.zeros((1, 3), np.float32)]).astype(np.float32)


def env_config_from_meta(meta: dict[str, Any]) -> LocomotionConfig:
    """The env config the policy was trained with (``meta["config"]``), else the default;
    ``action_scale`` always from the policy's meta."""
    cfg = LocomotionConfig()
    if isinstance(meta.get("config"), dict):
        cfg = from_dict(LocomotionTrainConfig, meta["config"]).env
    if "action_scale" in meta:
        cfg = dataclasses.replace(cfg, action_scale=float(meta["action_scale"]))
    if "ctrl_dt" in meta and not np.isclose(meta["ctrl_dt"], cfg.ctrl_dt):
        raise P.PolicyFileError(
            f"policy meta ctrl_dt {meta['ctrl_dt']} does not match its env config's "
            f"{cfg.ctrl_dt} (physics.timestep x physics.substeps)"
        )
    return cfg


def eval_config(base: LocomotionConfig, condition: str, num_houses: int) -> LocomotionConfig:
    """``base`` for evaluation: no observation noise, no pushes; DR only for ``randomized``;
    every env in a house for ``furnished``, on the flat floor otherwise."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition={condition!r}: must be one of {list(CONDITIONS)}")
    r = dataclasses.replace(base.randomization, enable=condition == "randomized", push_enable=False)
    return dataclasses.replace(
        base,
        randomization=r,
        noise=dataclasses.replace(base.noise, level=0.0),
        num_houses=num_houses,
        flat_prob=0.0 if condition == "furnished" else 1.0,
    )


def random_policy(
    key: jax.Array,
    hidden: tuple[int, ...] = PPOConfig().policy_hidden_layer_sizes,
    activation: str = "swish",
    out_scale: float = 0.01,
) -> P.PolicyParams:
    """An untrained policy of the given sizes (LeCun-normal layers; the output layer scaled by
    ``out_scale``, so small ``out_scale`` gives actions near 0: the robot stands)."""
    sizes = (E.OBS_SIZE, *hidden, 2 * P.ACTION_SIZE)
    keys = jax.random.split(key, len(sizes) - 1)
    kernels, biases = [], []
    for i, (k, a, b) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        w = jax.random.normal(k, (a, b), jnp.float32) / np.sqrt(a)
        if i == len(sizes) - 2:
            w = w * out_scale
        kernels.append(w)
        biases.append(jnp.zeros(b, jnp.float32))
    return P.PolicyParams(
        jnp.zeros(E.OBS_SIZE, jnp.float32),
        jnp.ones(E.OBS_SIZE, jnp.float32),
        tuple(kernels),
        tuple(biases),
        activation,
    )


def policy_flops(params: P.PolicyParams) -> dict[str, int]:
    """Counted work of one policy forward (one env, one control step).

    flops: normalisation (sub + div per input) + each dense layer (2 in out + out for the bias);
    transcendentals: the hidden activations (swish / tanh / elu: one exp or tanh each) and the
    output tanh on the 12 locs. A sagittal-symmetric policy runs the MLP twice (the observation
    and its reflection) and averages the two logit vectors (one add + one scale per logit).
    """
    n = int(params.obs_mean.shape[0])
    dense = sum(2 * int(w.shape[0]) * int(w.shape[1]) + int(w.shape[1]) for w in params.kernels)
    hidden = sum(int(w.shape[1]) for w in params.kernels[:-1])
    if params.symmetry == "sagittal":
        logits = int(params.kernels[-1].shape[1])
        return {"flops": 2 * (2 * n + dense) + 2 * logits,
                "transcendentals": 2 * hidden + P.ACTION_SIZE}
    return {"flops": 2 * n + dense, "transcendentals": hidden + P.ACTION_SIZE}


def xla_policy_flops(params: P.PolicyParams, batch: int = 1) -> float | None:
    """XLA's own cost analysis of the jitted batched policy, per env (None if unavailable)."""
    try:
        f = jax.jit(jax.vmap(P.policy, in_axes=(None, 0)))
        c = f.lower(params, jnp.zeros((batch, E.OBS_SIZE), jnp.float32)).compile()
        ca = c.cost_analysis()
        if isinstance(ca, list | tuple):
            ca = ca[0]
        return float(ca["flops"]) / batch
    except Exception:  # noqa: BLE001  (backend-dependent; the counted number stands alone)
        return None


# ----------------------------------------------------------------------------- rollout
def obstacle_ahead(
    xy: jax.Array, yaw: jax.Array, boxes: physics.CollisionBoxes, reach: jax.Array
) -> jax.Array:
    """[] bool: a masked-in house box holds a probe point ``reach`` m ahead of ``xy`` [2] along
    ``yaw`` [] (or half-way there), at lateral offsets 0 and +-``STEER_HALF_WIDTH`` m and
    height ``STEER_PROBE_Z`` (boxes are axis aligned: center / half [NP, 3], mask [NP])."""
    fwd = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])  # [2]
    left = jnp.stack([-fwd[1], fwd[0]])  # [2]
    along = jnp.stack([0.5 * reach, reach])  # [2]
    side = jnp.asarray([-STEER_HALF_WIDTH, 0.0, STEER_HALF_WIDTH], jnp.float32)  # [3]
    pts = xy + along[:, None, None] * fwd + side[None, :, None] * left  # [2, 3, 2]
    pts = jnp.concatenate([pts.reshape(-1, 2), jnp.full((6, 1), STEER_PROBE_Z)], -1)  # [6, 3]
    inside = jnp.all(jnp.abs(pts[:, None] - boxes.center) <= boxes.half, -1)  # [6, NP]
    return jnp.any(inside & boxes.mask)


def trunk_yaw(qpos: jax.Array) -> jax.Array:
    """[...] yaw of the free joint's quaternion (wxyz at qpos[..., 3:7])."""
    w, x, y, z = qpos[..., 3], qpos[..., 4], qpos[..., 5], qpos[..., 6]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class Stats(NamedTuple):
    """Sums over alive envs and post-warm-up steps, per fixed command k (command_table row)."""

    n: jax.Array  # [4] env-steps counted
    vx: jax.Array  # [4] sum of body vx, m/s
    vy_abs: jax.Array  # [4] sum of |body vy|, m/s
    wz: jax.Array  # [4] sum of body yaw rate, rad/s
    speed: jax.Array  # [4] sum of |body v_xy|, m/s
    wz_abs: jax.Array  # [4] sum of |yaw rate|, rad/s
    step_err: jax.Array  # [4] sum of |tracked - cmd| / |cmd| (0 for stand)
    blocked: jax.Array  # [4] env-steps left out because the robot touched house geometry
    # [4] env-steps left out within the recovery window after a touch (not touching any more)
    recovering: jax.Array | None = None
    # the same sums under the contact-only rule (recovering steps counted): the metric before
    # session 26, kept to compare in the same run
    n_contact_only: jax.Array | None = None  # [4]
    vx_contact_only: jax.Array | None = None  # [4]
    wz_contact_only: jax.Array | None = None  # [4]


class Carry(NamedTuple):
    """The scan carry of a batched rollout."""

    data: Any  # mjx.Data with leaves [B, ...]
    last_act: jax.Array  # [B, 12] previous action in [-1, 1]
    cmd_idx: jax.Array  # [B] int32 row of the command table in force
    fell: jax.Array  # [B] bool: height / tilt fall at any time so far
    fell_env: jax.Array  # [B] bool: the env's termination rule (also body-floor contact)
    t: jax.Array  # [] int32 control steps done
    key: jax.Array  # PRNG key of the switching schedule
    stats: Stats
    since_contact: jax.Array  # [B] int32 control steps since the robot last touched the house


class EnvBatch(NamedTuple):
    """Per-env constants of a rollout."""

    dom: E.DomainParams  # leaves [B, ...]
    boxes: physics.CollisionBoxes  # [B, NP, ...]
    switching: jax.Array  # [B] bool: the command changes every switch_s
    steered: jax.Array  # [B] bool: forward with the wall reflex (``obstacle_ahead``)


def _zero_stats() -> Stats:
    z = jnp.zeros(N_CMD, jnp.float32)
    return Stats(*([z] * len(Stats._fields)))


NEVER_TOUCHED = 1 << 30  # since_contact of a robot that has not touched the house


def contact_window(blocked: jax.Array, since_prev: jax.Array, recover: int) -> tuple[jax.Array, jax.Array]:
    """One control step of the contact bookkeeping, per env [B]: ``since`` (steps since the
    robot last touched the house: 0 while touching, ``NEVER_TOUCHED`` if it never has) and
    ``recovering`` (not touching, but within ``recover`` steps of the last touch)."""
    since = jnp.where(blocked, 0, jnp.minimum(since_prev, NEVER_TOUCHED - 1) + 1)  # [B]
    return since, ~blocked & (since <= recover)


def make_reset(env: E.JoystickEnv):
    """jitted (key, modes [B] int32 in 0..4) -> (Carry, EnvBatch) via ``env.reset``."""

    @sim_jit
    def reset(key: jax.Array, modes: jax.Array) -> tuple[Carry, EnvBatch]:
        b = modes.shape[0]
        k_env, k_run = jax.random.split(key)
        s = jax.vmap(env.reset)(jax.random.split(k_env, b))
        carry = Carry(
            data=s.pipeline_state,
            last_act=jnp.zeros((b, P.ACTION_SIZE), jnp.float32),
            cmd_idx=jnp.where((modes == SWITCHING) | (modes == STEERED), 0, modes).astype(
                jnp.int32
            ),
            fell=jnp.zeros(b, bool),
            fell_env=jnp.zeros(b, bool),
            t=jnp.int32(0),
            key=k_run,
            stats=_zero_stats(),
            since_contact=jnp.full(b, NEVER_TOUCHED, jnp.int32),
        )
        return carry, EnvBatch(
            s.info["domain"], s.info["boxes"], modes == SWITCHING, modes == STEERED
        )

    return reset


def make_rollout(env: E.JoystickEnv, warmup_steps: int = 0, recover_steps: int | None = None):
    """jitted rollout(params, carry, batch, n_steps, use_policy) -> carry.

    Velocity statistics leave out the steps on which a robot touches house geometry and the
    ``recover_steps`` (default ``warmup_steps``) after each touch: a robot that walked into a
    wall is stopped there, rebounding, as it was at the start (session 26, CPU, 64 envs,
    furnished forward: the 5 steps after a touch ran at 0.06 m/s on average and held most of
    the 14% tracking error of the contact-only rule; steps > 25 after any touch, 4.9%).

    One control step per env: obs = ``policy_observation`` (noise free), action = policy(obs)
    (or the held home ctrl when ``use_policy`` is False: bare physics), joint targets clipped
    to the ctrl range, then ``physics.control_step`` on the env's randomised model and house,
    exactly as ``JoystickEnv.step`` (less pushes, rewards and command timers).
    """
    cfg = env.cfg
    world = env.world
    table = jnp.asarray(command_table(cfg))  # [4, 3]
    mag = jnp.asarray(
        [cfg.command.nav_forward, cfg.command.nav_yaw_rate, cfg.command.nav_yaw_rate, 1.0],
        jnp.float32,
    )  # [4] |cmd| of the tracked component (stand: unused)
    switch_steps = max(1, int(round(cfg.command.switch_s / cfg.ctrl_dt)))
    home = jnp.asarray(robot.HOME_CTRL, jnp.float32)
    lo = jnp.asarray(world.mj_model.actuator_ctrlrange[:, 0], jnp.float32)
    hi = jnp.asarray(world.mj_model.actuator_ctrlrange[:, 1], jnp.float32)
    cos_tilt = float(np.cos(np.deg2rad(cfg.max_tilt_deg)))
    scale = float(cfg.action_scale)
    proxy_ids = jnp.asarray(world.proxy_ids, jnp.int32)  # [K]
    recover = int(warmup_steps if recover_steps is None else recover_steps)

    def touches_house(data) -> jax.Array:
        """[] bool: some robot geom penetrates a house proxy (wall / furniture)."""
        geom = data.contact.geom  # [C, 2]
        proxy = jnp.any(geom[:, :, None] == proxy_ids, axis=(1, 2))  # [C]
        return jnp.any(proxy & (data.contact.dist < 0.0))

    def one_env(params, data, last_act, cmd, dom, boxes, use_policy):
        if use_policy:
            act = P.policy(params, E.policy_observation(data, last_act, cmd))  # [12]
        else:
            act = last_act  # zeros: the home ctrl held
        ctrl = jnp.clip(home + scale * act, lo, hi)
        w = world._replace(model=env.model_for(dom))
        data = physics.control_step(w, data, ctrl, boxes)
        return data, act

    def steer(c: Carry, batch: EnvBatch, idx: jax.Array) -> jax.Array:
        """[B] int32: steered envs turn left while ``obstacle_ahead``, else go forward."""
        reach = STEER_REACH + jnp.where(c.cmd_idx == 1, STEER_HYSTERESIS, 0.0)  # [B]
        ahead = jax.vmap(obstacle_ahead)(
            c.data.qpos[:, :2], trunk_yaw(c.data.qpos), batch.boxes, reach
        )  # [B]
        return jnp.where(batch.steered, jnp.where(ahead, 1, 0), idx).astype(jnp.int32)

    @functools.partial(sim_jit, static_argnames=("n_steps", "use_policy"))
    def rollout(params, carry: Carry, batch: EnvBatch, n_steps: int, use_policy: bool = True):
        def body(c: Carry, _: None) -> tuple[Carry, None]:
            key, k_sw = jax.random.split(c.key)
            new_idx = jax.random.randint(k_sw, c.cmd_idx.shape, 0, 3)
            switch_now = batch.switching & (c.t % switch_steps == 0)
            idx = jnp.where(switch_now, new_idx, c.cmd_idx)  # [B]
            idx = jax.lax.cond(  # the probe runs only in a steered rollout (not in throughput)
                jnp.any(batch.steered), lambda: steer(c, batch, idx), lambda: idx
            )
            cmd = table[idx]  # [B, 3]
            data, act = jax.vmap(
                lambda d, a, cc, dm, bx: one_env(params, d, a, cc, dm, bx, use_policy)
            )(c.data, c.last_act, cmd, batch.dom, batch.boxes)
            gyro, gravity, linvel = jax.vmap(E._body_frame)(data)  # [B, 3] each
            finite = jnp.all(jnp.isfinite(data.qpos), -1) & jnp.all(jnp.isfinite(data.qvel), -1)
            fell_now = (data.qpos[:, 2] < cfg.min_height) | (-gravity[:, 2] < cos_tilt) | ~finite
            fell = c.fell | fell_now
            fell_env = c.fell_env | jax.vmap(env._fell)(data)
            blocked = jax.vmap(touches_house)(data)  # [B] pressed against a wall / furniture
            since, off_wall = contact_window(blocked, c.since_contact, recover)  # [B], [B]
            counted = ~fell & (c.t >= warmup_steps)  # [B]
            free = counted & ~blocked  # the contact-only rule
            recovering = counted & off_wall  # [B] just off a wall
            ok = free & ~recovering  # velocity statistics only in free space
            vx, vy, wz = linvel[:, 0], linvel[:, 1], gyro[:, 2]
            tracked = jnp.where(idx == 0, vx, wz)
            target = jnp.where(idx == 0, cmd[:, 0], cmd[:, 2])
            err = jnp.where(idx < 3, jnp.abs(tracked - target) / mag[idx], 0.0)
            vals = jnp.stack(
                [jnp.ones_like(vx), vx, jnp.abs(vy), wz, jnp.hypot(vx, vy), jnp.abs(wz), err], -1
            )  # [B, 7]
            vals = jnp.where(ok[:, None], vals, 0.0)  # (a fallen env may hold NaNs)
            onehot = jax.nn.one_hot(idx, N_CMD, dtype=jnp.float32)  # [B, 4]
            sums = jnp.einsum("bk,bv->vk", onehot, vals)  # [7, 4]
            extra = jnp.stack([counted & blocked, recovering, free,
                               jnp.where(free, vx, 0.0), jnp.where(free, wz, 0.0)], -1)  # [B, 5]
            extra = jnp.einsum("bk,bv->vk", onehot, extra.astype(jnp.float32))  # [5, 4]
            sums = jnp.concatenate([sums, extra], 0)  # [12, 4]
            stats = Stats(*(s + d for s, d in zip(c.stats, sums)))
            return Carry(data, act, idx, fell, fell_env, c.t + 1, key, stats, since), None

        carry, _ = jax.lax.scan(body, carry, None, length=n_steps)
        return carry

    return rollout


def divisor_chunk(steps: int, chunk: int) -> int:
    """The largest chunk <= ``chunk`` dividing ``steps`` (one compile for the whole rollout)."""
    chunk = max(1, min(chunk, steps))
    while steps % chunk:
        chunk -= 1
    return chunk


def command_tracking_errs(vx: np.ndarray, wz: np.ndarray, n: np.ndarray,
                          table: np.ndarray) -> dict[int, float]:
    """Per moving command k (0 forward, 1-2 turns) with counted steps: |mean tracked - cmd| /
    |cmd| from the sums ``vx`` / ``wz`` [4] over ``n`` [4] steps (forward: body vx; turns: yaw rate)."""
    return {k: abs((vx[k] if k == 0 else wz[k]) / n[k] - table[k, 0 if k == 0 else 2])
            / abs(table[k, 0 if k == 0 else 2]) for k in range(3) if n[k] > 0}


def weighted_tracking_err(errs: dict[int, float], n: np.ndarray) -> float:
    """The commands' errors weighted by their counted steps (NaN without any)."""
    if not errs:
        return float("nan")
    return float(sum(n[k] * e for k, e in errs.items()) / sum(n[k] for k in errs))


def summarize(
    stats: Stats, fell: np.ndarray, fell_env: np.ndarray, mode: str, table: np.ndarray
) -> dict[str, Any]:
    """Row metrics from the accumulated sums (see the module docstring)."""
    s = jax.tree.map(lambda x: np.asarray(x, np.float64), stats)
    table = np.asarray(table, np.float64)
    n = s.n
    tot = max(n.sum(), 1.0)
    rec = 0.0 if s.recovering is None else float(s.recovering.sum())  # recovery-window steps
    mean = lambda x, k: float(x[k] / n[k]) if n[k] > 0 else float("nan")  # noqa: E731
    row: dict[str, Any] = {
        "counted_env_steps": int(n.sum()),
        "drift_m_s": float(s.vy_abs.sum() / tot),
        "falls": float(np.mean(fell)),
        "falls_env": float(np.mean(fell_env)),
        # share of post-warm-up alive env-steps left out of the velocity statistics because the
        # robot touched house geometry (0 on the flat floor; recovering_frac: just after a touch)
        "blocked_frac": float(s.blocked.sum() / max(n.sum() + s.blocked.sum() + rec, 1.0)),
    }
    if s.recovering is not None:  # left out within the recovery window after a touch
        row["recovering_frac"] = float(rec / max(n.sum() + s.blocked.sum() + rec, 1.0))
    per = {}
    errs = command_tracking_errs(s.vx, s.wz, n, table)
    for k, name in enumerate(MODES[:N_CMD]):
        if n[k] == 0:
            continue
        d: dict[str, Any] = {
            "steps": int(n[k]),
            "mean_vx_m_s": mean(s.vx, k),
            "mean_yaw_rate_rad_s": mean(s.wz, k),
            "drift_m_s": mean(s.vy_abs, k),
        }
        if k < 3:
            d["tracking_err"] = errs[k]
            d["step_err"] = mean(s.step_err, k)
        else:
            d["speed_m_s"] = mean(s.speed, k)
            d["abs_yaw_rate_rad_s"] = mean(s.wz_abs, k)
        per[name] = d
    row["per_command"] = per
    moving = [k for k in range(3) if n[k] > 0]
    if mode == "stand":
        row["stand_speed_m_s"] = per["stand"]["speed_m_s"] if "stand" in per else float("nan")
        row["stand_yaw_rad_s"] = (
            per["stand"]["abs_yaw_rate_rad_s"] if "stand" in per else float("nan")
        )
    elif moving:
        row["tracking_err"] = weighted_tracking_err(errs, n)
        row["step_err"] = float(s.step_err[moving].sum() / n[moving].sum())
        if mode == "forward_steered":
            row["forward_tracking_err"] = (
                per["forward"]["tracking_err"] if 0 in moving else float("nan")
            )
            row["turning_frac"] = float(n[1] / n[moving].sum())
        elif mode != "switching":
            row["mean_vx_m_s"] = per[mode]["mean_vx_m_s"]
            row["mean_yaw_rate_rad_s"] = per[mode]["mean_yaw_rate_rad_s"]
    else:
        row["tracking_err"] = float("nan")  # every env fell before the warm-up ended
    if s.n_contact_only is not None and mode != "stand":
        row["tracking_err_contact_only"] = weighted_tracking_err(
            command_tracking_errs(s.vx_contact_only, s.wz_contact_only, s.n_contact_only, table),
            s.n_contact_only)
    checks = {
        "drift": row["drift_m_s"] <= TARGETS["drift_m_s"],
        "falls": row["falls"] <= TARGETS["falls"],
    }
    if mode == "stand":
        checks["tracking"] = bool(
            row["stand_speed_m_s"] <= TARGETS["stand_speed_m_s"]
            and row["stand_yaw_rad_s"] <= TARGETS["stand_yaw_rad_s"]
        )
    else:
        checks["tracking"] = bool(row["tracking_err"] <= TARGETS["tracking_err"])
    row.update({f"pass_{k}": bool(v) for k, v in checks.items()})
    row["pass"] = all(checks.values())
    return row


# ----------------------------------------------------------------------------- setup
def load(args: argparse.Namespace) -> tuple[P.PolicyParams, dict[str, Any], str]:
    if args.random_policy:
        params = random_policy(jax.random.PRNGKey(args.seed))
        return params, {"random": True}, "random (untrained, for throughput only)"
    params, meta = P.load_policy(args.policy, obs_size=E.OBS_SIZE)
    return params, meta, args.policy


def empty_houses(cfg: LocomotionConfig) -> E.Houses:
    """One all-masked house with ``n_proxies`` slots and a start at the origin.

    ``JoystickEnv(cfg, None)`` gives every env a single masked box, and ``control_step`` then
    fails (``top_k`` of n_proxies > 1 boxes); this stands in for "no houses" on the flat floor.
    """
    k = max(1, cfg.physics.n_proxies)
    z = np.zeros((1, k, 3), np.float32)
    return E.Houses(physics.CollisionBoxes(z, z, np.zeros((1, k), bool)), np.zeros((1, 1, 3)))


def flat_env(cfg: LocomotionConfig) -> E.JoystickEnv:
    """A flat-floor-only evaluation env (see ``empty_houses``)."""
    return E.JoystickEnv(dataclasses.replace(cfg, num_houses=1, flat_prob=1.0), empty_houses(cfg))


def build_envs(base: LocomotionConfig, conditions, num_houses: int) -> dict[str, E.JoystickEnv]:
    """One env per condition, all with the same houses (so every rollout has one shape)."""
    houses = None
    if num_houses > 0:
        t0 = time.perf_counter()
        houses = E.make_houses(dataclasses.replace(base, num_houses=num_houses))
        print(f"generated {num_houses} houses in {time.perf_counter() - t0:.1f} s", flush=True)
    envs = {}
    for c in conditions:
        if c == "furnished" and houses is None:
            print("no houses (--houses 0): skipping the furnished condition", flush=True)
            continue
        cfg = eval_config(base, c, num_houses)
        envs[c] = E.JoystickEnv(cfg, houses) if houses is not None else flat_env(cfg)
    return envs


# ----------------------------------------------------------------------------- parts
def quality_part(args, params, envs, payload, table) -> list[dict]:
    steps = int(round(args.seconds / envs[next(iter(envs))].cfg.ctrl_dt))
    dt = envs[next(iter(envs))].cfg.ctrl_dt
    warm = int(round(args.warmup / dt))
    if warm >= steps:
        raise SystemExit(f"--warmup {args.warmup} s must be shorter than --seconds {args.seconds}")
    chunk = divisor_chunk(steps, args.chunk)
    recover = int(round(args.contact_recovery / dt))
    rollout = make_rollout(next(iter(envs.values())), warmup_steps=warm, recover_steps=recover)
    rows: list[dict] = []
    payload["quality"] = rows
    compiled = None
    for ci, (cond, env) in enumerate(envs.items()):
        reset = make_reset(env)
        for mi, mode in enumerate(args.commands):
            m = MODES.index(mode)
            key = jax.random.PRNGKey(args.seed * 1000 + ci * 10 + mi)
            carry, batch = reset(key, jnp.full(args.envs, m, jnp.int32))
            jax.block_until_ready(carry)
            if compiled is None:
                t0 = time.perf_counter()
                compiled = rollout.lower(params, carry, batch, n_steps=chunk).compile()
                payload["quality_compile_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(steps // chunk):
                carry = compiled(params, carry, batch)
            jax.block_until_ready(carry.stats)
            wall = time.perf_counter() - t0
            row = {"condition": cond, "command": mode, "envs": args.envs, "seconds": args.seconds}
            row.update(
                summarize(
                    carry.stats, np.asarray(carry.fell), np.asarray(carry.fell_env), mode, table
                )
            )
            row["wall_s"] = wall
            row["env_steps_per_s"] = args.envs * steps / wall
            rows.append(row)
            print({k: v for k, v in row.items() if k != "per_command"}, flush=True)
            write_result("locomotion_quality", payload, args.out)
    return rows


def throughput_part(args, params, envs, payload) -> list[dict]:
    info = device_info()
    peak = peak_fp32(info)
    counted = policy_flops(params)
    payload["policy_flops_per_step"] = counted
    payload["policy_xla_flops_per_step"] = xla_policy_flops(params)
    rows: list[dict] = []
    payload["throughput"] = rows
    floors = [c for c in ("flat", "furnished") if c in envs]
    rollout = make_rollout(envs[floors[0]])
    n = args.n_ctrl
    substeps = envs[floors[0]].cfg.physics.substeps
    pol = jax.jit(jax.vmap(P.policy, in_axes=(None, 0)))

    @functools.partial(jax.jit, static_argnames=("n_steps",))
    def policy_only(p, obs, n_steps):
        def body(o, _):
            a = pol(p, o)
            return o.at[:, 30:42].set(a), None  # the action feeds the last_action slot

        o, _ = jax.lax.scan(body, obs, None, length=n_steps)
        return o

    for b in args.batches:
        for floor in floors:
            reset = make_reset(envs[floor])
            carry, batch = reset(jax.random.PRNGKey(args.seed + b), jnp.zeros(b, jnp.int32))
            jax.block_until_ready(carry)
            rates = {}
            for use_policy in (True, False):
                t = time_fn(
                    lambda up=use_policy: (
                        rollout(params, carry, batch, n_steps=n, use_policy=up).data.qpos
                    ),
                    reps=args.reps,
                )
                rate = b * n / t["median_s"]
                rates[use_policy] = rate
                row = {
                    "floor": floor,
                    "batch": b,
                    "loop": "policy" if use_policy else "bare physics",
                    "env_steps_per_s": rate,
                    "physics_steps_per_s": rate * substeps,
                    "median_s": t["median_s"],
                    "compile_s": t["first_call_s"] - t["median_s"],
                    "n_ctrl": n,
                }
                if use_policy:
                    achieved = counted["flops"] * rate
                    row["policy_gflop_per_s"] = achieved / 1e9
                    row["policy_frac_fp32_peak"] = achieved / peak if peak else None
                rows.append(row)
                print(row, flush=True)
                write_result("locomotion_throughput", payload, args.out)
            rows[-2]["policy_slowdown"] = rates[False] / rates[True]
            rows[-1]["policy_slowdown"] = rates[False] / rates[True]
        obs = jax.random.normal(jax.random.PRNGKey(b), (b, E.OBS_SIZE), jnp.float32)
        t = time_fn(lambda: policy_only(params, obs, n_steps=n), reps=args.reps)
        rate = b * n / t["median_s"]
        achieved = counted["flops"] * rate
        rows.append(
            {
                "floor": "-",
                "batch": b,
                "loop": "policy MLP only",
                "env_steps_per_s": rate,
                "median_s": t["median_s"],
                "compile_s": t["first_call_s"] - t["median_s"],
                "n_ctrl": n,
                "policy_gflop_per_s": achieved / 1e9,
                "policy_frac_fp32_peak": achieved / peak if peak else None,
            }
        )
        print(rows[-1], flush=True)
        write_result("locomotion_throughput", payload, args.out)
    return rows


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ints = lambda s: [int(v) for v in s.split(",") if v]  # noqa: E731
    p = argparse.ArgumentParser(prog="python -m experiments.benchmark locomotion")
    p.add_argument("--part", choices=("quality", "throughput", "all"), default="all")
    p.add_argument("--policy", default=DEFAULT_POLICY, help="policy .npz (policy.save_policy)")
    p.add_argument(
        "--random-policy",
        action="store_true",
        help="an untrained policy of the paper's sizes instead of --policy (throughput only; "
        "quality numbers are then meaningless)",
    )
    p.add_argument("--out", default="bench/results")
    p.add_argument("--envs", type=int, default=1024, help="quality: envs per row")
    p.add_argument("--seconds", type=float, default=20.0, help="quality: seconds per row")
    p.add_argument(
        "--warmup",
        type=float,
        default=1.0,
        help="quality: seconds from standstill not counted in velocity statistics",
    )
    p.add_argument(
        "--contact-recovery",
        type=float,
        default=None,
        help="quality: seconds after a touch of house geometry not counted in velocity "
        "statistics (default: --warmup; 0: the contact-only rule)",
    )
    p.add_argument("--chunk", type=int, default=250, help="control steps per jitted scan")
    p.add_argument("--commands", default=",".join(MODES), help=f"quality: subset of {MODES}")
    p.add_argument(
        "--conditions", default=",".join(CONDITIONS), help=f"quality: subset of {CONDITIONS}"
    )
    p.add_argument(
        "--houses",
        type=int,
        default=None,
        help="furnished houses (default: the policy's env config num_houses)",
    )
    p.add_argument(
        "--batches",
        type=ints,
        default=[1024, 4096, 8192, 16384],
        help="throughput: env batch sizes",
    )
    p.add_argument("--n-ctrl", type=int, default=50, help="throughput: control steps per timing")
    p.add_argument("--reps", type=int, default=3, help="throughput: timed repetitions")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    args.commands = [c for c in args.commands.split(",") if c]
    args.conditions = [c for c in args.conditions.split(",") if c]
    for name, vals, ok in (
        ("--commands", args.commands, MODES),
        ("--conditions", args.conditions, CONDITIONS),
    ):
        bad = [v for v in vals if v not in ok]
        if bad or not vals:
            p.error(f"{name} {bad or vals}: each must be one of {list(ok)}")
    for name in ("envs", "chunk", "n_ctrl", "reps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    if args.seconds <= 0 or args.warmup < 0:
        p.error(f"--seconds {args.seconds} must be > 0 and --warmup {args.warmup} >= 0")
    if args.contact_recovery is None:
        args.contact_recovery = args.warmup
    if args.contact_recovery < 0:
        p.error(f"--contact-recovery {args.contact_recovery} must be >= 0 seconds")
    if not args.batches or min(args.batches) < 1:
        p.error(f"--batches {args.batches}: must be positive ints")
    if args.houses is not None and args.houses < 0:
        p.error(f"--houses {args.houses}: must be >= 0")
    return args


def main(argv: list[str] | None = None) -> None:
    # float32 physics and policy (TF32 is known to break MJX-trained policies; DESIGN.md)
    jax.config.update(
        "jax_default_matmul_precision", os.environ.get("JAX_DEFAULT_MATMUL_PRECISION", "highest")
    )
    args = parse_args(argv)
    params, meta, source = load(args)
    base = env_config_from_meta(meta)
    houses = base.num_houses if args.houses is None else args.houses
    table = command_table(base)
    conditions = list(args.conditions) if args.part != "throughput" else []
    if args.part in ("throughput", "all"):
        conditions += [c for c in ("flat", "furnished") if c not in conditions]
    envs = build_envs(base, conditions, houses)
    policy_info = {
        "source": source,
        "layer_sizes": [int(w.shape[1]) for w in params.kernels],
        "activation": params.activation,
        "symmetry": params.symmetry,
        "env_steps": meta.get("env_steps"),
    }
    common = {
        "config": {
            "args": vars(args),
            "env": to_dict(base),
            "eval_envs": {c: to_dict(e.cfg) for c, e in envs.items()},
            "commands": dict(zip(MODES[:N_CMD], table.tolist())),
            "policy": policy_info,
        },
        "targets": TARGETS,
    }
    if args.part in ("quality", "all"):
        qenvs = {c: envs[c] for c in args.conditions if c in envs}
        payload = dict(common)
        rows = quality_part(args, params, qenvs, payload, table)
        print_table(
            rows,
            [
                "condition",
                "command",
                "tracking_err",
                "tracking_err_contact_only",
                "forward_tracking_err",
                "step_err",
                "drift_m_s",
                "stand_speed_m_s",
                "stand_yaw_rad_s",
                "falls",
                "falls_env",
                "blocked_frac",
                "recovering_frac",
                "pass",
                "env_steps_per_s",
            ],
            f"locomotion quality ({args.envs} envs x {args.seconds} s, policy {source})",
        )
        payload["all_pass"] = all(r["pass"] for r in rows)
        write_result("locomotion_quality", payload, args.out)
    if args.part in ("throughput", "all"):
        payload = dict(common)
        rows = throughput_part(args, params, envs, payload)
        print_table(
            rows,
            [
                "floor",
                "batch",
                "loop",
                "env_steps_per_s",
                "physics_steps_per_s",
                "policy_slowdown",
                "policy_gflop_per_s",
                "policy_frac_fp32_peak",
                "compile_s",
            ],
            f"locomotion throughput ({args.n_ctrl} control steps per timing)",
        )
        write_result("locomotion_throughput", payload, args.out)
