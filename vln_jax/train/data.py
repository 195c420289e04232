"""Go2-Matterport episodes -> padded labels and raw frames for teacher-forced navigator training.

Per episode ``i`` of a :class:`EpisodeArrays`:

- ``ids[i]`` [L] int32, ``lang_mask[i]`` [L] bool: the tokenised instruction (L = max_len).
- ``actions[i]`` [T_max] int32: "Move forward"=0, "Turn left"=1, "Turn right"=2; 0 at padding.
- ``valid[i]`` [T_max] bool: True at the episode's real steps.
- its frames: raw (uint8 RGB, float32 depth in metres), unpadded, in a frame source
  (:class:`FrameRows` in memory, or re-rendered on demand for native datasets too large for
  it). A batch is padded to ``[B, T_max]`` raw and preprocessed on the device by
  :func:`prepare_batch`: ``rgb`` [B, T, h, w, 3] float32 ``resnet.preprocess`` (ImageNet-
  normalised, resized), ``depth`` [B, T, dh, dw, 1] float32 ``depth_cnn.preprocess_depth``
  with the vision config's depth_mean / depth_std / depth_fill. Holding every episode
  preprocessed and padded took 16 bytes per pixel for every one of ``N * T_max`` slots (869
  native episodes with T_max = 148 at 224x224: 103 GB, which a 128 GB host could not hold);
  raw rows take 7 bytes per pixel of the real steps only (12.8 GB for the same data).

Padded frames are zeros (the navigator is causal, the loss masks them). Episodes longer than
``t_max`` keep their first ``t_max`` steps. Instructions longer than ``max_len`` tokens are
truncated (their count is kept in ``num_truncated`` and warned about); an instruction that is
empty or yields no tokens raises a ``ValueError`` naming the episode.

Native shard datasets (``vln_jax.data.shards``) are encoded into the same arrays by
``vln_jax.train.shard_data.encode_native`` (actions there are navigator indices, with stop = 3
for long-horizon data).

Splits:

- :func:`split`: a deterministic 80/20 split by episode (a seeded permutation).
- :func:`split_by_scene`: unseen houses: whole houses (scene ids) go to validation until it
  holds about 20% of the episodes, so no validation house is ever seen in training. Episode
  folders carry their house in ``scene.txt`` (one line, e.g. ``house_1017``) or in
  ``meta.json`` / ``episode.json`` (key ``scene_id`` or ``house_seed``); :func:`scene_ids`
  says which folders lack one (the source work's folders have none).

:class:`Batcher` yields training batches of size B from a seeded permutation per epoch (the
last incomplete batch of an epoch is dropped) and is resumable from ``(epoch, position)``.

Length buckets (``train --t-buckets N``): every batch is padded to ``T_max``, the longest
episode, by default; the step's cost grows with T, and real episodes are mostly much shorter
(869 native R2R episodes: mean 43 steps, p90 71, max 157). :func:`bucket_edges` picks N
edges (multiples of 8, the last the longest episode) that minimise the padded steps of the training
episodes; a :class:`Batcher` given ``groups`` draws each batch from one bucket, and
:meth:`EpisodeArrays.raw_batch` pads it to its bucket's edge only (``t=``). Each distinct T is
one more compile of the train step, so N is a trade: a few buckets for long runs.
"""

from __future__ import annotations

import functools
import json
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.data.go2_matterport import ACTION_STRINGS, Go2Episode
from vln_jax.model import depth_cnn, resnet
from vln_jax.model.tokenizer import Tokenizer
from vln_jax.model.vision_config import VisionConfig

ACTION_IDS: dict[str, int] = {a: i for i, a in enumerate(ACTION_STRINGS)}  # forward 0, left 1, right 2


class FrameRows:
    """Raw frames held in memory, packed row after row (no padding): the frame source of
    :class:`EpisodeArrays` when every fed observation fits in host memory.

    Raw is 4 bytes (uint8 RGB) + 4 bytes (float32 depth) per pixel per frame, against 16 for
    the preprocessed float32 pair, and unpadded rows hold only the real steps, so a dataset
    takes ``rows * H * W * 7`` bytes here instead of ``N * T_max * h * w * 16``."""

    def __init__(self, rgb: np.ndarray, depth: np.ndarray):
        rgb, depth = np.asarray(rgb), np.asarray(depth)
        if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"FrameRows: rgb must be uint8 [R, H, W, 3], got {rgb.dtype} {rgb.shape}")
        if depth.shape != rgb.shape[:3]:
            raise ValueError(f"FrameRows: depth must be [R, H, W] = {rgb.shape[:3]}, got {depth.shape}")
        self.rgb = rgb  # [R, H, W, 3] uint8
        self.depth = depth.astype(np.float32, copy=False)  # [R, H, W] float32 metres

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def frame_hw(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    @property
    def nbytes(self) -> int:
        return int(self.rgb.nbytes + self.depth.nbytes)

    def gather(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """rows [R'] -> (rgb [R', H, W, 3] uint8, depth [R', H, W] float32)."""
        return self.rgb[rows], self.depth[rows]


@dataclass(frozen=True)
class EpisodeArrays:
    """Padded tokens / labels of N episodes and a frame source for their fed observations.

    Frames stay raw until a batch is drawn: episode ``i``'s observation ``t`` (``t <
    valid[i].sum()``) is row ``row_start[i] + t`` of ``frames``, a :class:`FrameRows` (in
    memory) or ``vln_jax.train.shard_data.RerenderRows`` (rendered on demand), both with
    ``gather(rows) -> (rgb uint8, depth float32)``. :meth:`raw_batch` pads the raw frames to
    ``[B, T, H, W]``; :func:`prepare_batch` (jitted, on the device) turns them into the
    navigator's inputs; :meth:`batch` does both and returns numpy."""

    ids: np.ndarray  # [N, L] int32
    lang_mask: np.ndarray  # [N, L] bool
    actions: np.ndarray  # [N, T] int32
    valid: np.ndarray  # [N, T] bool (a prefix of each row)
    row_start: np.ndarray  # [N] int64, first frame row of each episode
    frames: Any  # FrameRows | shard_data.RerenderRows
    vision: VisionConfig
    num_truncated: int = 0  # instructions cut to max_len tokens when encoding (not per take)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def t_max(self) -> int:
        return int(self.actions.shape[1])

    def take(self, idx: Sequence[int] | np.ndarray) -> EpisodeArrays:
        """The episodes ``idx``, sharing this frame source (no frame is copied)."""
        idx = np.asarray(idx, dtype=np.int64)
        return EpisodeArrays(self.ids[idx], self.lang_mask[idx], self.actions[idx], self.valid[idx],
                             self.row_start[idx], self.frames, self.vision, self.num_truncated)

    @property
    def lengths(self) -> np.ndarray:
        """[N] int64: each episode's fed steps (its valid prefix)."""
        return self.valid.sum(axis=1).astype(np.int64)

    def raw_batch(self, idx: Sequence[int] | np.ndarray, t: int | None = None) -> dict[str, np.ndarray]:
        """Episodes ``idx`` [B] -> ids [B, L], lang_mask [B, L], actions [B, T], valid [B, T],
        rgb_raw [B, T, H, W, 3] uint8 and depth_raw [B, T, H, W] float32 metres (zeros past
        each episode's last fed step). T = ``t`` (a length bucket's edge: no episode of the
        batch may be longer) or ``t_max``."""
        idx = np.asarray(idx, dtype=np.int64)
        valid = self.valid[idx]  # [B, T_max]
        if t is not None:
            longest = int(valid.sum(axis=1).max(initial=0))
            if not longest <= t <= self.t_max:
                raise ValueError(f"raw_batch: t={t} must be in [{longest} (the batch's longest "
                                 f"episode), {self.t_max} (t_max)]")
            valid = valid[:, :t]
        b, t = valid.shape
        lens = valid.sum(axis=1)  # [B]
        rows = np.concatenate([self.row_start[i] + np.arange(n) for i, n in zip(idx, lens)])  # [R]
        slots = np.concatenate([k * t + np.arange(n) for k, n in enumerate(lens)])  # [R] in B*T
        h, w = self.frames.frame_hw
        rgb = np.zeros((b * t, h, w, 3), np.uint8)
        depth = np.zeros((b * t, h, w), np.float32)
        if len(rows):
            rgb[slots], depth[slots] = self.frames.gather(rows)
        return {"ids": self.ids[idx], "lang_mask": self.lang_mask[idx], "actions": self.actions[idx, :t],
                "valid": valid, "rgb_raw": rgb.reshape(b, t, h, w, 3), "depth_raw": depth.reshape(b, t, h, w)}

    def batch(self, idx: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """Episodes ``idx`` -> the navigator's inputs (numpy): ids, lang_mask, rgb [B, T, h, w,
        3] float32, depth [B, T, dh, dw, 1] float32 (zeros at padding), actions, valid."""
        return jax.device_get(prepare_batch(self.raw_batch(idx), self.vision))


def _preprocess_frames(rgbs: jax.Array, depths: jax.Array, vc: VisionConfig) -> tuple[jax.Array, jax.Array]:
    """rgbs [N, H, W, 3] uint8, depths [N, H, W] metres -> (rgb [N, h, w, 3], depth [N, dh,
    dw, 1]) float32, preprocessed as the navigator's inputs (as the evaluator does)."""
    rgb_hw = (vc.image_height, vc.image_width)
    d_hw = (vc.depth_height, vc.depth_width)
    r = jax.vmap(lambda x: resnet.preprocess(x, vc.rgb_mean, vc.rgb_std, rgb_hw))(rgbs)
    d = jax.vmap(lambda x: depth_cnn.preprocess_depth(x, vc.depth_mean, vc.depth_std, vc.depth_fill, d_hw))(depths)
    return r, d


@functools.partial(jax.jit, static_argnames=("vision",))
def prepare_batch(raw: dict[str, jax.Array], vision: VisionConfig) -> dict[str, jax.Array]:
    """A :meth:`EpisodeArrays.raw_batch` -> the training layout (ids, lang_mask, rgb [B, T, h,
    w, 3], depth [B, T, dh, dw, 1], actions, valid); padded steps' frames are zeros. Runs where
    its inputs live (sharded over the data axis in the loop)."""
    valid = raw["valid"]  # [B, T]
    b, t = valid.shape
    h, w = raw["rgb_raw"].shape[2:4]
    r, d = _preprocess_frames(raw["rgb_raw"].reshape(b * t, h, w, 3), raw["depth_raw"].reshape(b * t, h, w), vision)
    keep = valid.reshape(b * t)[:, None, None, None]
    r = jnp.where(keep, r, 0.0).reshape((b, t) + r.shape[1:])
    d = jnp.where(keep, d, 0.0).reshape((b, t) + d.shape[1:])
    return {"ids": raw["ids"], "lang_mask": raw["lang_mask"], "rgb": r, "depth": d,
            "actions": raw["actions"], "valid": valid}


def preprocess_fn(vc: VisionConfig):
    """Jitted ``(rgbs [N, H, W, 3] uint8, depths [N, H, W] metres) -> (rgb [N, h, w, 3],
    depth [N, dh, dw, 1])`` float32, preprocessed as the navigator's inputs with ``vc``."""
    return jax.jit(functools.partial(_preprocess_frames, vc=vc))


def padded_labels(n: int, t_max: int, max_len: int) -> tuple[np.ndarray, ...]:
    """Zeroed (ids [n, max_len] int32, lang_mask [n, max_len] bool, actions [n, t_max] int32,
    valid [n, t_max] bool): the label fields of :class:`EpisodeArrays`, filled by the encoders."""
    return (np.zeros((n, max_len), np.int32), np.zeros((n, max_len), bool),
            np.zeros((n, t_max), np.int32), np.zeros((n, t_max), bool))


def row_starts(valid: np.ndarray) -> np.ndarray:
    """valid [N, T] bool (prefixes) -> [N] int64 first row of each episode when the fed
    observations are packed row after row."""
    lens = np.asarray(valid, bool).sum(axis=1).astype(np.int64)
    return np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)


def encode_episodes(
    episodes: Sequence[Go2Episode],
    tokenizer: Tokenizer,
    vision: VisionConfig,
    max_len: int,
    t_max: int | None = None,
) -> EpisodeArrays:
    """Tokenise and pad ``episodes`` to ``t_max`` steps (default: the longest); their raw
    frames (first ``t_max`` of each) are packed into a :class:`FrameRows`."""
    if not episodes:
        raise ValueError("encode_episodes: no episodes")
    t_max = max(len(e.actions) for e in episodes) if t_max is None else int(t_max)
    n = len(episodes)
    ids, lmask, actions, valid = padded_labels(n, t_max, max_len)
    shapes = {np.shape(ep.rgbs)[1:3] for ep in episodes}
    if len(shapes) > 1:
        raise ValueError(f"encode_episodes: episodes have frames of different sizes {sorted(shapes)}; "
                         f"one dataset must have one camera resolution")
    n_trunc = 0
    rgbs, depths = [], []
    for i, ep in enumerate(episodes):
        try:
            enc = tokenizer.encode(ep.instruction, max_len=max_len)
        except (TypeError, ValueError) as e:
            raise ValueError(f"episode {ep.path!r}: {e}") from None
        n_trunc += int(enc.truncated)
        ids[i], lmask[i] = enc.ids, enc.mask
        t = min(len(ep.actions), t_max)
        rgbs.append(np.asarray(ep.rgbs[:t], np.uint8))
        depths.append(np.asarray(ep.depths[:t], np.float32))
        actions[i, :t] = [ACTION_IDS[a] for a in ep.actions[:t]]
        valid[i, :t] = True
    if n_trunc:
        warnings.warn(
            f"{n_trunc} of {n} instructions have more than {max_len - 2} word pieces and were "
            f"truncated to max_len={max_len} tokens (their endings are lost)",
            stacklevel=2,
        )
    frames = FrameRows(np.concatenate(rgbs), np.concatenate(depths))
    return EpisodeArrays(ids, lmask, actions, valid, row_starts(valid), frames, vision, n_trunc)


SCENE_FILES = ("scene.txt", "meta.json", "episode.json")


def read_scene_id(episode_dir: str) -> str | None:
    """The house an episode folder was recorded in, or None when the folder does not say.

    ``scene.txt`` (its first non-empty line) wins; else ``meta.json`` / ``episode.json`` with a
    ``scene_id`` (str) or ``house_seed`` (int, returned as ``house_<seed>``) key."""
    txt = os.path.join(episode_dir, "scene.txt")
    if os.path.isfile(txt):
        with open(txt) as f:
            lines = [ln.strip() for ln in f if ln.strip()]
        if not lines:
            raise ValueError(f"{txt}: empty (expected one line naming the house)")
        return lines[0]
    for name in SCENE_FILES[1:]:
        path = os.path.join(episode_dir, name)
        if not os.path.isfile(path):
            continue
        try:
            with open(path) as f:
                meta = json.load(f)
        except ValueError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        if isinstance(meta, dict) and meta.get("scene_id") is not None:
            return str(meta["scene_id"])
        if isinstance(meta, dict) and meta.get("house_seed") is not None:
            return f"house_{int(meta['house_seed'])}"
    return None


def scene_ids(episodes: Sequence[Go2Episode]) -> list[str]:
    """Scene id of every episode; ``ValueError`` naming the folders without one."""
    ids = [read_scene_id(ep.path) for ep in episodes]
    missing = [ep.path for ep, s in zip(episodes, ids) if s is None]
    if missing:
        raise ValueError(
            f"split='house' needs the house of every episode, but {len(missing)} of "
            f"{len(episodes)} episode folders carry none (e.g. {missing[:3]}); write the house id "
            f"into <episode>/scene.txt (one line) or meta.json {{'scene_id': ...}} / "
            f"{{'house_seed': ...}}, or use split='episode'. Folders of the source work "
            f"(VLN-Go2-Matterport) do not record their house."
        )
    return [str(s) for s in ids]


def split_by_scene(
    scenes: Sequence[str], seed: int = 0, val_fraction: float = 0.2
) -> tuple[np.ndarray, np.ndarray]:
    """Unseen-house split of episode indices -> (train, val), each sorted, no house in both.

    Houses are taken in a seeded random order into validation until it holds at least
    ``round(val_fraction * n)`` episodes (at least one house; at least one stays for training)."""
    scenes = [str(s) for s in scenes]
    houses = sorted(set(scenes))
    if len(houses) < 2:
        raise ValueError(f"split_by_scene: need episodes from at least 2 houses, got {houses}")
    n = len(scenes)
    target = max(1, int(round(val_fraction * n)))
    order = [houses[i] for i in np.random.default_rng(seed).permutation(len(houses))]
    by_house = {h: [i for i, s in enumerate(scenes) if s == h] for h in houses}
    val_houses: list[str] = []
    n_val = 0
    for h in order[:-1]:  # the last house always stays in training
        if n_val >= target:
            break
        val_houses.append(h)
        n_val += len(by_house[h])
    val = np.sort(np.array([i for h in val_houses for i in by_house[h]], np.int64))
    train = np.sort(np.array([i for h in houses if h not in val_houses for i in by_house[h]], np.int64))
    return train, val


def action_counts(actions: np.ndarray, valid: np.ndarray, num_actions: int) -> np.ndarray:
    """``actions [N, T]`` int, ``valid [N, T]`` bool -> counts ``[num_actions]`` int64 of the
    valid steps' expert actions."""
    a = np.asarray(actions)[np.asarray(valid, bool)]
    return np.bincount(a.astype(np.int64), minlength=num_actions)[:num_actions]


def split(n: int, seed: int = 0, val_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic split of episode indices ``0..n-1`` -> (train, val), each sorted.

    ``round(val_fraction * n)`` episodes (at least 1 when n >= 2) go to validation."""
    if n < 2:
        raise ValueError(f"split: need at least 2 episodes, got {n}")
    n_val = min(n - 1, max(1, int(round(val_fraction * n))))
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def check_t_buckets(n_buckets: Any) -> None:
    """Raise ``ValueError`` naming ``t_buckets`` unless it is an integer in [1, 64]."""
    if not isinstance(n_buckets, int) or isinstance(n_buckets, bool) or not 1 <= n_buckets <= 64:
        raise ValueError(f"t_buckets={n_buckets!r}: must be an integer in [1, 64]")


def bucket_edges(lengths: Sequence[int] | np.ndarray, n_buckets: int, t_max: int,
                 multiple: int = 8) -> list[int]:
    """Ascending bucket edges (padded lengths) for episodes of ``lengths`` steps: at most
    ``n_buckets`` edges, each a multiple of ``multiple`` or the longest length (always the
    last), chosen to minimise the padded steps ``sum_i edge(i)`` over the episodes (dynamic
    programming over the candidate edges); ``n_buckets = 1`` is one bucket (no bucketing)."""
    check_t_buckets(n_buckets)
    lens = np.asarray(lengths, np.int64)
    if lens.size == 0 or lens.max() > t_max:
        raise ValueError(f"bucket_edges: lengths must be non-empty and <= t_max={t_max}")
    top = int(lens.max())  # the last edge: the longest episode (== t_max unless t_max was raised)
    cand = sorted({c for c in range(multiple, top, multiple) if c >= lens.min()} | {top})
    m = len(cand)
    upto = np.searchsorted(np.sort(lens), cand, side="right")  # [m] episodes <= each candidate
    # best[k][j]: fewest padded steps for the episodes <= cand[j] with k + 1 buckets, the last
    # edge cand[j]; prev[k][j]: the edge index before it (-1: none)
    inf = float("inf")
    best = [[inf] * m for _ in range(n_buckets)]
    prev = [[-1] * m for _ in range(n_buckets)]
    for j in range(m):
        best[0][j] = float(cand[j] * upto[j])
    for k in range(1, n_buckets):
        for j in range(m):
            for i in range(j):
                c = best[k - 1][i] + cand[j] * (upto[j] - upto[i])
                if c < best[k][j]:
                    best[k][j], prev[k][j] = c, i
    k = min(range(n_buckets), key=lambda q: (best[q][m - 1], q))  # fewest buckets on ties
    edges, j = [], m - 1
    while j >= 0 and k >= 0:
        edges.append(cand[j])
        j, k = prev[k][j], k - 1
    return edges[::-1]


def check_bucket_edges(edges: Any, longest: int, t_max: int) -> list[int]:
    """Explicit bucket edges (``t_bucket_edges``) as a list, or ``ValueError`` naming the field:
    1-64 strictly ascending integers >= 1, the last covering the longest training episode
    (``longest`` steps) and none above ``t_max`` (the padded length of the arrays)."""
    try:
        out = [int(e) for e in edges]
    except (TypeError, ValueError):
        raise ValueError(f"t_bucket_edges={edges!r}: must be a list of integers") from None
    if any(isinstance(e, bool) or int(e) != e for e in edges):
        raise ValueError(f"t_bucket_edges={list(edges)!r}: must be a list of integers")
    if not 1 <= len(out) <= 64 or out[0] < 1 or any(b <= a for a, b in zip(out, out[1:])):
        raise ValueError(f"t_bucket_edges={out}: must be 1-64 strictly ascending integers >= 1")
    if out[-1] < longest or out[-1] > t_max:
        raise ValueError(f"t_bucket_edges={out}: the last edge must be in [{longest} (the longest "
                         f"training episode), {t_max} (t_max)]")
    return out


def bucket_groups(lengths: Sequence[int] | np.ndarray, edges: Sequence[int]) -> np.ndarray:
    """[N] int64: the bucket of each episode, the first edge >= its length."""
    g = np.searchsorted(np.asarray(edges), np.asarray(lengths, np.int64), side="left")
    if (g >= len(edges)).any():
        raise ValueError(f"bucket_groups: an episode is longer than the last edge {edges[-1]}")
    return g.astype(np.int64)


class Batcher:
    """Training batches of ``batch_size`` indices into ``0..n-1``.

    Epoch ``e`` uses ``np.random.default_rng([seed, e]).permutation(n)``; ``position`` is the
    offset of the next batch in that epoch's order. ``state()`` / ``Batcher(..., epoch,
    position)`` resume exactly.

    ``groups`` [n] (length buckets, :func:`bucket_groups`): epoch ``e``'s rng
    drops ``n % batch_size`` episodes drawn uniformly (as without groups: each episode equally
    likely), permutes each group's rest, cuts it into full batches, pools the groups' leftovers
    (a whole number of batches, in group order, so a pooled batch mixes neighbouring buckets)
    into further batches, and shuffles the batch order. Every batch but the pooled ones comes
    from one group."""

    def __init__(self, n: int, batch_size: int, seed: int, epoch: int = 0, position: int = 0,
                 groups: np.ndarray | None = None):
        if not 1 <= batch_size <= n:
            raise ValueError(f"batch_size={batch_size}: must be in [1, {n}] (training episodes)")
        if groups is not None and np.shape(groups) != (n,):
            raise ValueError(f"Batcher: groups must have shape ({n},), got {np.shape(groups)}")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.epoch, self.position = int(epoch), int(position)
        self.groups = None if groups is None else np.asarray(groups, np.int64)
        self._order: tuple[int, np.ndarray] | None = None  # (epoch, its order), cached

    def _perm(self, epoch: int) -> np.ndarray:
        if self._order is not None and self._order[0] == epoch:
            return self._order[1]
        rng = np.random.default_rng([self.seed, epoch])
        if self.groups is None:
            order = rng.permutation(self.n)
        else:
            # the epoch's dropped tail first: n % B episodes, each equally likely (dropping the
            # last leftovers would drop the same bucket's every epoch); the pooled leftovers of
            # the rest then fill whole batches, in group order (a pooled batch mixes neighbours)
            b = self.batch_size
            perm = rng.permutation(self.n)
            dropped, kept = perm[:self.n % b], np.zeros(self.n, bool)
            kept[perm[self.n % b:]] = True
            full, rest = [], []
            for g in np.unique(self.groups):
                members = rng.permutation(np.flatnonzero((self.groups == g) & kept))
                k = len(members) // b * b
                full += list(members[:k].reshape(-1, b))
                rest.append(members[k:])
            batches = full + list(np.concatenate(rest).reshape(-1, b))
            order = np.concatenate([batches[i] for i in rng.permutation(len(batches))]
                                   + [dropped]).astype(np.int64)
        self._order = (epoch, order)
        return order

    def state(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position}

    def next(self) -> np.ndarray:
        if self.position + self.batch_size > self.n:  # drop the incomplete tail
            self.epoch, self.position = self.epoch + 1, 0
        idx = self._perm(self.epoch)[self.position:self.position + self.batch_size]
        self.position += self.batch_size
        return idx

    def peek(self) -> np.ndarray:
        """The indices :meth:`next` will return, without advancing."""
        nxt = Batcher(self.n, self.batch_size, self.seed, self.epoch, self.position, self.groups)
        nxt._order = self._order
        return nxt.next()


class Prefetcher:
    """Fetches the next batch in a background thread while the current one trains.

    ``get(idx, next_idx)`` returns ``fetch(idx)``: the prefetched result when the last call
    asked for these indices, else fetched now. It then starts ``fetch(next_idx)`` in the
    background (``None``: nothing). The batches are the same with or without it; only the
    host-side gather (and the transfer, when ``fetch`` puts the batch on the devices) overlaps
    the device's step. ``enabled=False`` fetches in the calling thread. A context manager
    (closes its thread on exit, also when the loop raises)."""

    def __init__(self, fetch: Any, enabled: bool = True):
        self.fetch = fetch
        self._pool = None
        if enabled:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, thread_name_prefix="vln_jax_prefetch")
        self._pending: tuple[np.ndarray, Any] | None = None

    def get(self, idx: np.ndarray, next_idx: np.ndarray | None = None) -> Any:
        out, hit = None, False
        if self._pending is not None:
            p_idx, fut = self._pending
            self._pending = None
            res = fut.result()  # a failed fetch raises here
            if np.array_equal(p_idx, idx):
                out, hit = res, True
        if not hit:
            out = self.fetch(idx)
        if self._pool is not None and next_idx is not None:
            nxt = np.array(next_idx, copy=True)
            self._pending = (nxt, self._pool.submit(self.fetch, nxt))
        return out

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._pending = None


def eval_batches(n: int, batch_size: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Fixed-order batches over ``0..n-1`` of exactly ``batch_size`` (the last padded by
    repeating index 0) -> list of (indices [B], real [B] bool)."""
    out = []
    for s in range(0, n, batch_size):
        idx = np.arange(s, min(s + batch_size, n))
        real = np.ones(batch_size, bool)
        real[len(idx):] = False
        out.append((np.concatenate([idx, np.zeros(batch_size - len(idx), np.int64)]), real))
    return out
