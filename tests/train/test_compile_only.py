"""``train_navigator --compile-only`` with ``--t-bucket-edges``: the programs it compiles into
JAX's persistent cache are the ones a later run with the same flags on *other* data loads
instead of compiling (``tools/gpu_r50k.sh`` compiles the 50k row's train steps on the committed
869 set while the 50k set is generated), the train / validation steps hold no dataset statistic,
and bad edges are refused by name."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from vln_jax.train import data as data_mod

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# run train_navigator's main in a fresh process and print the modules that hit / missed JAX's
# persistent cache (private hooks, as tests/conftest.py's profile uses them)
CHILD = """
import json, sys
from jax._src import compiler
seen = {"hit": [], "miss": []}
for kind in seen:
    orig = getattr(compiler, "log_persistent_cache_" + kind)
    def log(name, key, *a, _k=kind, _o=orig, **kw):
        seen[_k].append(str(name))
        return _o(name, key, *a, **kw)
    setattr(compiler, "log_persistent_cache_" + kind, log)
from experiments.train_navigator import main
rc = main(sys.argv[1:])
print("CACHE " + json.dumps(seen))
sys.exit(rc)
"""

def _folders(root, lengths, seed):  # noqa: ANN001, ANN202
    from vln_jax.data.go2_matterport import ACTION_STRINGS, write_episode

    rng = np.random.default_rng(seed)
    words = ["walk", "forward", "turn", "left", "right", "to", "the", "door"]
    for e, t in enumerate(lengths):
        write_episode(str(root / f"ep_{e}"), " ".join(rng.choice(words, 5)),
                      [ACTION_STRINGS[int(a)] for a in rng.integers(0, 3, t)],
                      rng.integers(0, 256, (t, 64, 64, 3), dtype=np.uint8),
                      rng.uniform(0.2, 5.0, (t, 64, 64)).astype(np.float32))
    return str(root)


def _run(tmp_path, data, out, *extra):  # noqa: ANN001, ANN202
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    flags = ["--data", data, "--out", str(tmp_path / out), "--preset", "small", "--batch-size", "2",
             "--iterations", "1", "--val-every", "1", "--t-max", "16", "--t-bucket-edges", "16",
             "--val-fraction", "0.25", "--no-progress", *extra]
    p = subprocess.run([sys.executable, "-c", CHILD, *flags], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    line = [x for x in p.stdout.splitlines() if x.startswith("CACHE ")][-1]
    return p.stdout, json.loads(line[len("CACHE "):])


def test_compile_only_programs_are_loaded_by_a_run_on_other_data(tmp_path):
    a = _folders(tmp_path / "a", [2, 3, 3, 4, 5, 6, 9, 12], seed=0)  # longest 12 < the edge 16
    b = _folders(tmp_path / "b", [3, 4, 4, 5, 7, 8, 11, 14, 15], seed=1)  # other episodes, lengths
    out, first = _run(tmp_path, a, "warm", "--compile-only")
    assert "compiled (nothing trained): train_step T=16" in out and "eval_step T=16" in out, out
    assert first["miss"].count("jit_train_step") == 1 and "jit_eval_step" in first["miss"], first
    log = tmp_path / "warm" / "log.jsonl"
    assert not log.exists() or log.read_text() == ""  # nothing trained
    ckpts = tmp_path / "warm" / "checkpoints"
    assert not ckpts.exists() or not os.listdir(ckpts)
    out, second = _run(tmp_path, b, "run")
    assert "val loss" in out, out
    # the train step (one bucket, padded to its edge: not to the data's longest, 15) and the
    # validation step came from the persistent cache
    assert second["hit"].count("jit_train_step") == 1 and "jit_eval_step" in second["hit"], second
    assert "jit_train_step" not in second["miss"] and "jit_eval_step" not in second["miss"], second
    cfg = json.load(open(tmp_path / "run" / "config.json"))["train"]
    assert cfg["bucket_edges"] == [16] and cfg["t_buckets"] == 1 and cfg["t_max"] == 16


def test_train_and_eval_steps_hold_no_depth_statistic():
    """The depth normalisation (a dataset statistic in the config) is applied by
    ``data.prepare_batch``; the train / validation steps lower to the same program with any."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from vln_jax.model.navigator import init, preset
    from vln_jax.train import optim
    from vln_jax.train.config import OptimConfig
    from vln_jax.train.loop import eval_step, train_step

    cfg = preset("small")
    other = dataclasses.replace(cfg, vision=cfg.vision.replace(depth_mean=2.75, depth_std=0.31))
    ocfg = OptimConfig(lr=1e-3)
    params = jax.eval_shape(lambda: init(jax.random.key(0), cfg))
    opt_state = jax.eval_shape(lambda p: optim.init(p, ocfg), params)
    vc, t, n = cfg.vision, 2, 1
    batch = {"ids": jnp.zeros((n, cfg.language.max_len), jnp.int32),
             "lang_mask": jnp.ones((n, cfg.language.max_len), bool),
             "rgb": jnp.zeros((n, t, vc.image_height, vc.image_width, 3)),
             "depth": jnp.zeros((n, t, vc.depth_height, vc.depth_width, 1)),
             "actions": jnp.zeros((n, t), jnp.int32), "valid": jnp.ones((n, t), bool)}
    key = jax.random.key(1)
    assert other.vision.depth_mean != cfg.vision.depth_mean
    hlo = [train_step.lower(params, opt_state, batch, key, c, ocfg).as_text() for c in (cfg, other)]
    assert hlo[0] == hlo[1]
    hlo = [eval_step.lower(params, batch, c).as_text() for c in (cfg, other)]
    assert hlo[0] == hlo[1]


def test_bad_bucket_edges_are_refused_by_name():
    assert data_mod.check_bucket_edges([8, 16], 12, 16) == [8, 16]
    for bad, match in [([16, 8], "strictly ascending"), ([0, 8], "strictly ascending"), ([], "1-64"),
                       ([8, 10], r"last edge must be in \[12 \(the longest training episode\), 16"),
                       ([8, 20], r"16 \(t_max\)"), (["a"], "list of integers"), ([2.5, 8], "list of integers")]:
        with pytest.raises(ValueError, match="t_bucket_edges="):
            data_mod.check_bucket_edges(bad, 12, 16)
        with pytest.raises(ValueError, match=match):
            data_mod.check_bucket_edges(bad, 12, 16)
