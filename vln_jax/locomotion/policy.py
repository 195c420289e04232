"""Pure-JAX inference of the trained locomotion policy (no flax).

File format (``.npz``, written atomically, never pickle):
  obs_mean [N], obs_std [N]    brax's running observation statistics of obs["state"]
  kernel_{i} [in, out], bias_{i} [out]   the policy MLP, i = 0 .. L-1 (last: 2 * 12 outputs,
                                          the tanh-normal's loc and pre-softplus scale)
  meta_json [bytes] uint8      JSON: format, layer_sizes, activation, action_scale, obs_size,
                               obs_layout, home_ctrl, action_size, symmetry ("none" when absent)
The deterministic action is ``tanh(loc)``, as brax's ``make_inference_fn(deterministic=True)``.
With ``symmetry`` "sagittal" the logits are the MLP's symmetrised under the left-right
reflection (``symmetry.symmetrize``), as in training.
A ``<name>.config.json`` with the full training config is written beside it by train.py.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import zipfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.locomotion import symmetry as sym
from vln_jax.world import robot

FORMAT = "vln_jax.locomotion.policy/1"
ACTION_SIZE = 12  # joint position targets of the Go2
ACTIVATIONS = {
    "swish": jax.nn.swish,
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "elu": jax.nn.elu,
}


class PolicyFileError(ValueError):
    """A policy file that is missing, corrupt, truncated or does not fit the env."""


class PolicyFileNotFoundError(PolicyFileError, FileNotFoundError):
    """A policy file that does not exist (both a PolicyFileError and a FileNotFoundError)."""


@dataclasses.dataclass(frozen=True)
class PolicyParams:
    """Policy weights; ``activation`` and ``symmetry`` are static (pytree metadata).

    ``symmetry`` "sagittal": the policy is left-right symmetric by construction, for the
    observation layout ``env.OBS_LAYOUT`` (the only one a sagittal file is written with)."""

    obs_mean: jax.Array  # [N]
    obs_std: jax.Array  # [N]
    kernels: tuple[jax.Array, ...]  # [in_i, out_i]
    biases: tuple[jax.Array, ...]  # [out_i]
    activation: str = "swish"
    symmetry: str = "none"


jax.tree_util.register_dataclass(
    PolicyParams,
    data_fields=["obs_mean", "obs_std", "kernels", "biases"],
    meta_fields=["activation", "symmetry"],
)

# (name, size) in order: the policy observation obs["state"] (env.OBS_LAYOUT is this one)
OBS_LAYOUT: tuple[tuple[str, int], ...] = (
    ("gyro", 3),  # rad/s, trunk angular velocity, body frame (+noise)
    ("gravity", 3),  # unit gravity direction in the body frame (+noise)
    ("joint_pos", 12),  # rad, q - HOME_JOINTS (+noise)
    ("joint_vel", 12),  # rad/s (+noise)
    ("last_action", 12),  # previous action in [-1, 1]
    ("command", 3),  # (vx m/s, vy m/s, yaw rate rad/s), body frame
)
OBS_PERM, OBS_SIGN = sym.obs_reflection(OBS_LAYOUT)  # [45], [45]


def mlp_logits(params: PolicyParams, obs: jax.Array) -> jax.Array:
    """obs [..., N] raw -> the MLP's tanh-normal logits [..., 24] (normalised inside)."""
    act = ACTIVATIONS[params.activation]
    x = (obs - params.obs_mean) / params.obs_std  # [..., N]
    n = len(params.kernels)
    for i, (w, b) in enumerate(zip(params.kernels, params.biases)):
        x = x @ w + b
        if i < n - 1:
            x = act(x)
    return x


def policy(params: PolicyParams, obs: jax.Array) -> jax.Array:
    """obs [N] (the env's obs["state"]) -> action [12] in (-1, 1), deterministic.

    Jittable and vmappable (``jax.vmap(policy, in_axes=(None, 0))``).
    """
    if params.symmetry == "sagittal":
        x = sym.symmetrize(lambda o: mlp_logits(params, o), obs, OBS_PERM, OBS_SIGN)
    else:
        x = mlp_logits(params, obs)  # [24]
    loc = x[..., : x.shape[-1] // 2]  # [12]
    return jnp.tanh(loc)


def joint_targets(action: jax.Array, action_scale: float) -> jax.Array:
    """[12] joint position targets (rad) = HOME_CTRL + action_scale * action."""
    return jnp.asarray(robot.HOME_CTRL, jnp.float32) + action_scale * action


def from_brax(
    normalizer_params: Any, policy_params: Any, activation: str, obs_key: str = "state",
    symmetry: str = "none",
) -> PolicyParams:
    """PolicyParams from brax PPO's (normalizer_params, policy_params) (flax dicts);
    ``symmetry``: how the brax network was built (train.network_factory)."""
    mean, std = normalizer_params.mean, normalizer_params.std
    if isinstance(mean, dict):
        mean, std = mean[obs_key], std[obs_key]
    layers = policy_params["params"]
    names = sorted(layers, key=lambda k: int(k.split("_")[-1]))
    kernels = tuple(jnp.asarray(layers[k]["kernel"], jnp.float32) for k in names)
    biases = tuple(jnp.asarray(layers[k]["bias"], jnp.float32) for k in names)
    return PolicyParams(
        jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32), kernels, biases, activation,
        sym.check_symmetry(symmetry),
    )


def save_policy(path: str, params: PolicyParams, meta: dict[str, Any]) -> None:
    """Atomically write ``params`` and ``meta`` (JSON-serialisable) as ``.npz``."""
    meta = dict(meta)
    meta.update(
        format=FORMAT,
        activation=params.activation,
        symmetry=params.symmetry,
        obs_size=int(np.shape(params.obs_mean)[0]),
        layer_sizes=[int(np.shape(k)[1]) for k in params.kernels],
        action_size=int(np.shape(params.kernels[-1])[1]) // 2,
    )
    arrays: dict[str, np.ndarray] = {
        "obs_mean": np.asarray(params.obs_mean, np.float32),
        "obs_std": np.asarray(params.obs_std, np.float32),
        "meta_json": np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8),
    }
    for i, (w, b) in enumerate(zip(params.kernels, params.biases)):
        arrays[f"kernel_{i}"] = np.asarray(w, np.float32)
        arrays[f"bias_{i}"] = np.asarray(b, np.float32)
    save_npz_atomic(path, arrays)


def save_npz_atomic(path: str, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` as ``path`` (.npz) via a synced temporary file and a rename, so a kill
    leaves the old file or the new one, never half of one."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_policy(path: str, obs_size: int | None = None) -> tuple[PolicyParams, dict[str, Any]]:
    """(params, meta) of a policy file; ``obs_size``: the env's, checked when given.

    Raises PolicyFileError naming the file: PolicyFileNotFoundError (also a FileNotFoundError)
    for a missing file, PolicyFileError for a corrupt or truncated one, or one whose
    observation size differs from ``obs_size``.
    """
    if not os.path.isfile(path):
        raise PolicyFileNotFoundError(f"locomotion policy file not found: {path}")
    try:
        with open(path, "rb") as f:
            raw = f.read()
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except (zipfile.BadZipFile, ValueError, EOFError, OSError, KeyError) as e:
        raise PolicyFileError(
            f"locomotion policy file {path} is corrupt or truncated ({type(e).__name__}: {e})"
        ) from e
    try:
        meta = json.loads(arrays["meta_json"].tobytes().decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PolicyFileError(
            f"locomotion policy file {path}: missing or bad meta_json ({e})"
        ) from e
    if meta.get("format") != FORMAT:
        raise PolicyFileError(
            f"locomotion policy file {path}: format {meta.get('format')!r}, expected {FORMAT!r}"
        )
    missing = [k for k in ("layer_sizes", "obs_size", "activation") if k not in meta]
    if missing or not meta.get("layer_sizes"):
        raise PolicyFileError(
            f"locomotion policy file {path}: meta_json lacks {missing or ['layer_sizes']}"
        )
    n_layers = len(meta["layer_sizes"])
    try:
        kernels = tuple(jnp.asarray(arrays[f"kernel_{i}"]) for i in range(n_layers))
        biases = tuple(jnp.asarray(arrays[f"bias_{i}"]) for i in range(n_layers))
        mean, std = arrays["obs_mean"], arrays["obs_std"]
    except KeyError as e:
        raise PolicyFileError(f"locomotion policy file {path}: missing array {e}") from e
    n = int(mean.shape[0])
    if std.shape != mean.shape or n != meta["obs_size"] or kernels[0].shape[0] != n:
        raise PolicyFileError(
            f"locomotion policy file {path}: inconsistent sizes (obs_mean {mean.shape}, "
            f"obs_std {std.shape}, first kernel {kernels[0].shape}, meta obs_size "
            f"{meta['obs_size']})"
        )
    for i in range(1, n_layers):
        if kernels[i].shape[0] != kernels[i - 1].shape[1]:
            raise PolicyFileError(
                f"locomotion policy file {path}: kernel_{i} {kernels[i].shape} does not follow "
                f"kernel_{i - 1} {kernels[i - 1].shape}"
            )
    if kernels[-1].shape[1] != 2 * ACTION_SIZE:
        raise PolicyFileError(
            f"locomotion policy file {path}: last kernel {kernels[-1].shape} has "
            f"{kernels[-1].shape[1]} outputs, expected {2 * ACTION_SIZE} (loc and scale of "
            f"{ACTION_SIZE} joint actions)"
        )
    if obs_size is not None and int(obs_size) != n:
        raise PolicyFileError(
            f"locomotion policy file {path}: observation size {n} does not match the env's "
            f"observation size {int(obs_size)}"
        )
    if meta["activation"] not in ACTIVATIONS:
        raise PolicyFileError(
            f"locomotion policy file {path}: unknown activation {meta['activation']!r}"
        )
    symmetry = meta.get("symmetry", "none")
    if symmetry not in sym.SYMMETRIES:
        raise PolicyFileError(
            f"locomotion policy file {path}: unknown symmetry {symmetry!r} (accepted "
            f"{list(sym.SYMMETRIES)})"
        )
    layout = [tuple(b) for b in meta.get("obs_layout", OBS_LAYOUT)]
    if symmetry == "sagittal" and layout != [tuple(b) for b in OBS_LAYOUT]:
        raise PolicyFileError(
            f"locomotion policy file {path}: a sagittal-symmetric policy needs the observation "
            f"layout {list(OBS_LAYOUT)}, the file has {layout}"
        )
    params = PolicyParams(
        jnp.asarray(mean), jnp.asarray(std), kernels, biases, meta["activation"], symmetry
    )
    return params, meta
