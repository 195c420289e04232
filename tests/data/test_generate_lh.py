"""Long-horizon datasets on CPU with a standing policy: the success and stop distances are raised
to 10 m so the standing expert completes every subtask with a stop where it stands; the
structure is what is tested here (subtasks, one step-by-step instruction per navigation subtask,
token rows, the LH-VLN statistics columns, the VLN-CE export, the refused Go2 export)."""

import json
import os

import numpy as np
import pytest

from tests.helpers import lh_dataset_config, shared_lh_dataset
from vln_jax.config import ConfigError
from vln_jax.data import exports as X
from vln_jax.data import shards as S
from vln_jax.data import stats as ST
from vln_jax.data import vlnce
from vln_jax.nav.expert import STOP

CFG = lh_dataset_config()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = shared_lh_dataset(tmp_path_factory)
    m = S.load_manifest(out)
    eps, errors = S.load_dataset(out)
    assert not errors
    return out, m, eps


def test_long_horizon_episodes(dataset):
    out, m, eps = dataset
    assert CFG.nav.long_horizon and m.complete and len(eps) == 3
    for e in eps:
        n = int(e.fields["n_subtasks"])
        assert 2 <= n <= 4 and np.all(e.fields["targets"][:n] >= 0) and np.all(e.fields["targets"][n:] == -1)
        # each navigation subtask ends with a stop (here: at once), the last one ends the episode
        assert e.actions.tolist() == [STOP] * n and e.steps["subtask"][:n].tolist() == list(range(n))
        assert bool(e.fields["success"]) and e.fields["subtask_success"][:n].all()
        ops = [op for op, _ in e.meta["subtasks"]]
        assert ops.count("Move_to") == n and "Grab" in ops and "Release" in ops
        assert e.meta["instruction"].startswith("Take the") or "then" in e.meta["instruction"]
        assert len(e.meta["sub_instructions"]) == n and all(s.endswith(".") for s in e.meta["sub_instructions"])
        mask = e.fields["token_mask"]
        assert mask.shape == (5, CFG.max_len) and mask[: n + 1, 0].all() and not mask[n + 1 :].any()
        assert len(set(e.meta["target_regions"])) <= CFG.task.max_regions


def test_long_horizon_stats_columns(dataset):
    out, m, eps = dataset
    js, png = ST.write_report(out, eps, m.to_dict())
    lh = json.load(open(js))["long_horizon"]
    n_sub = [int(e.fields["n_subtasks"]) for e in eps]
    assert lh["steps_per_subtask"]["mean"] == 1.0 and lh["steps_per_subtask"]["n"] == sum(n_sub)
    assert lh["distance_per_stage"]["n"] == sum(n_sub) and "1" in lh["distance_per_stage"]["by_stage"]
    assert lh["objects_per_scene"]["n"] == len({int(e.fields["house_seed"]) for e in eps})
    assert 1.0 <= lh["area_association"]["mean_regions"] <= 2.0
    assert 0.0 <= lh["area_association"]["cross_area_stages"] <= 1.0 and lh["reentry_rate"] == 0.0
    assert os.path.getsize(png) > 1000


def test_reentry_definition():
    # rooms per observation: -1 (a doorway line) is skipped, repeats merge: 0 1 0 re-enters 0
    assert ST.room_sequence(np.array([0, 0, -1, 1, 1, 0])) == [0, 1, 0] and ST.reenters(np.array([0, 1, 0]))
    assert not ST.reenters(np.array([0, 0, -1, 0, 1, 2]))


def test_long_horizon_exports(dataset, tmp_path):
    out, m, eps = dataset
    with pytest.raises(ConfigError, match="no stop action"):
        X.check_exports(["go2_matterport"], long_horizon=True)
    p = X.export_vlnce(eps, CFG, str(tmp_path / "lh.json.gz"))
    vl = vlnce.read(p)
    assert len(vl) == 3 and vl[0]["instruction"]["instruction_text"] == eps[0].instruction
    assert vl[0]["goals"][0]["radius"] == CFG.nav.success_distance and len(vl[0]["reference_path"]) >= 2
