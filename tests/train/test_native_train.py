"""Navigator training from a native shard dataset (R2R, CPU, small preset).

The dataset is generated with ``vln_jax.data.generate`` (standing policy, failures kept so every
episode has 5 decisions), then its step columns are edited so the data can tell an
off-by-one apart: every observation row turns the camera 35 degrees further (so consecutive
frames differ), the expert actions are a seeded mix of forward / left / right, the episodes
are cut to different lengths, and depth_stats are recomputed from the re-rendered frames. The
shards and manifest are rewritten with ``vln_jax.data.shards`` (checksums valid).

Checked: the frames fed for step t are the re-render of observation t (before action t) as the
closed-loop evaluator preprocesses them, the labels are the navigator indices of action t,
padding is masked; the depth normalisation is the training split's pixel mean / std and is
saved with the checkpoint (evaluation reads it back); the 3-vs-4 action check; resume is
exact; the unseen-house split and the CLI; old checkpoints without the memory fields."""

import dataclasses
import json
import os
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import helpers
from vln_jax.data import generate as G
from vln_jax.data import rerender
from vln_jax.data import shards as S
from vln_jax.eval.closed_loop import NAVIGATOR_TO_ENV, navigator_frame_inputs
from vln_jax.model.navigator import preset
from vln_jax.nav.tasks import TaskConfig
from vln_jax.train import checkpoint, loop
from vln_jax.train import data as data_mod
from vln_jax.train import shard_data as SD
from vln_jax.train.config import OptimConfig

# the shared tiny R2R config (tests/helpers.py: 2 houses, 16x16 frames, 100 control steps = 5
# decisions per (failed) episode) with failures kept and farther tasks: host-side differences
# only, so the generator's compiled rollout is the shared dataset's
DCFG = dataclasses.replace(helpers.r2r_dataset_config(), keep_failures=True,
                           task=TaskConfig(min_distance=1.5, max_distance=4.0))
LENGTHS = (5, 3, 4, 2, 5, 1)  # actions per episode after the edit (T = 5: tests/model/test_navigator.py
# trains at B = 2, T = 5 too, so the two files share one compiled train step)
CFG = preset("small")
KW = dict(batch_size=2, val_every=100, ckpt_every=2, seed=0, progress=False,
          optim_cfg=OptimConfig(lr=1e-3), render_batch=16)


def _qmul(a, b):
    """Hamilton product of (w, x, y, z) quaternions [N, 4]."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _frames(eps):
    return rerender.rerender(eps, DCFG.scene, DCFG.nav.geodesic, DCFG.nav.camera, batch=16)


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("native"))
    # the process's rollout for this setup may have been built for the shared dataset (failures
    # not kept): make sure it was, then check that ``keep_failures`` still reaches it (it is a
    # run-time argument, ``G.Need``): the last chunk, 2 episodes short, hands out only 2 attempts
    G.rollout_fn(helpers.r2r_dataset_config())
    m = helpers.generate_fresh(DCFG, root, G.standing_policy())  # shares the shared r2r dataset's program
    assert [s.attempts for s in m.shards] == [4, 2], [(s.attempts, s.episodes) for s in m.shards]
    eps, errors = S.load_dataset(root, images=False)
    assert not errors and len(eps) == 6 and len({int(e.fields["house_seed"]) for e in eps}) == 2
    assert sum(not e.fields["success"] for e in eps) > 0  # failures are kept
    rng = np.random.default_rng(0)
    for e, t in zip(eps, LENGTHS, strict=True):
        assert e.num_actions >= t
        e.steps = {k: np.array(v[: t + 1]) for k, v in e.steps.items()}
        th = np.radians(35.0) * np.arange(t + 1)
        qz = np.stack([np.cos(th / 2), 0 * th, 0 * th, np.sin(th / 2)], -1)  # yaw about world z
        e.steps["camera_quat"] = _qmul(qz, e.steps["camera_quat"].astype(np.float64)).astype(np.float32)
        act = rng.integers(1, 4, t + 1).astype(np.int8)  # env ids forward 1 / left 2 / right 3
        act[-1] = -1
        e.steps["action"] = act
    for e, f in zip(eps, _frames(eps)):
        d = f["depth"]
        e.steps["depth_stats"] = np.stack([d.min((1, 2)), d.max((1, 2)), d.mean((1, 2)),
                                           (d * d).mean((1, 2))], -1).astype(np.float32)
    for info in m.shards:
        info.sha256, info.bytes = S.write_shard(os.path.join(root, info.file),
                                                [e for e in eps if e.shard == info.file])
    S.save_manifest(root, m)
    again, errors = S.load_dataset(root, images=False)
    assert not errors and [e.num_actions for e in again] == list(LENGTHS)
    return root


@pytest.fixture(scope="module")
def runs(native, tmp_path_factory):
    """An uninterrupted 4-iteration run (its fed batches recorded) and a 2 + 2 resumed one."""
    base = tmp_path_factory.mktemp("runs")
    fed = []
    original = loop.train_step

    def recording(params, opt_state, b, *a, **k):
        fed.append({n: np.asarray(v) for n, v in b.items()})
        return original(params, opt_state, b, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop, "train_step", recording)
        full = loop.train(CFG, native, str(base / "full"), iterations=4, **KW)
    loop.train(CFG, native, str(base / "part"), iterations=2, **KW)  # "killed" after its checkpoint
    resumed = loop.train(CFG, native, str(base / "part"), iterations=4, **KW)
    return {"full": full, "resumed": resumed, "fed": fed, "full_dir": str(base / "full"),
            "part_dir": str(base / "part")}


def test_env_navigator_action_mapping():
    # navigator index -> env id is closed_loop.NAVIGATOR_TO_ENV = (FORWARD 1, LEFT 2, RIGHT 3, STOP 0)
    assert tuple(NAVIGATOR_TO_ENV) == (1, 2, 3, 0)
    assert SD.ENV_TO_NAVIGATOR == (3, 0, 1, 2)  # indexed by env id
    assert SD.navigator_labels(np.array([0, 1, 2, 3]), 4).tolist() == [3, 0, 1, 2]
    assert SD.navigator_labels(np.array([1, 3, 2]), 3).tolist() == [0, 2, 1]
    with pytest.raises(ValueError, match=r"ep 7: expert actions \['stop'\] have no output in a 3-action"):
        SD.navigator_labels(np.array([1, 0]), 3, "ep 7")
    with pytest.raises(ValueError, match=r"env action ids \[-1\] outside 0..3"):
        SD.navigator_labels(np.array([1, -1]), 3, "ep 7")


def test_fed_frames_and_labels_align(native, runs):
    """Every fed batch row t: the evaluator's preprocessing of the re-render of observation t
    (the pose before action t), label = navigator index of action t; padding masked."""
    eps, _ = S.load_dataset(native, images=False)
    frames = _frames(eps)
    ncfg = runs["full"]["config"]
    train_idx, _ = data_mod.split(len(eps), 0, 0.2)
    batcher = data_mod.Batcher(len(train_idx), 2, 0)
    assert len(runs["fed"]) == 4
    checked = 0
    for b in runs["fed"]:
        assert b["rgb"].shape[1] == max(LENGTHS)
        for row, k in enumerate(batcher.next()):
            e, fr = eps[train_idx[k]], frames[train_idx[k]]
            t_ep = e.num_actions
            want = np.asarray([SD.ENV_TO_NAVIGATOR[int(a)] for a in e.steps["action"][:t_ep]])
            np.testing.assert_array_equal(b["actions"][row, :t_ep], want)
            assert b["valid"][row].tolist() == [True] * t_ep + [False] * (max(LENGTHS) - t_ep)
            np.testing.assert_array_equal(b["ids"][row], e.fields["tokens"][0])
            np.testing.assert_array_equal(b["lang_mask"][row], e.fields["token_mask"][0])
            obs = [navigator_frame_inputs(types.SimpleNamespace(rgb=jnp.asarray(fr["rgb"][t]),
                                                                depth=jnp.asarray(fr["depth"][t])), ncfg)
                   for t in range(t_ep + 1)]  # observations 0..T (T: after the last action)
            for t in range(t_ep):
                np.testing.assert_allclose(b["rgb"][row, t], np.asarray(obs[t][0][0]), atol=1e-5,
                                           err_msg=f"episode {e.index} rgb step {t}")
                np.testing.assert_allclose(b["depth"][row, t], np.asarray(obs[t][1][0]), atol=1e-5,
                                           err_msg=f"episode {e.index} depth step {t}")
                # the data tells neighbours apart: the observation after action t is another frame
                assert np.abs(b["rgb"][row, t] - np.asarray(obs[t + 1][0][0])).max() > 0.1
                checked += 1
            assert not b["rgb"][row, t_ep:].any() and not b["depth"][row, t_ep:].any()
    assert checked >= 8


def test_rerendered_batches_equal_held_frames(native, runs):
    """--frames rerender (each batch rendered when drawn, no frames held) gives the batches of
    --frames memory bit for bit; auto re-renders when the raw frames exceed the budget; the run
    config records which source was used."""
    from vln_jax.model.tokenizer import Tokenizer

    ds = SD.load_native(native)
    tok = Tokenizer.from_vocab(ds.vocab_path)
    vc = runs["full"]["config"].vision
    enc = lambda **k: SD.encode_native(ds, tok, vc, CFG.language.max_len, 3, render_batch=16, **k)  # noqa: E731
    held, lazy = enc(frames="memory"), enc(frames="rerender")
    assert isinstance(held.frames, data_mod.FrameRows) and isinstance(lazy.frames, SD.RerenderRows)
    rows = sum(LENGTHS)
    assert len(held.frames) == len(lazy.frames) == rows and held.frames.nbytes == rows * 16 * 16 * 7
    assert lazy.frames.nbytes < rows * 16 * 16  # poses only
    idx = [4, 1, 5]
    a, b = held.raw_batch(idx), lazy.raw_batch(idx)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert isinstance(enc(frame_memory_gib=rows * 16 * 16 * 7 / 2**30 * 0.99).frames, SD.RerenderRows)
    assert isinstance(enc(frame_memory_gib=rows * 16 * 16 * 7 / 2**30 * 1.01).frames, data_mod.FrameRows)
    with pytest.raises(ValueError, match=r"frames='disk': must be one of \['auto', 'memory', 'rerender'\]"):
        enc(frames="disk")
    with pytest.raises(ValueError, match="frame_memory_gib=0: must be > 0"):
        enc(frame_memory_gib=0)
    with open(os.path.join(runs["full_dir"], "config.json")) as f:
        assert json.load(f)["train"]["frames"] == {"source": "memory", "rows": rows,
                                                   "host_bytes": rows * 16 * 16 * 7}


def test_depth_statistics_saved_and_used_by_evaluation(native, runs):
    eps, _ = S.load_dataset(native, images=False)
    frames = _frames(eps)
    train_idx, _ = data_mod.split(len(eps), 0, 0.2)
    # every pixel of the fed observations (rows 0..T-1) of the training episodes
    pix = np.concatenate([frames[i]["depth"][: eps[i].num_actions].ravel() for i in train_idx]).astype(np.float64)
    ncfg = runs["full"]["config"]
    assert ncfg.vision.depth_mean == pytest.approx(pix.mean(), rel=1e-5)
    assert ncfg.vision.depth_std == pytest.approx(pix.std(), rel=1e-5)
    assert ncfg == dataclasses.replace(CFG, vision=CFG.vision.replace(
        depth_mean=ncfg.vision.depth_mean, depth_std=ncfg.vision.depth_std))
    run_cfg = json.load(open(os.path.join(runs["full_dir"], "config.json")))
    assert run_cfg["navigator"]["vision"]["depth_mean"] == ncfg.vision.depth_mean
    assert run_cfg["train"]["depth_normalisation"]["frames"] == sum(LENGTHS[i] for i in train_idx)
    assert run_cfg["train"]["data_format"] == "native" and run_cfg["train"]["dataset_kind"] == "R2R"
    seeds = [int(e.fields["house_seed"]) for e in eps]
    assert run_cfg["train"]["train_house_seeds"] == sorted({seeds[i] for i in train_idx})
    # evaluation: the checkpoint's own config (depth statistics included) and the run's vocab
    ckpt = os.path.join(runs["full_dir"], "checkpoints", "ckpt_00000004")
    assert loop.checkpoint_navigator_config(ckpt) == ncfg
    params, tok = loop.load_navigator(ckpt)
    for a, b in zip(jax.tree.leaves(runs["full"]["params"]), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert tok.vocab_size == run_cfg["vocab"]["size"]
    with open(os.path.join(native, "vocab.txt"), "rb") as f, \
            open(os.path.join(runs["full_dir"], "vocab.txt"), "rb") as g:
        assert f.read() == g.read()  # the run's vocab is the dataset's
    with pytest.raises(checkpoint.CheckpointError, match=r"navigator.vision.depth_mean: saved [\d.]+, current 0.0"):
        loop.load_navigator(ckpt, CFG)  # the preset's (0, 1) normalisation is not what was trained


def test_resume_matches_uninterrupted(runs):
    full, resumed = runs["full"], runs["resumed"]
    for a, b in zip(jax.tree.leaves(full["params"]), jax.tree.leaves(resumed["params"]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, rtol=0)
    lf, lr = [r["loss"] for r in full["history"]], [r["loss"] for r in resumed["history"]]
    assert [r["iter"] for r in resumed["history"]] == [1, 2, 3, 4] and all(np.isfinite(lf))
    np.testing.assert_allclose(lf, lr, atol=1e-6, rtol=0)
    assert resumed["config"] == full["config"]


def test_num_actions_must_match_the_dataset(native, tmp_path):
    with pytest.raises(ValueError, match=r"navigator num_actions=4 but the dataset .* is R2R .*needs num_actions=3"):
        loop.train(dataclasses.replace(CFG, num_actions=4), native, str(tmp_path / "r"), iterations=1, **KW)


def test_house_split_cli_and_vocab(native, tmp_path):
    from experiments import train_navigator

    run = str(tmp_path / "cli")
    assert train_navigator.main(["--data", native, "--out", run, "--iterations", "1", "--batch-size", "2",
                                 "--split", "house", "--no-progress", "--render-batch", "16",
                                 "--lr", "1e-3"]) == 0  # KW's optimiser: the runs' compiled step serves
    cfg = json.load(open(os.path.join(run, "config.json")))
    t = cfg["train"]
    assert cfg["navigator"]["num_actions"] == 3 and t["split"] == "house" and t["houses_train_val"] == [1, 1]
    eps, _ = S.load_dataset(native, images=False)
    houses = [int(e.fields["house_seed"]) for e in eps]
    tr, va = data_mod.split_by_scene([f"house_{h}" for h in houses], 0, 0.2)
    assert not {houses[i] for i in tr} & {houses[i] for i in va}
    assert (t["n_train"], t["n_val"]) == (len(tr), len(va))
    # a run folder holding another vocab is refused: the shards' token ids need the dataset's
    other = str(tmp_path / "other")
    os.makedirs(other)
    with open(os.path.join(other, "vocab.txt"), "w") as f:
        f.write("[PAD]\n[UNK]\n[CLS]\n[SEP]\n[MASK]\nwalk\n")
    with pytest.raises(ValueError, match="is not the dataset's vocab"):
        loop.train(CFG, native, other, iterations=1, **KW)


def test_scan_unroll_is_not_part_of_a_checkpoint(runs, tmp_path):
    """``scan_unroll`` only changes how the scan compiles: a checkpoint saved with one value
    passes the resume check (``precision=True``) with another, and its config reads back with
    the current default, while a real architecture change is still refused."""
    src = os.path.join(runs["full_dir"], "checkpoints", "ckpt_00000004")
    saved = json.load(open(os.path.join(src, "config.json")))
    saved["navigator"]["scan_unroll"] = 8
    ncfg = runs["full"]["config"]
    assert ncfg.scan_unroll != 8
    loop.check_checkpoint(saved, ncfg, None, "s", precision=True)
    loop.check_checkpoint(saved, dataclasses.replace(ncfg, scan_unroll=3), None, "s")
    with pytest.raises(checkpoint.CheckpointError, match="lxrt_layers"):
        loop.check_checkpoint(saved, dataclasses.replace(ncfg, lxrt_layers=ncfg.lxrt_layers + 1), None, "s")
    run = tmp_path / "unrolled"
    path = checkpoint.save(str(run / "checkpoints"), 4, runs["full"]["params"], runs["full"]["opt_state"],
                           saved, {"iteration": 4})
    assert loop.checkpoint_navigator_config(path) == ncfg


def test_old_checkpoint_without_memory_fields(runs, tmp_path):
    """A checkpoint written before NavigatorConfig had memory / memory_cfg (or compute_dtype)
    loads as memory='none'; a memory navigator is still refused against it."""
    src = os.path.join(runs["full_dir"], "checkpoints", "ckpt_00000004")
    saved = json.load(open(os.path.join(src, "config.json")))
    old = json.loads(json.dumps(saved))
    for k in ("memory", "memory_cfg", "compute_dtype"):
        del old["navigator"][k]
    ncfg = runs["full"]["config"]
    loop.check_checkpoint(old, ncfg, None, "old", precision=True)  # no "memory: absent in the checkpoint"
    with pytest.raises(checkpoint.CheckpointError, match=r"navigator.memory: saved 'none', current 'short_long'"):
        loop.check_checkpoint(old, dataclasses.replace(ncfg, memory="short_long"), None, "old")
    # the same on disk, through load_navigator and checkpoint_navigator_config
    p, o = runs["full"]["params"], runs["full"]["opt_state"]
    run = tmp_path / "oldrun"
    path = checkpoint.save(str(run / "checkpoints"), 4, p, o, old, {"iteration": 4})
    shutil.copy(os.path.join(runs["full_dir"], "vocab.txt"), run / "vocab.txt")
    assert loop.checkpoint_navigator_config(path) == ncfg
    params, _ = loop.load_navigator(path)
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
