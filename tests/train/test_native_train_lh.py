"""Navigator training from a long-horizon native dataset (CPU, small preset): 4 actions with
stop. The dataset is tests/data/test_generate_lh.py's (standing policy, success and stop
distances of 10 m, so every subtask ends at once with a stop: actions [STOP] * n_subtasks)."""

import json
import os

import numpy as np
import pytest

from tests.helpers import lh_dataset_config, shared_lh_dataset
from vln_jax.data import shards as S
from vln_jax.model.navigator import preset
from vln_jax.nav.expert import STOP
from vln_jax.train import loop

DCFG = lh_dataset_config()


@pytest.fixture(scope="module")
def lh(tmp_path_factory):
    root = shared_lh_dataset(tmp_path_factory)
    eps, errors = S.load_dataset(root, images=False)
    assert not errors and all(set(e.actions.tolist()) == {STOP} for e in eps)
    return root, eps


def test_long_horizon_trains_four_actions_with_stop(lh, tmp_path):
    from experiments import train_navigator

    root, eps = lh
    run = str(tmp_path / "run")
    # --num-actions defaults to the dataset's: 4 for long-horizon data
    assert train_navigator.main(["--data", root, "--out", run, "--iterations", "2", "--batch-size", "2",
                                 "--no-progress", "--render-batch", "16", "--lr", "1e-3"]) == 0
    cfg = json.load(open(os.path.join(run, "config.json")))
    assert cfg["navigator"]["num_actions"] == 4 and cfg["train"]["dataset_kind"] == "long-horizon"
    conf = json.load(open(os.path.join(run, "confusion.json")))
    assert conf["actions"] == ["Move forward", "Turn left", "Turn right", "Stop"]
    # every label is the navigator's stop index 3 (env STOP 0 -> NAVIGATOR_TO_ENV.index(0))
    total = np.asarray(conf["action_counts"]["train"]) + np.asarray(conf["action_counts"]["val"])
    assert total.tolist() == [0, 0, 0, sum(e.num_actions for e in eps)]
    assert np.asarray(conf["confusion_true_by_pred"]).shape == (4, 4)
    ncfg = loop.checkpoint_navigator_config(os.path.join(run, "checkpoints", "ckpt_00000002"))
    assert ncfg.num_actions == 4 and ncfg.vision.depth_std > 0


def test_three_action_navigator_is_refused(lh, tmp_path):
    root, _ = lh
    with pytest.raises(ValueError, match=r"navigator num_actions=3 but the dataset .* is long-horizon "
                                         r"\(task.task='long_horizon'\), which needs num_actions=4 "
                                         r"\(move forward, turn left, turn right, stop\)"):
        loop.train(preset("small"), root, str(tmp_path / "r"), iterations=1, batch_size=2, progress=False)
    from experiments import train_navigator

    with pytest.raises(ValueError, match="navigator num_actions=3 but"):
        train_navigator.main(["--data", root, "--out", str(tmp_path / "c"), "--iterations", "1",
                              "--num-actions", "3", "--no-progress"])
