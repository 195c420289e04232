"""``python -m experiments.evaluate --checkpoint`` end to end with a random-init small-preset
navigator run folder (vocab.txt + checkpoints/) on the tiny dataset of test_evaluate.py: the
report, maps, a video and an attention plot (recorded by the metrics rollout itself); the
training houses are unknown (the run config records none), which the report says. The run
folder's ``checkpoints/best`` is an evaluation-only copy without the optimizer state (what
``experiments.ablation --adopt`` carries to another machine): evaluation reads params only."""

import os
import shutil

import pytest

from tests.eval.test_evaluate import check_report, make_dataset, make_run, run
from vln_jax.train import checkpoint


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory)


def test_navigator_checkpoint_end_to_end(data, tmp_path):
    root = make_run(str(tmp_path / "run"), data)
    ckpts = os.path.join(root, "checkpoints")
    shutil.copytree(os.path.join(ckpts, "ckpt_00000001"), os.path.join(ckpts, "best"))
    os.remove(os.path.join(ckpts, "best", checkpoint.OPT_FILE))
    out = str(tmp_path / "nav")
    # batch 3 over 4 episodes: the last batch is padded (one compile), padding is dropped
    rc, _ = run(["--checkpoint", root, "--data", data, "--split", "unseen", "--episodes", "4", "--batch", "3",
                 "--out", out, "--videos", "1", "--maps", "1"])
    assert rc == 0
    res = check_report(out, "navigator", 4)
    assert sorted(r["index"] for r in res["per_episode"]) == [0, 1, 2, 3]
    assert res["checkpoint"].endswith(os.path.join("checkpoints", "best"))
    assert len(res["files"]["attention"]) == 1 and len(res["files"]["videos"]) == 1
    assert res["houses"]["train_known"] is False
    assert any("unknown" in n for n in res["notes"]), res["notes"]
