"""Native shard datasets (``vln_jax.data.shards``) -> :class:`~vln_jax.train.data.EpisodeArrays`.

A native episode with ``T`` actions has ``T + 1`` step rows: observation ``t`` is the one after
``t`` actions (row 0 the reset observation) and ``action[t]`` is the expert action taken *from*
observation ``t`` (``-1`` on the last row). The closed-loop evaluator feeds the navigator, at
decision ``t``, the observation at the current pose, i.e. before action ``t``. So the training
pairs are::

    inputs[t] = frame of observation t          (rows 0 .. T-1; the last row is never fed)
    labels[t] = ENV_TO_NAVIGATOR[action[t]]      (navigator index of the expert's env action)

Action ids: env (``vln_jax.nav.expert``) stop 0 / forward 1 / left 2 / right 3; navigator index
0 forward / 1 left / 2 right / 3 stop, the one mapping being
``vln_jax.eval.closed_loop.NAVIGATOR_TO_ENV`` (its inverse is :data:`ENV_TO_NAVIGATOR`). R2R
datasets train 3-action navigators, long-horizon ones (with stop) 4-action navigators
(:func:`check_num_actions`).

Frames are not stored: they are re-rendered on load (``vln_jax.data.rerender``) from the house
seed and the stored camera pose at the dataset's own camera / scene / geodesic config (so they
are bit-identical to the frames the generator saw), then preprocessed exactly as the evaluator
does (``resnet.preprocess`` / ``depth_cnn.preprocess_depth`` at the navigator's input size).

Tokens come from the shards (row 0 of ``tokens`` / ``token_mask``, the whole instruction) and
so use the dataset's ``vocab.txt``; when the navigator's ``max_len`` differs from the dataset's,
the instruction text is re-encoded with that same vocab.

Depth normalisation (:func:`depth_normalisation`): mean and std over every pixel of the fed
observations of the training split, from the per-frame ``depth_stats`` columns (min, max, mean,
mean of squares): ``mean = E[frame mean]``, ``std = sqrt(E[frame mean of squares] - mean^2)``
(every frame has the same pixel count).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vln_jax.data import shards as S
from vln_jax.eval.closed_loop import NAVIGATOR_TO_ENV
from vln_jax.model.tokenizer import Tokenizer
from vln_jax.model.vision_config import VisionConfig
from vln_jax.nav import expert
from vln_jax.train import data as data_mod

# env action id -> navigator index, the inverse of closed_loop.NAVIGATOR_TO_ENV:
# stop 0 -> 3, forward 1 -> 0, left 2 -> 1, right 3 -> 2
ENV_TO_NAVIGATOR: tuple[int, ...] = tuple(NAVIGATOR_TO_ENV.index(e) for e in range(len(NAVIGATOR_TO_ENV)))
# navigator index -> action name ("move forward", "turn left", "turn right", "stop")
NAVIGATOR_ACTION_NAMES: tuple[str, ...] = tuple(expert.ACTION_NAMES[e] for e in NAVIGATOR_TO_ENV)


def is_native(root: str) -> bool:
    """True when ``root`` is a native shard dataset (holds a ``manifest.json``)."""
    return os.path.isfile(S.manifest_path(root))


@dataclass
class NativeDataset:
    root: str
    config: object  # vln_jax.data.generate.DatasetConfig of manifest["config"]
    manifest: S.Manifest
    episodes: list[S.Episode]  # without images
    errors: list[str]  # one per unreadable shard (named); the others still load
    vocab_path: str  # <root>/vocab.txt

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def long_horizon(self) -> bool:
        return bool(self.config.long_horizon)

    @property
    def num_actions(self) -> int:
        """3 (forward / left / right) for R2R datasets, 4 (with stop) for long-horizon ones."""
        return 4 if self.long_horizon else 3

    @property
    def kind(self) -> str:
        return "long-horizon" if self.long_horizon else "R2R"

    def house_ids(self) -> list[str]:
        """``house_<seed>`` of every episode (the unseen-house split's scene ids)."""
        return [f"house_{int(e.fields['house_seed'])}" for e in self.episodes]


def load_native(root: str) -> NativeDataset:
    """Manifest, config and episodes (no images) of a native dataset folder. Raises
    ``DatasetError`` for a missing / invalid manifest, a missing vocab or one whose sha256 is
    not the manifest's, or a dataset without any readable episode."""
    from vln_jax.data.generate import config_from_dict

    m = S.load_manifest(root)
    vocab = os.path.join(root, S.VOCAB)
    if not os.path.isfile(vocab):
        raise S.DatasetError(f"{root}: no {S.VOCAB} (the vocab its instruction tokens use)")
    if S.sha256_file(vocab) != m.vocab_sha256:
        raise S.DatasetError(f"{vocab}: sha256 differs from the manifest's vocab_sha256 "
                             f"{m.vocab_sha256[:12]}... (the tokens were written with another vocab)")
    cfg = config_from_dict(m.config)
    eps, errors = S.load_dataset(root, images=False)
    if not eps:
        raise S.DatasetError(f"{root}: no readable episode ({len(errors)} bad shards: {errors[:3]})")
    return NativeDataset(root, cfg, m, eps, errors, vocab)


def check_num_actions(num_actions: int, ds: NativeDataset) -> None:
    """``ValueError`` naming both when the navigator's action count is not the dataset's."""
    if num_actions != ds.num_actions:
        want = ", ".join(NAVIGATOR_ACTION_NAMES[: ds.num_actions])
        raise ValueError(
            f"navigator num_actions={num_actions} but the dataset {ds.root} is {ds.kind} "
            f"(task.task={ds.config.task.task!r}), which needs num_actions={ds.num_actions} "
            f"({want}); set NavigatorConfig.num_actions={ds.num_actions} "
            f"(train_navigator --num-actions {ds.num_actions})")


def navigator_labels(env_actions: np.ndarray, num_actions: int, where: str = "") -> np.ndarray:
    """Env action ids ``[T]`` -> navigator indices ``[T]`` int32 (:data:`ENV_TO_NAVIGATOR`).

    ``ValueError`` naming ``where`` for an id outside 0..3 or one the navigator cannot output
    (stop with a 3-action navigator)."""
    a = np.asarray(env_actions).astype(np.int64)
    table = np.asarray(ENV_TO_NAVIGATOR, np.int64)  # [4] env id -> navigator index
    bad = (a < 0) | (a >= len(table))
    if np.any(bad):
        raise ValueError(f"{where}: env action ids {sorted(set(a[bad].tolist()))} outside 0..3 "
                         f"(stop 0, forward 1, left 2, right 3)")
    lab = table[a]
    if np.any(lab >= num_actions):
        names = sorted({expert.ACTION_NAMES[int(x)] for x in a[lab >= num_actions]})
        raise ValueError(f"{where}: expert actions {names} have no output in a {num_actions}-action "
                         f"navigator (indices: {list(NAVIGATOR_ACTION_NAMES[:num_actions])})")
    return lab.astype(np.int32)


def fed_rows(ep: S.Episode, t_max: int | None = None) -> int:
    """Observations of ``ep`` fed to the navigator: ``T`` (rows 0..T-1), capped at ``t_max``."""
    t = ep.num_actions
    return t if t_max is None else min(t, int(t_max))


def depth_normalisation(episodes: Sequence[S.Episode], t_max: int | None = None) -> dict[str, float]:
    """``{"mean", "std", "frames"}`` (metres) over every pixel of the fed observations (rows
    ``0..T-1``, capped at ``t_max``) of ``episodes``, from their ``depth_stats`` columns."""
    m, sq = [], []
    for e in episodes:
        t = fed_rows(e, t_max)
        st = np.asarray(e.steps["depth_stats"][:t], np.float64)  # [t, 4]
        if not np.all(np.isfinite(st)):
            raise ValueError(f"episode {e.index} ({e.shard}): non-finite depth_stats")
        m.append(st[:, 2])
        sq.append(st[:, 3])
    if not m:
        raise ValueError("depth_normalisation: no episodes")
    m, sq = np.concatenate(m), np.concatenate(sq)
    mean = float(np.mean(m))
    var = float(np.mean(sq)) - mean * mean
    std = float(np.sqrt(max(var, 0.0)))
    if not std > 1e-6:
        raise ValueError(f"depth_normalisation: the training depth has std {std:.3g} m over "
                         f"{len(m)} frames (constant depth); cannot standardise")
    return {"mean": mean, "std": std, "frames": int(len(m))}


def episode_tokens(ep: S.Episode, tok: Tokenizer, max_len: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(ids [max_len] int32, mask [max_len] bool, truncated)`` of the episode's instruction:
    the shard's tokens (row 0) when their length is ``max_len``, else the instruction text
    re-encoded with the dataset's vocab ``tok``."""
    ids, mask = ep.fields["tokens"][0], ep.fields["token_mask"][0].astype(bool)
    where = f"episode {ep.index} ({ep.shard})"
    if int(mask.sum()) < 3:  # [CLS] ... [SEP]
        raise ValueError(f"{where}: empty instruction tokens (token_mask row 0 has {int(mask.sum())} "
                         f"entries; the dataset was written without a tokenizer?)")
    if int(ids.max()) >= tok.vocab_size:
        raise ValueError(f"{where}: token id {int(ids.max())} >= the dataset vocab's {tok.vocab_size} ids")
    if ids.shape[0] == max_len:
        truncated = bool(mask.all()) and tok.encode(ep.instruction, max_len=max_len).truncated
        return ids.astype(np.int32), mask, truncated
    enc = tok.encode(ep.instruction, max_len=max_len)
    return enc.ids, enc.mask, bool(enc.truncated)


def encode_native(
    ds: NativeDataset,
    tokenizer: Tokenizer,
    vision: VisionConfig,
    max_len: int,
    num_actions: int,
    t_max: int | None = None,
    render_batch: int = 256,
    rows_per_group: int = 8192,
) -> data_mod.EpisodeArrays:
    """Every episode of ``ds`` -> padded, preprocessed arrays (see the module docstring).

    Frames are re-rendered in batches of ``render_batch`` cameras (one compile), ``rows_per_group``
    observations at a time (bounds the raw frames held at once), and preprocessed with
    ``vision`` (its depth_mean / depth_std)."""
    import jax

    from vln_jax.data.rerender import HouseCache, rerender

    eps = ds.episodes
    t_max = max(e.num_actions for e in eps) if t_max is None else int(t_max)
    n = len(eps)
    ids, lmask, rgb, depth, actions, valid = data_mod.padded_arrays(n, t_max, max_len, vision)
    n_trunc = 0
    for i, e in enumerate(eps):
        where = f"episode {e.index} ({e.shard})"
        ids[i], lmask[i], tr = episode_tokens(e, tokenizer, max_len)
        n_trunc += int(tr)
        t = fed_rows(e, t_max)
        actions[i, :t] = navigator_labels(e.actions[:t], num_actions, where)
        valid[i, :t] = True

    cfg = ds.config
    houses = HouseCache(cfg.scene, cfg.nav.geodesic)
    prep = data_mod.preprocess_fn(vision)
    groups: list[list[int]] = [[]]
    rows = 0
    for i, e in enumerate(eps):
        r = fed_rows(e, t_max)
        if groups[-1] and rows + r > rows_per_group:
            groups.append([])
            rows = 0
        groups[-1].append(i)
        rows += r
    for g in groups:
        frames = rerender([eps[i] for i in g], cfg.scene, cfg.nav.geodesic, cfg.nav.camera,
                          batch=render_batch, houses=houses)
        ts = [fed_rows(eps[i], t_max) for i in g]
        raw_rgb = np.concatenate([f["rgb"][:t] for f, t in zip(frames, ts)])  # [R, H, W, 3] uint8
        raw_d = np.concatenate([f["depth"][:t] for f, t in zip(frames, ts)])  # [R, H, W] metres
        del frames
        if not len(raw_rgb):
            continue
        pr, pd = [], []
        for a in range(0, len(raw_rgb), render_batch):  # fixed batch: one compile
            sl = np.arange(a, min(a + render_batch, len(raw_rgb)))
            pad = np.concatenate([sl, np.full(render_batch - len(sl), sl[-1])])
            r_, d_ = jax.device_get(prep(raw_rgb[pad], raw_d[pad]))
            pr.append(np.asarray(r_)[: len(sl)])
            pd.append(np.asarray(d_)[: len(sl)])
        pr, pd = np.concatenate(pr), np.concatenate(pd)
        a = 0
        for i, t in zip(g, ts):
            rgb[i, :t], depth[i, :t] = pr[a:a + t], pd[a:a + t]
            a += t
    if n_trunc:
        import warnings

        warnings.warn(f"{n_trunc} of {n} instructions fill all max_len={max_len} tokens and were "
                      f"truncated (their endings are lost)", stacklevel=2)
    return data_mod.EpisodeArrays(ids, lmask, rgb, depth, actions, valid, n_trunc)
