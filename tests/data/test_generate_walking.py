"""The generator with the trained locomotion policy (real walking): the expert reaches goals a few
metres away and the kept episodes move forward. data/policies/go2_joystick/policy.npz is
committed: a missing file fails."""

import dataclasses
import os

import numpy as np

from vln_jax.config import CameraConfig, GeodesicConfig, SceneConfig
from vln_jax.data import generate as G
from vln_jax.data import shards as S
from vln_jax.locomotion.env import OBS_SIZE
from vln_jax.locomotion.policy import load_policy
from vln_jax.nav.env import NavConfig
from vln_jax.nav.expert import FORWARD
from vln_jax.nav.tasks import TaskConfig

POLICY = os.path.join(os.path.dirname(__file__), "..", "..", "data", "policies", "go2_joystick", "policy.npz")

# the trained policy ships with the repo: a missing file fails the load, it is never skipped


def test_expert_walks_to_goals(tmp_path):
    params, meta = load_policy(POLICY, obs_size=OBS_SIZE)
    cfg = G.DatasetConfig(
        episodes=4, batch=4, chunk=8, houses=2, scene=SceneConfig(min_rooms=3, max_rooms=4),
        task=TaskConfig(min_distance=1.5, max_distance=3.0),
        nav=NavConfig(camera=CameraConfig(width=16, height=16), geodesic=GeodesicConfig(grid_size=128),
                      max_control_steps=600, action_scale=float(meta.get("action_scale", 0.5))),
        policy_sha256=S.sha256_file(POLICY))
    m = G.generate(dataclasses.replace(cfg), str(tmp_path / "walk"), params, progress=False, log=lambda *_: None)
    rate = m.successes / m.attempts
    assert rate >= 0.75, f"expert success rate {rate:.0%} over {m.attempts} attempts (target >= 98% at scale)"
    eps, _ = S.load_dataset(str(tmp_path / "walk"), images=False)
    for e in eps:
        assert float(e.fields["path_length"]) > 0.5 and np.sum(e.actions == FORWARD) >= 2
        assert e.steps["geodesic"][-1] < 1.0 < e.steps["geodesic"][0]
