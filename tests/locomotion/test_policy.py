"""Pure-JAX policy inference against brax's own deterministic inference; file round trip and
bad files. No MJX here: the networks are built from the env's observation sizes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax.locomotion import env as E
from vln_jax.locomotion import policy as P
from vln_jax.world import robot

OBS_SIZE = {"state": (E.OBS_SIZE,), "privileged_state": (E.PRIVILEGED_SIZE,)}


@pytest.fixture(scope="module")
def brax_policy():
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import networks as ppo_networks
    from flax import linen

    nets = ppo_networks.make_ppo_networks(
        OBS_SIZE,
        12,
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=(32, 24, 16),
        value_hidden_layer_sizes=(16,),
        activation=linen.swish,
        policy_obs_key="state",
        value_obs_key="privileged_state",
    )
    kp, kv, kd = jax.random.split(jax.random.PRNGKey(3), 3)
    policy_params = nets.policy_network.init(kp)
    value_params = nets.value_network.init(kv)
    spec = {k: specs.Array(v, jnp.dtype("float32")) for k, v in OBS_SIZE.items()}
    norm = running_statistics.init_state(spec)
    # non-trivial statistics: offset, scaled random data
    data = {
        k: 3.0 * jax.random.normal(jax.random.fold_in(kd, i), (256, v[0])) + 1.5
        for i, (k, v) in enumerate(OBS_SIZE.items())
    }
    norm = running_statistics.update(norm, data)
    make_policy = ppo_networks.make_inference_fn(nets)
    return dict(
        norm=norm, policy_params=policy_params, value_params=value_params, make_policy=make_policy
    )


def _obs(n: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        k: jnp.asarray(rng.normal(1.0, 3.0, (n, v[0])), jnp.float32) for k, v in OBS_SIZE.items()
    }


def test_policy_matches_brax_deterministic_inference(brax_policy):
    b = brax_policy
    params = P.from_brax(b["norm"], b["policy_params"], "swish")
    assert params.obs_mean.shape == (E.OBS_SIZE,)
    obs = _obs(64)
    ref, _ = b["make_policy"](
        (b["norm"], b["policy_params"], b["value_params"]), deterministic=True
    )(obs, jax.random.PRNGKey(0))
    ours = jax.jit(jax.vmap(P.policy, in_axes=(None, 0)))(params, obs["state"])
    assert ours.shape == (64, 12)
    np.testing.assert_allclose(ours, ref, atol=1e-6, err_msg="pure-JAX policy vs brax")
    # unbatched call equals the batched one
    np.testing.assert_allclose(jax.jit(P.policy)(params, obs["state"][5]), ours[5], atol=1e-7)


def test_save_load_round_trip(brax_policy, tmp_path):
    b = brax_policy
    params = P.from_brax(b["norm"], b["policy_params"], "swish")
    path = str(tmp_path / "policy.npz")
    P.save_policy(path, params, {"action_scale": 0.5, "obs_layout": E.OBS_LAYOUT})
    loaded, meta = P.load_policy(path, obs_size=E.OBS_SIZE)
    assert meta["layer_sizes"] == [32, 24, 16, 24] and meta["activation"] == "swish"
    assert meta["obs_size"] == 45 and meta["action_scale"] == 0.5
    obs = _obs(8)["state"]
    np.testing.assert_array_equal(
        jax.vmap(P.policy, in_axes=(None, 0))(loaded, obs),
        jax.vmap(P.policy, in_axes=(None, 0))(params, obs),
    )
    a = jnp.linspace(-1, 1, 12)
    np.testing.assert_allclose(
        P.joint_targets(a, 0.5), robot.HOME_CTRL + 0.5 * np.asarray(a), atol=1e-6
    )


def test_bad_files_raise_naming_the_file(brax_policy, tmp_path):
    b = brax_policy
    params = P.from_brax(b["norm"], b["policy_params"], "swish")
    missing = str(tmp_path / "nope.npz")
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        P.load_policy(missing)
    good = str(tmp_path / "good.npz")
    P.save_policy(good, params, {})
    raw = open(good, "rb").read()
    trunc = tmp_path / "truncated.npz"
    trunc.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(P.PolicyFileError, match="truncated.npz"):
        P.load_policy(str(trunc))
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(P.PolicyFileError, match="junk.npz"):
        P.load_policy(str(junk))
    with pytest.raises(P.PolicyFileError, match=r"good.npz.*45.*48"):
        P.load_policy(good, obs_size=48)
