"""Locomotion configs: validation names the field; overrides; JSON round trip."""

import json

import pytest

from vln_jax.config import from_dict
from vln_jax.locomotion.config import (
    ConfigError,
    LocomotionTrainConfig,
    PPOConfig,
    RewardConfig,
    apply_overrides,
    preset,
    to_dict,
)


def test_bad_values_name_the_field():
    with pytest.raises(ConfigError, match=r"ppo.learning_rate"):
        PPOConfig(learning_rate=-1.0)
    with pytest.raises(ConfigError, match=r"ppo.batch_size \* ppo.num_minibatches"):
        PPOConfig(num_envs=1000)
    with pytest.raises(ConfigError, match=r"env.reward.orientation"):
        RewardConfig(orientation=float("nan"))
    with pytest.raises(ConfigError, match="preset="):
        preset("huge")


def test_overrides_and_json_round_trip():
    cfg = apply_overrides(
        preset("paper"),
        [
            "--ppo.num_timesteps",
            "1000",
            "env.reward.pose=0.2",
            "--ppo.policy_hidden_layer_sizes",
            "64,64",
        ],
    )
    assert cfg.ppo.num_timesteps == 1000 and cfg.env.reward.pose == 0.2
    assert cfg.ppo.policy_hidden_layer_sizes == (64, 64)
    back = from_dict(LocomotionTrainConfig, json.loads(json.dumps(to_dict(cfg))))
    assert back == cfg
    with pytest.raises(ConfigError, match="unknown config key"):
        apply_overrides(cfg, ["--ppo.nope", "1"])
