"""Teacher-forced navigator training: masked CE, AdamW, validation, checkpoints, resume.

``train(cfg, data_dir, out_dir, iterations=..., batch_size=..., seed=...)``:

- reads ``data_dir`` (Go2-Matterport folders), trains a WordPiece vocab on the training
  instructions into ``out_dir/vocab.txt`` (reused when present), encodes / pads every episode;
- splits 80/20 by episode (seeded), batches with a seeded permutation per epoch;
- one jitted step: vmap(navigator.apply) over the batch with dropout keys
  ``fold_in(rng, iteration)``, masked cross-entropy, ``optim.update``;
- every ``val_every`` iterations (and at the end) the validation loss / accuracy; the best
  by validation loss is saved under the tag ``best``;
- every ``ckpt_every`` iterations (and at the end) ``checkpoint.save`` with the rng key and the
  batcher position in ``extra``; a later call with the same ``out_dir`` resumes from
  ``checkpoint.latest`` and continues bit-exactly (log lines after that step are dropped);
- ``out_dir/log.jsonl`` (one JSON object per training / validation record),
  ``out_dir/config.json``, ``out_dir/loss.png``, ``out_dir/confusion.json`` (final validation
  confusion matrix ``[true][predicted]`` and per-action accuracy).

Returns a dict with ``params``, ``opt_state``, ``history`` (train records) and ``val``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.data.go2_matterport import ACTION_STRINGS, read_dataset
from vln_jax.model import navigator
from vln_jax.model.navigator import NavigatorConfig
from vln_jax.model.nn import decay_mask
from vln_jax.model.tokenizer import Tokenizer, train_vocab
from vln_jax.train import checkpoint, optim
from vln_jax.train import data as data_mod
from vln_jax.train.config import OptimConfig
from vln_jax.train.losses import masked_cross_entropy

LOG_FILE = "log.jsonl"


def _batch_logits(params, b, cfg: NavigatorConfig, key, deterministic: bool):
    n = b["ids"].shape[0]
    keys = jax.random.split(key, n)

    def one(ids, m, rgb, depth, k):
        return navigator.apply(params, ids, m, rgb, depth, cfg, deterministic=deterministic,
                               key=None if deterministic else k).logits

    return jax.vmap(one)(b["ids"], b["lang_mask"], b["rgb"], b["depth"], keys)  # [B, T, A]


@functools.partial(jax.jit, static_argnames=("cfg", "ocfg"))
def train_step(params, opt_state, b, key, cfg: NavigatorConfig, ocfg: OptimConfig):
    def loss_fn(p):
        logits = _batch_logits(p, b, cfg, key, deterministic=False)
        out = masked_cross_entropy(logits, b["actions"], b["valid"])
        return out["loss"], out

    (_, out), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    params, opt_state, stats = optim.update(grads, opt_state, params, ocfg, decay_mask(params))
    return params, opt_state, {"loss": out["loss"], "accuracy": out["accuracy"], **stats}


@functools.partial(jax.jit, static_argnames=("cfg",))
def eval_step(params, b, cfg: NavigatorConfig):
    logits = _batch_logits(params, b, cfg, jax.random.key(0), deterministic=True)
    out = masked_cross_entropy(logits, b["actions"], b["valid"])
    return {k: out[k] for k in ("ce_sum", "n_valid", "n_correct", "confusion")}


def evaluate(params, arrays: data_mod.EpisodeArrays, batch_size: int, cfg: NavigatorConfig) -> dict:
    a = cfg.num_actions
    ce, nv, nc, conf = 0.0, 0, 0, np.zeros((a, a), np.int64)
    for idx, real in data_mod.eval_batches(len(arrays), batch_size):
        b = arrays.batch(idx)
        b["valid"] = b["valid"] & real[:, None]  # padding episodes count nowhere
        o = jax.device_get(eval_step(params, b, cfg))
        ce += float(o["ce_sum"])
        nv += int(o["n_valid"])
        nc += int(o["n_correct"])
        conf += np.asarray(o["confusion"], np.int64)
    rows = conf.sum(axis=1)
    return {
        "loss": ce / max(nv, 1),
        "accuracy": nc / max(nv, 1),
        "n_valid": nv,
        "confusion": conf.tolist(),
        "per_action_accuracy": [float(conf[i, i] / rows[i]) if rows[i] else 0.0 for i in range(a)],
    }


def _read_log(path: str, upto: int | None) -> list[dict]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        recs = [json.loads(ln) for ln in f if ln.strip()]
    return [r for r in recs if upto is None or r["iter"] <= upto]


def _write_log(path: str, recs: list[dict]) -> None:
    with open(path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in recs)


def _plot(path: str, recs: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = [r for r in recs if r["kind"] == "train"]
    va = [r for r in recs if r["kind"] == "val"]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["iter"] for r in tr], [r["loss"] for r in tr], label="train")
    if va:
        ax.plot([r["iter"] for r in va], [r["loss"] for r in va], "o-", label="val")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cross-entropy")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(
    cfg: NavigatorConfig,
    data_dir: str,
    out_dir: str,
    *,
    iterations: int,
    batch_size: int,
    val_every: int = 100,
    ckpt_every: int = 100,
    seed: int = 0,
    progress: bool = True,
    optim_cfg: OptimConfig | None = None,
    t_max: int | None = None,
) -> dict[str, Any]:
    ocfg = OptimConfig() if optim_cfg is None else optim_cfg
    os.makedirs(out_dir, exist_ok=True)
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    log_path = os.path.join(out_dir, LOG_FILE)

    episodes, errors = read_dataset(data_dir)
    for e in errors:
        print(f"skipped episode: {e}")
    train_idx, val_idx = data_mod.split(len(episodes), seed)
    vocab_path = os.path.join(out_dir, "vocab.txt")
    if not os.path.exists(vocab_path):
        train_vocab([episodes[i].instruction for i in train_idx], cfg.language.vocab_size, vocab_path)
    tok = Tokenizer.from_vocab(vocab_path)
    if tok.vocab_size > cfg.language.vocab_size:
        raise ValueError(f"vocab {vocab_path} has {tok.vocab_size} ids > {cfg.language.vocab_size}")
    arrays = data_mod.encode_episodes(episodes, tok, cfg.vision, cfg.language.max_len, t_max)
    tr_arr, va_arr = arrays.take(train_idx), arrays.take(val_idx)

    run_cfg = {
        "navigator": dataclasses.asdict(cfg),
        "optim": dataclasses.asdict(ocfg),
        "train": {"data_dir": os.path.abspath(data_dir), "iterations": iterations,
                  "batch_size": batch_size, "val_every": val_every, "ckpt_every": ckpt_every,
                  "seed": seed, "t_max": int(arrays.rgb.shape[1]),
                  "n_train": len(tr_arr), "n_val": len(va_arr)},
    }
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(run_cfg, f, indent=2, sort_keys=True)

    init_key, rng = jax.random.split(jax.random.key(seed))
    params = navigator.init(init_key, cfg)
    opt_state = optim.init(params, ocfg)
    start, best = 0, float("inf")
    batcher = data_mod.Batcher(len(tr_arr), batch_size, seed)
    path = checkpoint.latest(ckpt_dir) if os.path.isdir(ckpt_dir) else None
    if path is not None:
        params, opt_state, saved_cfg, extra = checkpoint.load(path, params, opt_state)
        checkpoint.check_config(saved_cfg, run_cfg, keys=("navigator",))
        rng = jax.random.wrap_key_data(jnp.asarray(extra["rng"]))
        batcher = data_mod.Batcher(len(tr_arr), batch_size, seed, extra["epoch"], extra["position"])
        start, best = int(extra["iteration"]), float(extra["best_val_loss"])
        print(f"resumed from {path} at iteration {start}")
    recs = _read_log(log_path, start if path is not None else 0)
    _write_log(log_path, recs)

    def save(it: int, tag: str | None = None) -> None:
        extra = {"rng": np.asarray(jax.random.key_data(rng)), "iteration": it,
                 "best_val_loss": best, **batcher.state()}
        checkpoint.save(ckpt_dir, it, params, opt_state, run_cfg, extra, tag=tag)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=iterations, initial=start, desc="train", dynamic_ncols=True)
    val = None
    with open(log_path, "a") as logf:
        for it in range(start + 1, iterations + 1):
            t0 = time.perf_counter()
            b = tr_arr.batch(batcher.next())
            params, opt_state, st = train_step(params, opt_state, b, jax.random.fold_in(rng, it),
                                               cfg, ocfg)
            st = {k: float(v) for k, v in jax.device_get(st).items()}
            sps = batch_size / (time.perf_counter() - t0)
            rec = {"kind": "train", "iter": it, **st, "samples_per_s": sps}
            recs.append(rec)
            logf.write(json.dumps(rec) + "\n")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{st['loss']:.4f}", acc=f"{st['accuracy']:.3f}",
                                sps=f"{sps:.1f}")
            if it % val_every == 0 or it == iterations:
                val = evaluate(params, va_arr, batch_size, cfg)
                vrec = {"kind": "val", "iter": it, "loss": val["loss"], "accuracy": val["accuracy"]}
                recs.append(vrec)
                logf.write(json.dumps(vrec) + "\n")
                if val["loss"] < best:
                    best = val["loss"]
                    save(it, tag="best")
            if it % ckpt_every == 0 or it == iterations:
                logf.flush()
                save(it)
    if bar is not None:
        bar.close()

    if val is None:
        val = evaluate(params, va_arr, batch_size, cfg)
    names = list(ACTION_STRINGS) + ["Stop"] * (cfg.num_actions - len(ACTION_STRINGS))
    with open(os.path.join(out_dir, "confusion.json"), "w") as f:
        json.dump({"actions": names[:cfg.num_actions], "confusion_true_by_pred": val["confusion"],
                   "per_action_accuracy": val["per_action_accuracy"], "accuracy": val["accuracy"],
                   "loss": val["loss"], "iteration": iterations}, f, indent=2)
    _plot(os.path.join(out_dir, "loss.png"), recs)
    return {"params": params, "opt_state": opt_state,
            "history": [r for r in recs if r["kind"] == "train"], "val": val}
