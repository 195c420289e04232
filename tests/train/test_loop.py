"""Navigator training loop: artefacts, and resume == uninterrupted run (CPU, small preset)."""

import json
import os
import shutil

import jax
import numpy as np
import pytest

from vln_jax.data.go2_matterport import ACTION_STRINGS, write_episode
from vln_jax.model.navigator import preset
from vln_jax.model.vision_config import vision_preset
from vln_jax.train import data as data_mod
from vln_jax.train.config import OptimConfig
from vln_jax.train.loop import checkpoint_lr, train

WORDS = ["walk", "forward", "turn", "left", "right", "stop", "at", "the", "door", "table"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("go2"))
    vc = vision_preset("small")
    h, w = vc.image_height, vc.image_width
    assert (h, w) == (64, 64)
    rng = np.random.default_rng(0)
    for e in range(6):
        t = int(rng.integers(3, 6))
        acts = [ACTION_STRINGS[int(a)] for a in rng.integers(0, 3, t)]
        rgbs = rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8)
        depths = rng.uniform(0.2, 5.0, (t, h, w)).astype(np.float32)
        instr = " ".join(rng.choice(WORDS, 6))
        write_episode(os.path.join(root, f"ep_{e}"), instr, acts, rgbs, depths)
    return root


def test_split_and_batcher():
    tr, va = data_mod.split(6, seed=0)
    assert len(tr) == 5 and len(va) == 1 and not set(tr) & set(va)
    assert np.array_equal(data_mod.split(6, seed=0)[1], va)
    a = data_mod.Batcher(5, 2, seed=3)
    full = [a.next() for _ in range(5)]
    b = data_mod.Batcher(5, 2, seed=3)
    b.next(), b.next()
    c = data_mod.Batcher(5, 2, 3, **b.state())
    assert all(np.array_equal(x, y) for x, y in zip(full[2:], [c.next() for _ in range(3)]))
    assert a.epoch == 2  # 2 batches per epoch of 5 (tail dropped)


CFG = preset("small")
OCFG = OptimConfig(lr=1e-3)
KW = dict(batch_size=2, val_every=100, ckpt_every=2, seed=0, progress=False, optim_cfg=OCFG)


def test_resume_matches_uninterrupted(dataset, tmp_path):
    full_dir, part_dir = str(tmp_path / "full"), str(tmp_path / "part")
    # one vocab for both runs: the tokenizers trainer may order equal-frequency pieces
    # differently from run to run (a resumed run reuses its own out_dir/vocab.txt)
    from vln_jax.data.go2_matterport import read_dataset
    from vln_jax.model.tokenizer import train_vocab

    eps, _ = read_dataset(dataset)
    vocab = train_vocab([e.instruction for e in eps], CFG.language.vocab_size, str(tmp_path / "vocab.txt"))
    for d in (full_dir, part_dir):
        os.makedirs(d)
        shutil.copy(vocab, os.path.join(d, "vocab.txt"))
    full = train(CFG, dataset, full_dir, iterations=4, **KW)
    train(CFG, dataset, part_dir, iterations=2, **KW)  # "killed" after iteration 2's checkpoint
    resumed = train(CFG, dataset, part_dir, iterations=4, **KW)

    for a, b in zip(jax.tree.leaves(full["params"]), jax.tree.leaves(resumed["params"]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, rtol=0)
    lf = [r["loss"] for r in full["history"]]
    lr = [r["loss"] for r in resumed["history"]]
    assert [r["iter"] for r in resumed["history"]] == [1, 2, 3, 4]
    np.testing.assert_allclose(lf, lr, atol=1e-6, rtol=0)
    assert all(np.isfinite(lf))

    for d in (full_dir, part_dir):
        for f in ("config.json", "log.jsonl", "loss.png", "confusion.json", "vocab.txt"):
            assert os.path.getsize(os.path.join(d, f)) > 0, f
        ck = sorted(os.listdir(os.path.join(d, "checkpoints")))
        assert "best" in ck and "ckpt_00000004" in ck and "ckpt_00000002" in ck
    conf = json.load(open(os.path.join(full_dir, "confusion.json")))
    assert np.asarray(conf["confusion_true_by_pred"]).shape == (3, 3)
    assert len(conf["per_action_accuracy"]) == 3
    assert checkpoint_lr(os.path.join(full_dir, "checkpoints", "best")) == OCFG.lr  # DAgger --init's lr
    summ = conf["summary"]  # the majority-class floor beside the accuracy
    assert summ["accuracy"] == conf["accuracy"] and 0 < summ["majority_accuracy"] <= 1
    assert abs(sum(summ["predicted_share"].values()) - 1) < 1e-9
    with open(os.path.join(part_dir, "log.jsonl")) as f:
        logged = [json.loads(ln) for ln in f]
    np.testing.assert_allclose([r["loss"] for r in logged if r["kind"] == "train"], lf, atol=1e-6)
    # resuming with another batch size would not continue the same run: refused, field named
    from vln_jax.train.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match=r"batch_size: checkpoint 2, now 1"):
        train(CFG, dataset, part_dir, iterations=6, **{**KW, "batch_size": 1})


def test_sigterm_checkpoints_the_step_and_a_rerun_resumes(dataset, tmp_path, capsys, monkeypatch):
    """A real SIGTERM during step 2 (sent by the step itself): the step finishes and is
    checkpointed, TrainingStopped names it (exit code 143), the previous handler is back; the
    rerun resumes at step 3, every iteration logged exactly once."""
    import signal

    from vln_jax.train import loop
    from vln_jax.train.interrupt import TrainingStopped

    run = str(tmp_path / "term")
    calls, real_step = [], loop.train_step

    def step_that_gets_killed(*a, **k):  # noqa: ANN002, ANN003, ANN202
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # handled between bytecodes, mid-step
        return real_step(*a, **k)

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(loop, "train_step", step_that_gets_killed)
    with pytest.raises(TrainingStopped) as info:
        train(CFG, dataset, run, iterations=60, **{**KW, "ckpt_every": 1000})
    monkeypatch.undo()
    k = info.value.iteration
    assert k == 2 and len(calls) == 2 and info.value.exit_code == 128 + signal.SIGTERM
    assert info.value.checkpoint.endswith("ckpt_00000002") and os.path.isdir(info.value.checkpoint)
    assert "stopped by SIGTERM after iteration 2" in str(info.value)
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is gone again
    out = capsys.readouterr().out
    assert "train 1/60: loss" in out and "includes its compile" in out and "data ready in" in out

    resumed = train(CFG, dataset, run, iterations=4, **KW)
    assert [r["iter"] for r in resumed["history"]] == [1, 2, 3, 4]
    with open(os.path.join(run, "log.jsonl")) as f:
        logged = [json.loads(ln)["iter"] for ln in f if '"kind": "train"' in ln]
    assert logged == [1, 2, 3, 4]  # none lost, none twice
    assert f"resumed from {info.value.checkpoint} at iteration 2" in capsys.readouterr().out


def test_house_split_action_plot_and_refused_checkpoints(dataset, tmp_path):
    import dataclasses

    from vln_jax.model.tokenizer import train_vocab
    from vln_jax.train.checkpoint import CheckpointError
    from vln_jax.train.loop import load_navigator

    run = str(tmp_path / "house")
    for k in range(6):  # no scene ids yet: the house split says so
        p = os.path.join(dataset, f"ep_{k}", "scene.txt")
        if os.path.exists(p):
            os.remove(p)
    with pytest.raises(ValueError, match="6 of 6 episode folders carry none"):
        train(CFG, dataset, run, iterations=1, split="house", **KW)
    houses = ["house_1", "house_1", "house_2", "house_2", "house_3", "house_3"]
    for k, h in enumerate(houses):
        with open(os.path.join(dataset, f"ep_{k}", "scene.txt"), "w") as f:
            f.write(h + "\n")
    with pytest.raises(ValueError, match="split='hosue'"):
        train(CFG, dataset, run, iterations=1, split="hosue", **KW)
    out = train(CFG, dataset, run, iterations=2, split="house", **KW)
    cfg_json = json.load(open(os.path.join(run, "config.json")))
    t = cfg_json["train"]
    assert t["split"] == "house" and t["houses_train_val"] == [2, 1]
    assert (t["n_train"], t["n_val"]) == (4, 2) and t["n_truncated_instructions"] == 0
    assert cfg_json["vocab"]["size"] > 5 and len(cfg_json["vocab"]["sha256"]) == 64
    wd = cfg_json["weight_decay_counts"]  # kernels / tables decayed; biases, LayerNorm not
    assert wd["decayed"] > wd["not_decayed"] > 0 and wd["not_decayed_tensors"] > 0
    conf = json.load(open(os.path.join(run, "confusion.json")))
    counts = conf["action_counts"]
    assert sum(counts["val"]) == out["val"]["n_valid"] and len(counts["train"]) == 3
    assert os.path.getsize(os.path.join(run, "actions.png")) > 0
    assert os.path.getsize(os.path.join(run, "loss.png")) > 0

    # resume with another navigator config (another preset): refused, the field named
    other = dataclasses.replace(CFG, lxrt_layers=1)
    with pytest.raises(CheckpointError, match=r"navigator.lxrt_layers: saved 2, current 1"):
        train(other, dataset, run, iterations=3, split="house", **KW)
    # resume with another precision: refused too (a resumed run continues exactly)
    with pytest.raises(CheckpointError, match="navigator.compute_dtype: saved 'float32', current 'bfloat16'"):
        train(dataclasses.replace(CFG, compute_dtype="bfloat16"), dataset, run, iterations=3,
              split="house", **KW)
    # resume with another vocab in the run folder: refused, sizes and hashes named
    good_vocab = str(tmp_path / "good_vocab.txt")
    shutil.copy(os.path.join(run, "vocab.txt"), good_vocab)
    bad_vocab = str(train_vocab(["a completely different corpus of words"], 100,
                                tmp_path / "bad_vocab.txt"))
    shutil.copy(bad_vocab, os.path.join(run, "vocab.txt"))
    with pytest.raises(CheckpointError, match=r"the vocab does not match the checkpoint's: "
                                              r"checkpoint vocab has \d+ ids \(sha256 "):
        train(CFG, dataset, run, iterations=3, split="house", **KW)

    # loading for evaluation: the same checks; precision may differ
    ckpt = os.path.join(run, "checkpoints", "ckpt_00000002")
    params, tok = load_navigator(ckpt, dataclasses.replace(CFG, compute_dtype="bfloat16"), good_vocab)
    for a, b in zip(jax.tree.leaves(out["params"]), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert tok.vocab_size == cfg_json["vocab"]["size"]
    with pytest.raises(CheckpointError, match="the vocab does not match"):
        load_navigator(ckpt, CFG, bad_vocab)
    with pytest.raises(CheckpointError, match=r"navigator.language.hidden_size: saved 64, current 768"):
        load_navigator(ckpt, preset("paper"), good_vocab)


def test_cli_and_make_target(dataset, tmp_path, capsys):
    import subprocess

    from experiments import train_navigator

    run = str(tmp_path / "cli")
    assert train_navigator.main(["--data", dataset, "--out", run, "--iterations", "1",
                                 "--batch-size", "2", "--lr", "1e-3", "--no-progress",
                                 "--ckpt-every", "2", "--val-every", "100", "--val-fraction", "0.5"]) == 0
    cfg = json.load(open(os.path.join(run, "config.json")))
    assert cfg["train"]["split"] == "episode" and cfg["navigator"]["compute_dtype"] == "float32"
    n = cfg["train"]["n_train"] + cfg["train"]["n_val"]
    assert cfg["train"]["val_fraction"] == 0.5 and cfg["train"]["n_val"] == min(n - 1, max(1, round(0.5 * n)))
    for bad in ("0", "1", "-0.1"):  # named, before any data loads
        with pytest.raises(SystemExit) as e:
            train_navigator.main(["--data", dataset, "--out", run, "--iterations", "1", "--val-fraction", bad])
        assert e.value.code == 2 and f"--val-fraction {float(bad)}: must be in (0, 1)" in capsys.readouterr().err
    assert cfg["train"]["devices"] == jax.device_count()
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    dry = subprocess.run(["make", "-n", "navigator", f"DATA={dataset}", f"NAV_OUT={run}"],
                         cwd=root, capture_output=True, text=True)
    assert dry.returncode == 0, dry.stderr
    assert f"-m experiments.train_navigator --data {dataset} --out {run} --preset small" in dry.stdout
    no_data = subprocess.run(["make", "-n", "navigator"], cwd=root, capture_output=True, text=True)
    assert "set DATA=" in no_data.stdout + no_data.stderr


def test_matmul_precision_is_scoped_named_and_part_of_resume(tmp_path):
    """``train(matmul_precision=...)`` (session 24: TF32 for the H100 training call) sets JAX's
    precision for the steps only, names a bad value before any data loads, and a checkpoint
    trained at one precision does not resume at another."""
    from vln_jax.train import checkpoint
    from vln_jax.train.loop import check_resume, matmul_precision_scope

    before = jax.config.jax_default_matmul_precision
    with matmul_precision_scope("tensorfloat32")():
        assert jax.config.jax_default_matmul_precision == "tensorfloat32"
    assert jax.config.jax_default_matmul_precision == before
    with matmul_precision_scope(None)():
        assert jax.config.jax_default_matmul_precision == before
    with pytest.raises(ValueError, match=r"matmul_precision='tf32': accepted values are \['highest'"):
        train(preset("small"), str(tmp_path / "no_data"), str(tmp_path / "run"), iterations=1,
              batch_size=1, matmul_precision="tf32")
    run = {"data_dir": "/d", "batch_size": 16, "seed": 0, "t_buckets": 1,
           "matmul_precision": "tensorfloat32"}
    check_resume(run, dict(run), "ckpt")
    with pytest.raises(checkpoint.CheckpointError, match="matmul_precision: checkpoint 'tensorfloat32', now None"):
        check_resume(run, {**run, "matmul_precision": None}, "ckpt")
    old = {k: v for k, v in run.items() if k != "matmul_precision"}  # written before session 24
    check_resume(old, {**run, "matmul_precision": None}, "ckpt")


def test_train_runs_its_steps_at_the_asked_precision(dataset, tmp_path, monkeypatch):
    """The train and validation steps run under ``matmul_precision`` whatever the caller's
    precision is; the run config records it, and resuming that run at the process default is
    refused. (The steps are asked for "highest" inside a "tensorfloat32" caller: the same
    programs as this file's other runs, so nothing new compiles.)"""
    from vln_jax.train import checkpoint, loop

    seen = []

    def spy(fn):
        def run(*a, **k):
            seen.append((fn.__name__, jax.config.jax_default_matmul_precision))
            return fn(*a, **k)
        return run

    monkeypatch.setattr(loop, "train_step", spy(loop.train_step))
    monkeypatch.setattr(loop, "eval_step", spy(loop.eval_step))
    out = str(tmp_path / "run")
    kw = {**KW, "ckpt_every": 1}
    with jax.default_matmul_precision("tensorfloat32"):
        train(CFG, dataset, out, iterations=1, matmul_precision="highest", **kw)
    assert {n for n, _ in seen} == {"train_step", "eval_step"}
    assert {p for _, p in seen} == {"highest"}
    with open(os.path.join(out, "config.json")) as f:
        run = json.load(f)["train"]
    assert run["matmul_precision"] == run["matmul_precision_effective"] == "highest"
    with pytest.raises(checkpoint.CheckpointError, match="matmul_precision: checkpoint 'highest'"):
        train(CFG, dataset, out, iterations=2, **kw)
