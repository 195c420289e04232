"""Left/right mirror augmentation (``vln_jax.train.mirror``, ``OptimConfig.mirror``, ``--mirror``):
the batch transform (frames flipped, turns and instruction words swapped, the other episodes
untouched), its config checks, that both training steps feed the loss the mirrored batch, and the
runners / ablation / table plumbing. The renderer's own mirror symmetry (a mirrored scene renders
the flipped frame) is tested in tests/world/test_mirror_render.py."""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import ablation as A
from tests.helpers import assert_training_steps_get
from vln_jax.config import ConfigError
from vln_jax.model import navigator
from vln_jax.train import dagger as D
from vln_jax.train import loop, mirror, optim
from vln_jax.train.config import OptimConfig

FWD, LEFT, RIGHT, STOP = 0, 1, 2, 3


def _batch(b: int = 3, t: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    """A random [b, t] batch in the training layout (small frames: the transform is shape-generic)."""
    r = np.random.default_rng(seed)
    return {"ids": r.integers(0, 12, (b, 6)).astype(np.int32),  # [B, L]
            "lang_mask": np.ones((b, 6), bool),
            "rgb": r.normal(size=(b, t, 5, 7, 3)).astype(np.float32),  # [B, T, h, w, 3]
            "depth": r.normal(size=(b, t, 3, 4, 1)).astype(np.float32),  # [B, T, dh, dw, 1]
            "actions": r.integers(0, 4, (b, t)).astype(np.int32),  # [B, T]
            "executed": r.integers(0, 4, (b, t)).astype(np.int32),  # [B, T]
            "valid": np.ones((b, t), bool)}


def test_turn_indices_are_the_navigators():
    from vln_jax.eval.closed_loop import NAVIGATOR_TO_ENV
    from vln_jax.nav import expert

    assert NAVIGATOR_TO_ENV[mirror.LEFT] == expert.LEFT and NAVIGATOR_TO_ENV[mirror.RIGHT] == expert.RIGHT


def test_mirrored_episodes_flip_frames_and_swap_turns_and_words():
    b = _batch()
    b["actions"][0] = [FWD, LEFT, RIGHT, STOP]
    b["ids"][0] = [2, 7, 9, 5, 7, 3]  # 7 = "left", 9 = "right" in this made-up vocab
    flip = jnp.array([True, False, True])
    out = jax.tree.map(np.asarray, mirror.mirror_batch(b, flip, ((7, 9),)))
    np.testing.assert_array_equal(out["actions"][0], [FWD, RIGHT, LEFT, STOP])
    np.testing.assert_array_equal(out["ids"][0], [2, 9, 7, 5, 9, 3])
    for k in ("rgb", "depth"):
        np.testing.assert_array_equal(out[k][0], b[k][0][:, :, ::-1])
        np.testing.assert_array_equal(out[k][2], b[k][2][:, :, ::-1])
        assert not np.array_equal(out[k][0], b[k][0])
    swap = {LEFT: RIGHT, RIGHT: LEFT}
    for k in ("actions", "executed"):
        np.testing.assert_array_equal(out[k][2], [swap.get(int(a), int(a)) for a in b[k][2]])
    for k in b:  # the episode not drawn is untouched, bit for bit, and no key is dropped
        np.testing.assert_array_equal(out[k][1], b[k][1])
    np.testing.assert_array_equal(out["lang_mask"], b["lang_mask"])
    assert out["rgb"].dtype == np.float32 and out["actions"].dtype == np.int32 and out["ids"].dtype == np.int32


def test_mirroring_twice_is_the_identity_and_without_pairs_ids_stay():
    b = _batch(seed=1)
    flip = jnp.array([True, True, False])
    twice = mirror.mirror_batch(mirror.mirror_batch(b, flip, ((3, 4),)), flip, ((3, 4),))
    for k in b:
        np.testing.assert_array_equal(np.asarray(twice[k]), b[k])
    once = mirror.mirror_batch(b, flip, ())
    np.testing.assert_array_equal(np.asarray(once["ids"]), b["ids"])


def test_augment_draws_per_episode_and_is_off_at_zero():
    b = _batch(b=64, t=2, seed=2)
    assert mirror.augment(b, jax.random.key(0), 0.0, ()) is b
    every = mirror.augment(b, jax.random.key(0), 1.0, ())
    np.testing.assert_array_equal(np.asarray(every["rgb"]), b["rgb"][:, :, :, ::-1])
    half = np.asarray(mirror.augment(b, jax.random.key(3), 0.5, ())["rgb"])
    flipped = np.array([np.array_equal(half[i], b["rgb"][i, :, :, ::-1]) for i in range(64)])
    kept = np.array([np.array_equal(half[i], b["rgb"][i]) for i in range(64)])
    assert np.all(flipped ^ kept) and 16 < flipped.sum() < 48, flipped.sum()


def test_token_pairs_from_a_vocab():
    assert mirror.token_pairs({"[PAD]": 0, "left": 11, "right": 12}) == ((11, 12),)
    assert mirror.token_pairs({"[PAD]": 0, "go": 5}) == ()  # long-horizon corpora say neither word
    with pytest.raises(ConfigError, match=r"optim\.mirror: the vocab has 'right' but not 'left'"):
        mirror.token_pairs({"right": 3})


@pytest.mark.parametrize("kw, msg", [({"mirror": 1.5}, r"optim\.mirror=1\.5: must be a finite number in \[0\.0, 1\.0\]"),
                                     ({"mirror": -0.1}, r"optim\.mirror=-0\.1"),
                                     ({"mirror_token_pairs": ((1, 1),)}, r"optim\.mirror_token_pairs=.*distinct"),
                                     ({"mirror_token_pairs": ((1, 2), (2, 3))}, r"no id in two pairs"),
                                     ({"mirror_token_pairs": ((1,),)}, r"must be pairs"),
                                     ({"mirror_token_pairs": ((1, -2),)}, r"must be pairs")])
def test_bad_mirror_settings_name_the_field(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        OptimConfig(**kw)


def test_pairs_read_back_from_json_are_hashable_tuples():
    cfg = OptimConfig(mirror=0.5, mirror_token_pairs=[[11, 12]])
    assert cfg.mirror_token_pairs == ((11, 12),)
    assert hash(cfg) == hash(OptimConfig(mirror=0.5, mirror_token_pairs=((11, 12),)))
    saved = json.loads(json.dumps(dataclasses.asdict(cfg)))
    assert OptimConfig(mirror=saved["mirror"], mirror_token_pairs=saved["mirror_token_pairs"]) == cfg


def _small_batch(cfg, b: int = 2, t: int = 2) -> dict[str, jnp.ndarray]:  # noqa: ANN001
    vc, n = cfg.vision, cfg.language.max_len
    r = np.random.default_rng(4)
    return {"ids": jnp.asarray(r.integers(5, 40, (b, n)), jnp.int32), "lang_mask": jnp.ones((b, n), bool),
            "rgb": jnp.asarray(r.normal(size=(b, t, vc.image_height, vc.image_width, 3)), jnp.float32),
            "depth": jnp.asarray(r.normal(size=(b, t, vc.depth_height, vc.depth_width, 1)), jnp.float32),
            "actions": jnp.asarray([[LEFT, RIGHT], [FWD, LEFT]], jnp.int32), "valid": jnp.ones((b, t), bool)}


def _loop_batch(cfg):  # noqa: ANN001, ANN202
    """A B = 2, T = 3 batch in ``loop.train``'s layout (raw uint8 frames and metre depths sharded
    over a 1-device data mesh, then ``data.prepare_batch``), with the mesh: the shapes and layout
    of tests/train/test_native_train_lh.py's training batches (4 actions, B = 2, T = 3), so the
    unmirrored step (lr 1e-3, the other OptimConfig defaults) is that file's compiled program too
    (a persistent-cache hit in whichever runs second)."""
    from vln_jax.train import data as data_mod
    from vln_jax.train import parallel

    vc, n = cfg.vision, cfg.language.max_len
    r = np.random.default_rng(4)
    raw = {"ids": r.integers(5, 40, (2, n)).astype(np.int32), "lang_mask": np.ones((2, n), bool),
           "actions": np.array([[LEFT, RIGHT, FWD], [FWD, LEFT, LEFT]], np.int32), "valid": np.ones((2, 3), bool),
           "rgb_raw": r.integers(0, 256, (2, 3, vc.image_height, vc.image_width, 3), dtype=np.uint8),
           "depth_raw": r.uniform(0.2, 5.0, (2, 3, vc.depth_height, vc.depth_width)).astype(np.float32)}
    mesh = parallel.data_mesh(jax.devices()[:1])
    return data_mod.prepare_batch(parallel.shard_batch(raw, mesh), vc), mesh


def test_loop_train_step_trains_on_the_mirrored_batch():
    """One real teacher-forced step with ``mirror=1`` gives the params of the unmirrored step on the
    batch mirrored beforehand (same dropout key): the loss sees the flipped frames and swapped turns."""
    from vln_jax.train import parallel

    cfg = dataclasses.replace(navigator.preset("small"), num_actions=4)
    params = navigator.init(jax.random.key(0), cfg)
    b, mesh = _loop_batch(cfg)
    pairs = ((7, 9),)
    on = OptimConfig(lr=1e-3, mirror=1.0, mirror_token_pairs=pairs)
    off = OptimConfig(lr=1e-3)
    key = jax.random.key(5)

    def state(ocfg):  # noqa: ANN001, ANN202
        return parallel.replicate((params, optim.init(params, ocfg)), mesh)  # loop.train's layout

    p_on, _, st_on = loop.train_step(*state(on), b, key, cfg, on)
    # mirrored beforehand, then laid out as the batch it came from (same shardings: same program)
    mirrored = jax.tree.map(lambda x, like: jax.device_put(x, like.sharding),
                            mirror.mirror_batch(b, jnp.ones((2,), bool), pairs), b)
    p_off, _, st_off = loop.train_step(*state(off), mirrored, key, cfg, off)
    p_plain, _, st_plain = loop.train_step(*state(off), b, key, cfg, off)
    np.testing.assert_allclose(float(st_on["loss"]), float(st_off["loss"]), rtol=1e-6)
    for x, y in zip(jax.tree.leaves(p_on), jax.tree.leaves(p_off)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)
    assert abs(float(st_plain["loss"]) - float(st_on["loss"])) > 1e-4  # mirroring changed what was trained


@pytest.mark.parametrize("module, step", [(loop, "train_step"), (D, "train_on_batch")])
def test_both_training_steps_mirror_with_the_configs_probability(module, step, monkeypatch):
    """Traced (no compile): each training step hands its batch to ``mirror.augment`` with the
    config's probability and pairs, and the loss gets what augment returned."""
    asked = []
    real = mirror.augment

    def spy(b, key, prob, pairs):  # noqa: ANN001, ANN202
        asked.append((prob, tuple(pairs)))
        return real(b, key, prob, pairs)

    monkeypatch.setattr(mirror, "augment", spy)
    cfg = dataclasses.replace(navigator.preset("small"), num_actions=4)
    params = jax.eval_shape(lambda k: navigator.init(k, cfg), jax.random.key(0))
    batch = jax.eval_shape(lambda: _small_batch(cfg))
    for ocfg in (OptimConfig(lr=1e-3), OptimConfig(lr=1e-3, mirror=0.5, mirror_token_pairs=((7, 9),))):
        opt = jax.eval_shape(lambda p, o=ocfg: optim.init(p, o), params)
        fn = getattr(module, step)
        fn = functools.partial(getattr(fn, "__wrapped__", fn), cfg=cfg, ocfg=ocfg) if step == "train_step" \
            else functools.partial(fn, ncfg=cfg, ocfg=ocfg)
        jax.eval_shape(fn, params, opt, batch, jax.random.key(1))
    assert asked == [(0.0, ()), (0.5, ((7, 9),))], asked


def test_runners_refuse_a_bad_probability_before_any_work(tmp_path, capsys):
    from experiments import train_dagger, train_navigator

    out = tmp_path / "run"
    assert train_navigator.main(["--data", str(tmp_path / "nope"), "--out", str(out), "--mirror", "2"]) == 2
    assert "optim.mirror=2.0: must be a finite number in [0.0, 1.0] (--mirror)" in capsys.readouterr().err
    assert train_dagger.main(["--data", str(tmp_path / "nope"), "--out", str(out), "--mirror", "-1"]) == 2
    assert "--mirror=-1.0: must be a probability in [0, 1]" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit, match=r"--mirror=1\.5: must be a probability"):
        A.parse(["--out", str(tmp_path), "--tasks", "long_horizon", "--mirror", "1.5"])


def test_train_navigator_flag_reaches_the_optimiser_config(tmp_path, monkeypatch):
    from experiments import train_navigator

    seen = []

    class Stop(Exception):
        pass

    def fake_train(cfg, *a, optim_cfg=None, **kw):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append(optim_cfg.mirror)
        raise Stop

    monkeypatch.setattr(loop, "train", fake_train)
    for flags in ([], ["--mirror", "0.5"]):
        with pytest.raises(Stop):
            train_navigator.main(["--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), *flags])
    assert seen == [0.0, 0.5]


def test_dagger_init_takes_the_checkpoints_probability(monkeypatch):
    configs = {"old": {"optim": {"lr": 3e-4}}, "mirrored": {"optim": {"lr": 3e-4, "mirror": 0.5}}}
    monkeypatch.setattr(loop.checkpoint, "read_config", lambda path: configs[path])
    assert loop.checkpoint_mirror("old") == 0.0 and loop.checkpoint_mirror("mirrored") == 0.5


def test_resumes_keep_the_probability_and_old_runs_count_as_unmirrored():
    from vln_jax.train.checkpoint import CheckpointError

    run = {"data_dir": "/d", "batch_size": 16, "seed": 0, "mirror": 0.5}
    loop.check_resume(run, dict(run), "ckpt")
    with pytest.raises(CheckpointError, match=r"mirror: checkpoint 0\.5, now 0\.0"):
        loop.check_resume(run, {**run, "mirror": 0.0}, "ckpt")
    old = {k: v for k, v in run.items() if k != "mirror"}
    loop.check_resume(old, {**run, "mirror": 0.0}, "ckpt")
    with pytest.raises(CheckpointError, match=r"mirror: checkpoint 0\.0, now 0\.5"):
        loop.check_resume(old, run, "ckpt")
    now = {"optim": dataclasses.asdict(OptimConfig(lr=3e-4)), "dagger": {"iterations": 10}}
    dag_old = {"optim": {k: v for k, v in now["optim"].items() if not k.startswith("mirror")},
               "dagger": {"iterations": 10}}  # a DAgger checkpoint from before session 45
    D.check_resume_config(dag_old, now, "ck")
    with pytest.raises(CheckpointError, match="mirror"):
        D.check_resume_config(dag_old, {**now, "optim": dataclasses.asdict(OptimConfig(lr=3e-4, mirror=0.5))}, "ck")


def test_ablation_passes_it_to_the_training_steps_and_checks_adopted_runs(tmp_path):
    st = {s.name: s for s in A.plan(A.parse(["--out", str(tmp_path), "--tasks", "long_horizon", "--rows",
                                             "baseline,combined", "--mirror", "0.5"]))}
    assert_training_steps_get(st, "--mirror", "0.5")
    plain = A.plan(A.parse(["--out", str(tmp_path), "--tasks", "long_horizon", "--rows", "baseline"]))
    assert not any("--mirror" in s.argv for s in plain)
