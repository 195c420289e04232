"""Per-action loss weights (``OptimConfig.class_weights``, ``--class-weights``): checked and named,
handed to the teacher-forced and DAgger losses, carried from a DAgger ``--init`` checkpoint, and
passed by the ablation to its training steps only. The weighted loss itself is tested against
PyTorch in test_losses.py."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import pytest

from experiments import ablation as A
from tests.helpers import assert_training_steps_get
from vln_jax.config import ConfigError
from vln_jax.model import navigator
from vln_jax.train import dagger as D
from vln_jax.train import loop, optim
from vln_jax.train.config import OptimConfig, parse_class_weights


@pytest.mark.parametrize("weights", [(1.0, 1.0, -1.0), (0.0, 0.0, 0.0), (1.0, 1.0), (1.0,) * 5,
                                     (1.0, float("nan"), 1.0), [1.0, -1.0, 1.0], (1.0, True, 1.0), "1,1,1"])
def test_bad_weights_name_the_field(weights):
    with pytest.raises(ConfigError, match=r"optim\.class_weights=.*must be 3 or 4 finite numbers >= 0"):
        OptimConfig(class_weights=weights)


def test_a_list_from_a_json_config_becomes_a_tuple():
    cfg = OptimConfig(class_weights=[1, 1, 1, 10])
    assert cfg.class_weights == (1, 1, 1, 10) and hash(cfg) == hash(OptimConfig(class_weights=(1, 1, 1, 10)))


def test_parse_checks_format_and_count():
    assert parse_class_weights("1,1,1,10", "--class-weights") == (1.0, 1.0, 1.0, 10.0)
    assert parse_class_weights("0.5,1,2", "--class-weights", 3) == (0.5, 1.0, 2.0)
    with pytest.raises(ConfigError, match=r"--class-weights='1,x': must be comma-separated numbers"):
        parse_class_weights("1,x", "--class-weights")
    with pytest.raises(ConfigError, match=r"--class-weights=1,1,1: must be 4 finite numbers"):
        parse_class_weights("1,1,1", "--class-weights", 4)


def _shapes(num_actions: int, t: int = 3, b: int = 2):
    """Abstract params, optimiser state and a [b, t] training batch of the small navigator."""
    cfg = dataclasses.replace(navigator.preset("small"), num_actions=num_actions)
    params = jax.eval_shape(lambda k: navigator.init(k, cfg), jax.random.key(0))
    vc, n = cfg.vision, cfg.language.max_len
    sds = jax.ShapeDtypeStruct
    batch = {"ids": sds((b, n), jnp.int32), "lang_mask": sds((b, n), bool),
             "rgb": sds((b, t, vc.image_height, vc.image_width, 3), jnp.float32),
             "depth": sds((b, t, vc.depth_height, vc.depth_width, 1), jnp.float32),
             "actions": sds((b, t), jnp.int32), "valid": sds((b, t), bool)}
    return cfg, params, batch


@pytest.mark.parametrize("module, step", [(loop, "train_step"), (D, "train_on_batch")])
def test_the_training_losses_get_the_configured_weights(module, step, monkeypatch):
    """Traced (no compile): the loss each training step builds receives the config's weights."""
    seen, asked = [], []
    real, real_array = module.masked_cross_entropy, module.class_weight_array

    def spy(logits, targets, mask, class_weights=None):  # noqa: ANN001, ANN202
        seen.append(None if class_weights is None else tuple(class_weights.shape))
        return real(logits, targets, mask, class_weights)

    def spy_array(weights):  # noqa: ANN001, ANN202
        asked.append(weights)
        return real_array(weights)

    monkeypatch.setattr(module, "class_weight_array", spy_array)
    monkeypatch.setattr(module, "masked_cross_entropy", spy)
    cfg, params, batch = _shapes(4)
    for weights in [None, (1.0, 1.0, 1.0, 10.0)]:
        ocfg = OptimConfig(lr=1e-3, class_weights=weights)
        opt = jax.eval_shape(lambda p, o=ocfg: optim.init(p, o), params)
        fn = getattr(module, step)
        fn = functools.partial(getattr(fn, "__wrapped__", fn), cfg=cfg, ocfg=ocfg) if step == "train_step" \
            else functools.partial(fn, ncfg=cfg, ocfg=ocfg)
        jax.eval_shape(fn, params, opt, batch, jax.random.key(1))
    assert seen == [None, (4,)] and asked == [None, (1.0, 1.0, 1.0, 10.0)], (seen, asked)


def test_loop_refuses_weights_of_another_action_count(tmp_path):
    cfg = dataclasses.replace(navigator.preset("small"), num_actions=4)
    with pytest.raises(ConfigError, match=r"optim\.class_weights=\(1\.0, 1\.0, 1\.0\): must be 4 finite"):
        loop.train(cfg, str(tmp_path / "no_data"), str(tmp_path / "run"), iterations=1, batch_size=2,
                   optim_cfg=OptimConfig(class_weights=(1.0, 1.0, 1.0)), progress=False)


def test_dagger_init_takes_the_checkpoints_weights(monkeypatch):
    configs = {"old": {"optim": {"lr": 3e-4}}, "weighted": {"optim": {"lr": 3e-4, "class_weights": [1, 1, 1, 10]}}}
    monkeypatch.setattr(loop.checkpoint, "read_config", lambda path: configs[path])
    assert loop.checkpoint_class_weights("old") is None
    assert loop.checkpoint_class_weights("weighted") == (1.0, 1.0, 1.0, 10.0)


def test_runners_refuse_bad_weights_before_any_work(tmp_path, capsys):
    from experiments import train_dagger, train_navigator

    out = tmp_path / "run"
    # no dataset folder: a navigator of 3 actions; the count is named before the data is looked at
    assert train_navigator.main(["--data", str(tmp_path / "nope"), "--out", str(out),
                                 "--class-weights", "1,1,1,10"]) == 2
    assert "--class-weights=1,1,1,10: must be 3 finite numbers" in capsys.readouterr().err
    assert train_dagger.main(["--data", str(tmp_path / "nope"), "--out", str(out), "--class-weights", "a,b"]) == 2
    assert "--class-weights='a,b': must be comma-separated numbers" in capsys.readouterr().err
    assert not out.exists()


def test_ablation_passes_the_weights_to_its_training_steps_only(tmp_path):
    st = {s.name: s for s in A.plan(A.parse(["--out", str(tmp_path), "--tasks", "long_horizon", "--rows",
                                             "dagger,topological", "--class-weights", "1,1,1,10"]))}
    assert_training_steps_get(st, "--class-weights", "1,1,1,10")
    for argv, msg in [(["--tasks", "r2r,long_horizon", "--class-weights", "1,1,1,10"], "run the tasks separately"),
                      (["--tasks", "r2r", "--class-weights", "1,1,1,10"], "must be 3 finite numbers")]:
        with pytest.raises(SystemExit, match=msg):
            A.parse(["--out", str(tmp_path), *argv])


def test_a_checkpoint_resumes_only_with_its_weights():
    """The weights are part of the run settings a resume must share (``train.class_weights``); a
    checkpoint from before they were recorded counts as unweighted."""
    from vln_jax.train.checkpoint import CheckpointError

    run = {"data_dir": "/d", "batch_size": 16, "seed": 0, "t_buckets": 1, "matmul_precision": None,
           "language_init": None, "class_weights": [1.0, 1.0, 1.0, 10.0]}
    loop.check_resume(run, dict(run), "ckpt")
    with pytest.raises(CheckpointError, match=r"class_weights: checkpoint \[1.0, 1.0, 1.0, 10.0\], now None"):
        loop.check_resume(run, {**run, "class_weights": None}, "ckpt")
    old = {k: v for k, v in run.items() if k != "class_weights"}
    loop.check_resume(old, {**run, "class_weights": None}, "ckpt")
    with pytest.raises(CheckpointError, match="class_weights: checkpoint None"):
        loop.check_resume(old, run, "ckpt")


def test_dagger_checkpoints_from_before_the_weights_resume_as_unweighted():
    """A DAgger checkpoint whose config has no ``optim.class_weights`` (written before session 42)
    resumes an unweighted run and refuses a weighted one."""
    from vln_jax.train.checkpoint import CheckpointError

    old = {"optim": {"lr": 3e-4}, "dagger": {"iterations": 10}}
    D.check_resume_config(old, {"optim": {"lr": 3e-4, "class_weights": None}, "dagger": {"iterations": 10}}, "ck")
    with pytest.raises(CheckpointError, match="class_weights"):
        D.check_resume_config(old, {"optim": {"lr": 3e-4, "class_weights": (1.0, 1.0, 1.0, 10.0)},
                                    "dagger": {"iterations": 10}}, "ck")
