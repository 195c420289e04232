"""Left-right (sagittal-plane) reflection of the Go2's policy observation and action, and a policy
that is symmetric under it by construction.

The Go2 is mirror-symmetric about its x-z plane: reflecting the world in y -> -y maps a gait
turning left at +w to one turning right at -w. A policy pi is *equivariant* under the reflection
when pi(R_o o) = R_a pi(o) for every observation o. Then its yaw rate under +0.5 and -0.5 rad/s
is the same up to the physics' own asymmetries; an unconstrained MLP trained with PPO has no
such guarantee, and the runs of session 27 turned one way 9 points better than the other,
which side depending on the run and stage (README, Locomotion).

The reflection of each observation block (``env.OBS_LAYOUT``; pure data here, so the run-time
policy does not import the env, MJX or brax):
  gyro     angular velocity, a pseudo-vector: (wx, wy, wz) -> (-wx, wy, -wz)
  gravity  a vector in the body frame:        (gx, gy, gz) -> (gx, -gy, gz)
  joint_pos, joint_vel, last_action           legs FL <-> FR, RL <-> RR; the hip (abduction)
                                              angle changes sign, thigh and calf keep it
                                              (HOME_JOINTS has hip 0 and HOME_CTRL hip +-0.071,
                                              so q - HOME and the action reflect the same way)
  command  (vx, vy, yaw rate) -> (vx, -vy, -yaw rate)
Each reflection is a signed permutation ``x -> x[perm] * sign`` and its own inverse.

``symmetrize(f, obs, ...)`` turns any network f: obs -> tanh-normal logits (loc [12], pre-softplus
scale [12]) into ``(f(o) + R(f(R_o o))) / 2``, with R reflecting the loc like an action and
permuting the scale without signs (a scale is positive). Training (train.py, brax) and inference
(policy.py, pure JAX) use the same function, so they stay equal.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.locomotion.config import POLICY_SYMMETRIES

SYMMETRIES = POLICY_SYMMETRIES  # "none" or "sagittal"

# per leg (hip, thigh, calf): legs in robot.LEGS order (FL, FR, RL, RR) swap FL <-> FR, RL <-> RR
_LEG_SWAP = (1, 0, 3, 2)
_JOINT_SIGN_PER_LEG = (-1.0, 1.0, 1.0)
JOINT_PERM: np.ndarray = np.array([3 * _LEG_SWAP[j // 3] + j % 3 for j in range(12)])  # [12]
JOINT_SIGN: np.ndarray = np.array(_JOINT_SIGN_PER_LEG * 4, np.float32)  # [12]

# block name -> (perm within the block, sign within the block)
_BLOCKS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "gyro": (np.arange(3), np.array([-1.0, 1.0, -1.0], np.float32)),
    "gravity": (np.arange(3), np.array([1.0, -1.0, 1.0], np.float32)),
    "joint_pos": (JOINT_PERM, JOINT_SIGN),
    "joint_vel": (JOINT_PERM, JOINT_SIGN),
    "last_action": (JOINT_PERM, JOINT_SIGN),
    "command": (np.arange(3), np.array([1.0, -1.0, -1.0], np.float32)),
}


def check_symmetry(name: str) -> str:
    if name not in SYMMETRIES:
        raise ValueError(f"policy symmetry {name!r}: accepted {list(SYMMETRIES)}")
    return name


def obs_reflection(layout: Sequence[Sequence]) -> tuple[np.ndarray, np.ndarray]:
    """(perm [N], sign [N]) reflecting an observation laid out as ``layout`` ((name, size), ...).

    Raises ValueError naming a block this module has no reflection for, or a size that differs."""
    perms, signs, start = [], [], 0
    for name, size in layout:
        if name not in _BLOCKS:
            raise ValueError(
                f"observation block {name!r} has no sagittal reflection (known: {sorted(_BLOCKS)})"
            )
        perm, sign = _BLOCKS[name]
        if len(perm) != int(size):
            raise ValueError(
                f"observation block {name!r} has size {size}, the reflection {len(perm)}"
            )
        perms.append(start + perm)
        signs.append(sign)
        start += int(size)
    return np.concatenate(perms), np.concatenate(signs)


def reflect(x: jax.Array, perm: np.ndarray, sign: np.ndarray) -> jax.Array:
    """x [..., N] -> x[..., perm] * sign (a signed permutation; its own inverse here)."""
    return x[..., perm] * jnp.asarray(sign, x.dtype)


def reflect_action(a: jax.Array) -> jax.Array:
    """a [..., 12] joint actions (or offsets from HOME_CTRL) reflected."""
    return reflect(a, JOINT_PERM, JOINT_SIGN)


def reflect_logits(logits: jax.Array) -> jax.Array:
    """logits [..., 24] = (loc [12], pre-softplus scale [12]): the loc reflected as an action,
    the scale permuted (no sign)."""
    n = logits.shape[-1] // 2
    loc, scale = logits[..., :n], logits[..., n:]
    return jnp.concatenate([reflect_action(loc), scale[..., JOINT_PERM]], axis=-1)


def symmetrize(f: Callable[[jax.Array], jax.Array], obs: jax.Array, perm: np.ndarray,
               sign: np.ndarray) -> jax.Array:
    """(f(obs) + reflect_logits(f(reflect(obs)))) / 2 for raw observations obs [..., N];
    f maps [..., N] -> logits [..., 24] (normalisation inside f)."""
    return 0.5 * (f(obs) + reflect_logits(f(reflect(obs, perm, sign))))
