"""The shipped locomotion policy (data/policies/go2_joystick/policy.npz) on the MJX flat floor,
noise and pushes off: 4 envs stay upright for 4 s and walk > 1.6 m forward under 0.6 m/s
(2.4 m if tracked from the first step); 4 envs per turn command turn by 2.0 rad (0.5 rad/s for
4 s) within 15%. One batched rollout of 12 envs (``tests.helpers.shipped_flat_rollout``, which
test_sim2sim shares), compiled once. A missing file fails (it is
committed). The bad-input test always runs: missing, truncated and mis-sized policy files
raise PolicyFileError naming the file (and the size mismatch), also through the benchmark CLI.
"""

import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bench import locomotion as L
from tests import helpers
from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P

# VLN_LOCOMOTION_POLICY points the tests at another policy file (a checkpoint before shipping)
SHIPPED = pathlib.Path(
    os.environ.get(
        "VLN_LOCOMOTION_POLICY", pathlib.Path(__file__).resolve().parents[2] / L.DEFAULT_POLICY
    )
)
SECONDS = helpers.SHIPPED_SECONDS
N = helpers.SHIPPED_PER_COMMAND  # envs per command: forward, turn left, turn right (command_table rows)


def _yaw(qpos: np.ndarray) -> np.ndarray:
    w, x, y, z = qpos[..., 3], qpos[..., 4], qpos[..., 5], qpos[..., 6]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@pytest.fixture(scope="module")
def run():
    if not SHIPPED.is_file():
        pytest.fail(f"shipped locomotion policy {SHIPPED} is missing: it must be committed")
    params, meta = P.load_policy(str(SHIPPED), obs_size=E.OBS_SIZE)
    cfg, _, carry, _, end, _, _ = helpers.shipped_flat_rollout(params, meta)
    q0, q1 = np.asarray(carry.data.qpos, np.float64), np.asarray(end.data.qpos, np.float64)
    return dict(cfg=cfg, q0=q0, q1=q1, fell=np.asarray(end.fell), table=L.command_table(cfg))


def test_shipped_policy_stays_upright_and_walks_forward(run):
    q0, q1, fell = run["q0"][:N], run["q1"][:N], run["fell"][:N]
    assert not fell.any(), f"fell under forward 0.6 m/s within {SECONDS} s: {fell}"
    yaw0 = _yaw(q0)
    heading = np.stack([np.cos(yaw0), np.sin(yaw0)], -1)
    fwd = np.sum((q1[:, :2] - q0[:, :2]) * heading, -1)
    need = 0.4 * SECONDS  # two thirds of the commanded 0.6 m/s, from a standstill
    assert np.all(fwd > need), f"forward progress {np.round(fwd, 3)} m in {SECONDS} s (need > {need})"
    assert np.all(q1[:, 2] > run["cfg"].min_height + 0.05), f"trunk heights {q1[:, 2]}"


@pytest.mark.parametrize("which,sign", [(1, 1.0), (2, -1.0)], ids=["left", "right"])
def test_shipped_policy_turns_by_the_commanded_angle(run, which, sign):
    sl = slice(which * N, (which + 1) * N)
    q0, q1, fell = run["q0"][sl], run["q1"][sl], run["fell"][sl]
    assert not fell.any(), f"fell while turning: {fell}"
    expected = run["table"][which, 2] * SECONDS  # +-2.0 rad
    assert np.sign(expected) == sign
    turned = np.angle(np.exp(1j * (_yaw(q1) - _yaw(q0))))  # wrapped to (-pi, pi]
    assert np.all(np.abs(turned - expected) <= 0.15 * abs(expected)), (
        f"turned {np.round(turned, 3)} rad in {SECONDS} s under {run['table'][which, 2]} rad/s; "
        f"expected {expected:.2f} +- 15%"
    )


def test_bad_policy_files_raise_policy_file_error(tmp_path):
    missing = tmp_path / "missing_policy.npz"
    with pytest.raises(P.PolicyFileError, match="missing_policy.npz"):
        P.load_policy(str(missing), obs_size=E.OBS_SIZE)
    with pytest.raises(FileNotFoundError):  # still a FileNotFoundError for callers that catch it
        P.load_policy(str(missing))

    good = tmp_path / "good.npz"
    params = L.random_policy(jax.random.PRNGKey(0), hidden=(8,))
    P.save_policy(str(good), params, {"action_scale": 0.5})
    raw = good.read_bytes()
    trunc = tmp_path / "truncated_policy.npz"
    trunc.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(P.PolicyFileError, match="truncated_policy.npz.*(corrupt|truncated)"):
        P.load_policy(str(trunc), obs_size=E.OBS_SIZE)

    wide = tmp_path / "obs48_policy.npz"
    k0 = jnp.zeros((48, 8), jnp.float32)
    p48 = P.PolicyParams(
        jnp.zeros(48), jnp.ones(48), (k0, *params.kernels[1:]), params.biases, "swish"
    )
    P.save_policy(str(wide), p48, {})
    with pytest.raises(P.PolicyFileError, match=r"obs48_policy.npz.*observation size 48.*45"):
        P.load_policy(str(wide), obs_size=E.OBS_SIZE)

    few = tmp_path / "act6_policy.npz"
    p6 = P.PolicyParams(
        params.obs_mean,
        params.obs_std,
        (params.kernels[0], jnp.zeros((8, 12), jnp.float32)),
        (params.biases[0], jnp.zeros(12, jnp.float32)),
        "swish",
    )
    P.save_policy(str(few), p6, {})
    with pytest.raises(P.PolicyFileError, match=r"act6_policy.npz.*12 outputs, expected 24"):
        P.load_policy(str(few), obs_size=E.OBS_SIZE)

    # the benchmark entry point rejects them before building anything
    for path in (missing, trunc, wide):
        with pytest.raises(P.PolicyFileError, match=path.name):
            L.main(["--policy", str(path), "--part", "quality", "--out", str(tmp_path)])
