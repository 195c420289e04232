"""Configs of the locomotion stage: the joystick env (``LocomotionConfig``) and brax PPO
(``PPOConfig``), bundled as ``LocomotionTrainConfig`` with presets ``paper`` and ``smoke``.

Frozen dataclasses checked in ``__post_init__``; a bad value raises :class:`ConfigError`
naming the dotted field and the accepted range. Overrides use the shared CLI syntax
(``--ppo.num_timesteps 1000`` or ``env.reward.orientation=-2``), see ``vln_jax.config``.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

from vln_jax.config import (  # noqa: F401  (re-exported helpers)
    ConfigError,
    PhysicsConfig,
    SceneConfig,
    _check_float,
    _check_int,
    apply_overrides,
    pick_preset,
    save_json,
    to_dict,
)

REWARD_TERMS: tuple[str, ...] = (
    "tracking_lin_vel",
    "tracking_ang_vel",
    "lin_vel_z",
    "ang_vel_xy",
    "orientation",
    "torques",
    "action_rate",
    "feet_air_time",
    "feet_slip",
    "stand_still",
    "termination",
    "pose",
)
ACTIVATIONS: tuple[str, ...] = ("swish", "relu", "tanh", "elu")


@dataclass(frozen=True)
class RewardConfig:
    """Scales of the named reward terms (per second; the env multiplies by the control dt)."""

    SECTION: typing.ClassVar[str] = "env.reward"
    tracking_lin_vel: float = 1.0  # exp(-|cmd_xy - v_xy|^2 / sigma), body frame
    # exp(-(cmd_yaw - w_z)^2 / sigma). Playground uses 0.5; with 0.5 a 30M-step policy turned
    # at 1.0 rad/s but stood still on the navigator's in-place (0, 0, 0.5) (0.08 rad/s)
    tracking_ang_vel: float = 1.0
    lin_vel_z: float = -0.5  # v_z^2 (body frame)
    ang_vel_xy: float = -0.05  # |w_xy|^2 (roll / pitch rates)
    orientation: float = -5.0  # |gravity_body_xy|^2
    torques: float = -2e-4  # sum tau^2 (Nm^2)
    action_rate: float = -0.01  # sum (a_t - a_{t-1})^2
    feet_air_time: float = 0.1  # sum (air_time - air_time_target) at touchdown, moving cmds
    feet_slip: float = -0.1  # sum over feet in contact of |v_foot_xy|^2
    stand_still: float = -1.0  # sum |q - home| when the command is ~zero
    termination: float = -1.0  # 1 on a fall (not on time-out)
    pose: float = 0.5  # exp(-sum w (q - home)^2), w = (1, 1, 0.1) per leg
    tracking_sigma: float = 0.25  # (m/s)^2, of tracking_lin_vel
    # (rad/s)^2, of tracking_ang_vel. With 0.25 (Playground's, shared with the linear term)
    # standing still on the navigator's (0, 0, 0.5) still earns exp(-1) = 0.37 of the turning
    # reward, and two runs learned to stand there; 0.1 leaves exp(-2.5) = 0.08
    tracking_ang_sigma: float = 0.1
    air_time_target: float = 0.1  # seconds
    clip_negative: bool = True  # total reward per step clipped at >= 0 (Playground's recipe)

    def __post_init__(self) -> None:
        for name in REWARD_TERMS:
            _check_float(self, name, -1000.0, 1000.0)
        _check_float(self, "tracking_sigma", 0.0, 10.0, lo_open=True)
        _check_float(self, "tracking_ang_sigma", 0.0, 10.0, lo_open=True)
        _check_float(self, "air_time_target", 0.0, 2.0)


@dataclass(frozen=True)
class CommandConfig:
    """Velocity-command sampling: covers navigation's commands with margin."""

    SECTION: typing.ClassVar[str] = "env.command"
    min_vx: float = -0.3  # m/s
    max_vx: float = 1.0  # m/s (navigation uses 0.6)
    max_vy: float = 0.3  # m/s, |vy|
    max_yaw_rate: float = 1.0  # rad/s, |yaw rate| (navigation uses 0.5)
    stand_prob: float = 0.15  # command (0, 0, 0)
    nav_prob: float = 0.4  # one of (0.6,0,0), (0,0,+0.5), (0,0,-0.5)
    resample_s: float = 5.0  # seconds a command (or a switching block) lasts
    switch_prob: float = 0.25  # probability that a block is a "switching" block
    switch_s: float = 0.4  # seconds per command in a switching block (the navigator's)
    nav_forward: float = 0.6  # m/s of "Move forward"
    nav_yaw_rate: float = 0.5  # rad/s of "Turn left" / "Turn right"
    # relative odds of (forward, left, right) when a navigation triple is drawn; a fine-tune can
    # weight the command the policy tracks worst
    nav_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        _check_float(self, "min_vx", -2.0, 0.0)
        _check_float(self, "max_vx", 0.0, 3.0)
        _check_float(self, "max_vy", 0.0, 2.0)
        _check_float(self, "max_yaw_rate", 0.0, 4.0)
        _check_float(self, "stand_prob", 0.0, 1.0)
        _check_float(self, "nav_prob", 0.0, 1.0)
        if self.stand_prob + self.nav_prob > 1.0:
            raise ConfigError(
                f"env.command.stand_prob + env.command.nav_prob = "
                f"{self.stand_prob + self.nav_prob}: must be <= 1"
            )
        _check_float(self, "resample_s", 0.02, 100.0)
        _check_float(self, "switch_prob", 0.0, 1.0)
        _check_float(self, "switch_s", 0.02, 100.0)
        _check_float(self, "nav_forward", 0.0, 3.0)
        _check_float(self, "nav_yaw_rate", 0.0, 4.0)
        w = self.nav_weights
        if len(w) != 3 or any(not (0.0 <= float(x) <= 100.0) for x in w) or sum(w) <= 0.0:
            raise ConfigError(
                f"env.command.nav_weights={w}: must be 3 numbers in [0, 100] (forward, left, right) "
                "with a positive sum"
            )


@dataclass(frozen=True)
class NoiseConfig:
    """Uniform observation noise, U(-1, 1) * level * scale, on the policy's observation."""

    SECTION: typing.ClassVar[str] = "env.noise"
    level: float = 1.0  # 0 disables noise
    gyro: float = 0.2  # rad/s
    gravity: float = 0.05
    joint_pos: float = 0.03  # rad
    joint_vel: float = 1.5  # rad/s

    def __post_init__(self) -> None:
        for name in ("level", "gyro", "gravity", "joint_pos", "joint_vel"):
            _check_float(self, name, 0.0, 100.0)


@dataclass(frozen=True)
class RandomizationConfig:
    """Per-env domain randomisation, sampled at reset and kept in the env state."""

    SECTION: typing.ClassVar[str] = "env.randomization"
    enable: bool = True
    friction_min: float = 0.4  # sliding friction of every geom (feet have priority)
    friction_max: float = 1.0
    trunk_mass_delta: float = 1.0  # kg, trunk mass + U(-d, d)
    link_mass_scale: float = 0.1  # every body mass * U(1 - s, 1 + s)
    kp_scale: float = 0.1  # motor strength: kp * U(1 - s, 1 + s), one factor per motor
    push_enable: bool = True
    push_max_vel: float = 0.5  # m/s, horizontal velocity kick magnitude U(0, max)
    push_interval_min_s: float = 5.0
    push_interval_max_s: float = 10.0
    init_joint_noise: float = 0.1  # rad, U(-n, n) on the home joints at reset

    def __post_init__(self) -> None:
        _check_float(self, "friction_min", 0.0, 5.0)
        _check_float(self, "friction_max", self.friction_min, 5.0)
        _check_float(self, "trunk_mass_delta", 0.0, 5.0)
        _check_float(self, "link_mass_scale", 0.0, 0.9)
        _check_float(self, "kp_scale", 0.0, 0.9)
        _check_float(self, "push_max_vel", 0.0, 5.0)
        _check_float(self, "push_interval_min_s", 0.02, 1000.0)
        _check_float(self, "push_interval_max_s", self.push_interval_min_s, 1000.0)
        _check_float(self, "init_joint_noise", 0.0, 1.0)


@dataclass(frozen=True)
class LocomotionConfig:
    """The Go2 joystick env (``vln_jax.locomotion.env.JoystickEnv``)."""

    SECTION: typing.ClassVar[str] = "env"
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)  # houses trained in
    reward: RewardConfig = field(default_factory=RewardConfig)
    command: CommandConfig = field(default_factory=CommandConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    action_scale: float = 0.5  # rad: joint target = HOME_CTRL + action_scale * action
    episode_length: int = 1000  # control steps (20 s at 50 Hz)
    num_houses: int = 16  # pre-generated furnished houses (0 = flat floor only)
    house_seed: int = 1000  # houses use seeds house_seed .. house_seed + num_houses - 1
    starts_per_house: int = 256  # pre-sampled reachable free-floor start poses per house
    # metres from a house start (the trunk centre) to every obstacle's footprint, at least: the
    # Go2's rear knees reach 0.41 m from the trunk centre and starts have a random yaw, so on a
    # plain free cell (geodesic.clearance, 0.3 m) 6% of starts put a knee or the head into a
    # wall or a bed, and the first contact step throws the robot over (the furnished falls of
    # the locomotion benchmark). Rounded up to whole grid cells beyond geodesic.clearance
    start_clearance: float = 0.5
    flat_prob: float = 0.3  # fraction of envs on an empty (all masked) flat floor
    flat_spawn_radius: float = 2.0  # metres: flat-floor spawns are uniform in this square
    min_height: float = 0.15  # metres: trunk below this is a fall
    max_tilt_deg: float = 60.0  # trunk tilt beyond this is a fall

    def __post_init__(self) -> None:
        _check_float(self, "action_scale", 0.0, 3.0, lo_open=True)
        _check_int(self, "episode_length", 1, 1_000_000)
        _check_int(self, "num_houses", 0, 4096)
        _check_int(self, "house_seed", 0)
        _check_int(self, "starts_per_house", 1, 1_000_000)
        _check_float(self, "start_clearance", 0.0, 2.0)
        _check_float(self, "flat_prob", 0.0, 1.0)
        _check_float(self, "flat_spawn_radius", 0.0, 100.0)
        _check_float(self, "min_height", 0.0, 0.5)
        _check_float(self, "max_tilt_deg", 1.0, 180.0)

    @property
    def ctrl_dt(self) -> float:
        return self.physics.timestep * self.physics.substeps


POLICY_SYMMETRIES = ("none", "sagittal")  # ppo.policy_symmetry (locomotion/symmetry.py)


@dataclass(frozen=True)
class PPOConfig:
    """brax PPO hyper-parameters (``brax.training.agents.ppo.train.train``)."""

    SECTION: typing.ClassVar[str] = "ppo"
    num_timesteps: int = 150_000_000
    num_evals: int = 10
    num_envs: int = 8192
    num_eval_envs: int = 128
    batch_size: int = 256
    unroll_length: int = 20
    num_minibatches: int = 32
    num_updates_per_batch: int = 4
    num_resets_per_eval: int = 0  # > 0 crashes brax 0.14.2 on jax 0.11 (raw key array of shape [envs, 2] passed to reset)
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-2
    discounting: float = 0.97
    gae_lambda: float = 0.95
    reward_scaling: float = 1.0
    clipping_epsilon: float = 0.3
    max_grad_norm: float = 1.0
    normalize_observations: bool = True
    deterministic_eval: bool = False
    policy_hidden_layer_sizes: tuple[int, ...] = (512, 256, 128)
    value_hidden_layer_sizes: tuple[int, ...] = (512, 256, 128)
    activation: str = "swish"
    privileged_critic: bool = True  # value net reads obs["privileged_state"]
    # "sagittal": the policy is left-right symmetric by construction (locomotion/symmetry.py);
    # the value net stays unconstrained
    policy_symmetry: str = "none"
    seed: int = 0

    def __post_init__(self) -> None:
        _check_int(self, "num_timesteps", 0)
        _check_int(self, "num_evals", 1, 100_000)
        _check_int(self, "num_envs", 1, 1 << 20)
        _check_int(self, "num_eval_envs", 1, 1 << 20)
        _check_int(self, "batch_size", 1, 1 << 20)
        _check_int(self, "unroll_length", 1, 10_000)
        _check_int(self, "num_minibatches", 1, 100_000)
        _check_int(self, "num_updates_per_batch", 1, 1000)
        _check_int(self, "num_resets_per_eval", 0, 1000)
        if (self.batch_size * self.num_minibatches) % self.num_envs != 0:
            raise ConfigError(
                f"ppo.batch_size * ppo.num_minibatches = {self.batch_size * self.num_minibatches}"
                f": must be a multiple of ppo.num_envs={self.num_envs}"
            )
        _check_float(self, "learning_rate", 0.0, 1.0, lo_open=True)
        _check_float(self, "entropy_cost", 0.0, 10.0)
        _check_float(self, "discounting", 0.0, 1.0)
        _check_float(self, "gae_lambda", 0.0, 1.0)
        _check_float(self, "reward_scaling", 0.0, 1e6, lo_open=True)
        _check_float(self, "clipping_epsilon", 0.0, 10.0, lo_open=True)
        _check_float(self, "max_grad_norm", 0.0, 1e6, lo_open=True)
        for name in ("policy_hidden_layer_sizes", "value_hidden_layer_sizes"):
            sizes = getattr(self, name)
            if not sizes or any(
                isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in sizes
            ):
                raise ConfigError(f"ppo.{name}={sizes!r}: must be a non-empty tuple of ints >= 1")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(
                f"ppo.activation={self.activation!r}: must be one of {list(ACTIVATIONS)}"
            )
        if self.policy_symmetry not in POLICY_SYMMETRIES:
            raise ConfigError(
                f"ppo.policy_symmetry={self.policy_symmetry!r}: must be one of "
                f"{list(POLICY_SYMMETRIES)}"
            )
        _check_int(self, "seed", 0)


@dataclass(frozen=True)
class LocomotionTrainConfig:
    """Everything ``vln_jax.locomotion.train.train`` needs."""

    SECTION: typing.ClassVar[str] = "locomotion"
    env: LocomotionConfig = field(default_factory=LocomotionConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)


PRESETS: dict[str, LocomotionTrainConfig] = {
    # One H100: Playground's Go1 joystick recipe, 150M steps.
    "paper": LocomotionTrainConfig(),
    # CPU smoke run for tests: a few hundred env steps, tiny nets, 1 small house.
    "smoke": LocomotionTrainConfig(
        env=LocomotionConfig(
            episode_length=20,
            num_houses=1,
            starts_per_house=8,
            flat_prob=0.5,
            scene=SceneConfig(min_rooms=3, max_rooms=4),
        ),
        ppo=PPOConfig(
            num_timesteps=320,
            num_evals=2,
            num_envs=8,
            num_eval_envs=4,
            batch_size=8,
            unroll_length=5,
            num_minibatches=4,
            num_updates_per_batch=1,
            num_resets_per_eval=0,
            policy_hidden_layer_sizes=(16, 16),
            value_hidden_layer_sizes=(16, 16),
        ),
    ),
}


def preset(name: str) -> LocomotionTrainConfig:
    return pick_preset(PRESETS, name)


def replace(cfg, **kw):  # noqa: ANN001, ANN201
    return dataclasses.replace(cfg, **kw)
