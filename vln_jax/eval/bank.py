"""The long-term memory bank of a memory navigator (MGDM), built from its training episodes.

A checkpoint trained with ``navigator.memory`` ``short_long`` or ``combined`` blends, at
evaluation, the actions of the training observations most similar to the current one into its
logits (:mod:`vln_jax.model.memory`). The bank holds the checkpoint's own visual tokens of those
observations (its ResNet / depth CNN / projection; they change with the weights, so the bank is
built per checkpoint, here) and the expert's action at each.

:func:`bank_from_dataset` re-renders the frames of a native dataset's episodes (the training
data; only episodes in the checkpoint's training houses when those are known), preprocesses
them with the checkpoint's vision config (its depth normalisation), runs
:func:`navigator.episode_features` (visual tokens, one episode per jitted call, one compile)
and keeps ``capacity`` evenly spaced valid steps (:func:`memory.build_bank`). Frames are
rendered ``chunk`` episodes at a time from one frame source over all the bank's houses (one
render compile), so host memory holds only that many episodes' preprocessed frames.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from vln_jax import precision
from vln_jax.model import memory, navigator
from vln_jax.model.navigator import NavigatorConfig
from vln_jax.model.tokenizer import Tokenizer


class BankError(ValueError):
    """A bank that cannot be built from the given data (named in the message)."""


def bank_episodes(ds: Any, train_seeds: list[int] | None, episodes: int,
                  eval_seeds: list[int] | None = None) -> tuple[list[Any], list[str]]:
    """The episodes of the bank: ``ds``'s (a :class:`shard_data.NativeDataset`) in the
    training houses ``train_seeds`` (all of them when None, with a note), the first
    ``episodes`` of those. Raises :class:`BankError` when none is left, or when a bank house is
    one of ``eval_seeds`` (an unseen-house evaluation must not retrieve its own houses)."""
    notes: list[str] = []
    eps = list(ds.episodes)
    if train_seeds is None:
        notes.append(f"bank: the checkpoint records no training houses; the bank takes the first "
                     f"{episodes} episodes of {ds.root} as they come")
    else:
        keep = set(int(s) for s in train_seeds)
        eps = [e for e in eps if int(e.fields["house_seed"]) in keep]
        if not eps:
            raise BankError(f"--bank {ds.root}: none of its {len(ds.episodes)} episodes is in the checkpoint's "
                            f"{len(keep)} training houses (pass the dataset the checkpoint was trained on)")
    eps = eps[:episodes]
    if eval_seeds is not None:
        leak = sorted({int(e.fields["house_seed"]) for e in eps} & set(int(s) for s in eval_seeds))
        if leak:
            raise BankError(f"--bank {ds.root}: {len(leak)} of its houses are evaluation houses (seeds "
                            f"{leak[:8]}); the bank must come from the training data")
    return eps, notes


def bank_from_dataset(params: Any, ncfg: NavigatorConfig, tok: Tokenizer, data_dir: str, *,
                      train_seeds: list[int] | None = None, eval_seeds: list[int] | None = None,
                      episodes: int = 256, capacity: int = 4096, chunk: int = 32,
                      render_batch: int = 256,
                      matmul_precision: str | None = None) -> tuple[memory.Bank, dict[str, Any]]:
    """``(bank, info)``: the long-term memory of the checkpoint ``params`` / ``ncfg`` from the
    native dataset ``data_dir`` (see the module docstring). ``info`` records the source, the
    episode / step counts and the kept size, for the evaluation report. ``matmul_precision``
    (``vln_jax.precision``): the navigator's feature pass only, as the evaluation rollout's
    query tokens (frames are re-rendered at the process default)."""
    from vln_jax.data.shards import DatasetError
    from vln_jax.train import shard_data

    if not ncfg.uses_short:
        raise BankError(f"--bank: the checkpoint's navigator.memory={ncfg.memory!r} has no long-term memory "
                        f"(a bank needs 'short_long' or 'combined')")
    try:
        ds = shard_data.load_native(data_dir)
        shard_data.check_num_actions(ncfg.num_actions, ds)
    except (DatasetError, ValueError) as e:
        raise BankError(f"--bank {data_dir}: {e}") from None
    eps, notes = bank_episodes(ds, train_seeds, episodes, eval_seeds)
    t_max = max(shard_data.fed_rows(e) for e in eps)
    feats, acts, valid = [], [], []
    features = precision.scoped(navigator.episode_features, matmul_precision)
    render_s = features_s = 0.0  # re-rendering + preprocessing, and the visual-token pass (incl. compiles)
    # one frame source for all the bank's episodes (poses only; frames rendered per chunk): every
    # house is generated once and stacked once, so one render program serves every chunk (a
    # source per chunk regenerated its houses and compiled a render per distinct house count)
    t0 = time.perf_counter()
    arr = shard_data.encode_native(dataclasses.replace(ds, episodes=eps), tok, ncfg.vision,
                                   ncfg.language.max_len, ncfg.num_actions, t_max,
                                   render_batch=render_batch, frames="rerender")
    render_s += time.perf_counter() - t0
    for i in range(0, len(eps), chunk):
        idx = np.arange(i, min(i + chunk, len(eps)))
        t0 = time.perf_counter()
        b = arr.batch(idx)  # rgb [chunk, T, h, w, 3], depth [chunk, T, dh, dw, 1]
        t1 = time.perf_counter()
        feats.append(features(params, b["rgb"], b["depth"], ncfg))  # [chunk, T, H]
        render_s += t1 - t0
        features_s += time.perf_counter() - t1
        acts.append(arr.actions[idx])
        valid.append(arr.valid[idx])
    f = np.concatenate(feats)  # [E, T, H]
    a, v = np.concatenate(acts), np.concatenate(valid)  # [E, T]
    bank = memory.build_bank(f, a, v, capacity, ncfg.num_actions)
    info = {"data": data_dir, "episodes": len(eps), "steps": int(v.sum()), "capacity": int(capacity),
            "kept": int(np.asarray(bank.valid).sum()), "topk": ncfg.memory_cfg.long_topk,
            "weight": ncfg.memory_cfg.long_weight, "render_s": render_s, "features_s": features_s,
            "notes": notes}
    return bank, info
