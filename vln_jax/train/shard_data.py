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

Frames are not stored: they are re-rendered (``vln_jax.data.rerender``) from the house seed and
the stored camera pose at the dataset's own camera / scene / geodesic config (so they are
bit-identical to the frames the generator saw), either all on load into host memory (raw, 7
bytes per pixel) or per batch when drawn (:class:`RerenderRows`, for datasets larger than
``frame_memory_gib``), then preprocessed on the device exactly as the evaluator does
(``resnet.preprocess`` / ``depth_cnn.preprocess_depth`` at the navigator's input size,
``vln_jax.train.data.prepare_batch``).

Tokens come from the shards (row 0 of ``tokens`` / ``token_mask``, the whole instruction) and
so use the dataset's ``vocab.txt``; when the navigator's ``max_len`` differs from the dataset's,
the instruction text is re-encoded with that same vocab, and with a pretrained encoder's vocab
(``reencode_tokens``, ``loop.train(language_init="minilm")``) always with that one.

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


def episode_tokens(ep: S.Episode, tok: Tokenizer, max_len: int,
                   reencode: bool = False) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(ids [max_len] int32, mask [max_len] bool, truncated)`` of the episode's instruction:
    the shard's tokens (row 0) when their length is ``max_len``, else the instruction text
    re-encoded with the dataset's vocab ``tok``. ``reencode``: ``tok`` is another vocab (e.g. a
    pretrained language encoder's), so the text is always encoded with it."""
    ids, mask = ep.fields["tokens"][0], ep.fields["token_mask"][0].astype(bool)
    where = f"episode {ep.index} ({ep.shard})"
    if int(mask.sum()) < 3:  # [CLS] ... [SEP]
        raise ValueError(f"{where}: empty instruction tokens (token_mask row 0 has {int(mask.sum())} "
                         f"entries; the dataset was written without a tokenizer?)")
    if reencode:
        enc = tok.encode(ep.instruction, max_len=max_len)
        return enc.ids, enc.mask, bool(enc.truncated)
    if int(ids.max()) >= tok.vocab_size:
        raise ValueError(f"{where}: token id {int(ids.max())} >= the dataset vocab's {tok.vocab_size} ids")
    if ids.shape[0] == max_len:
        truncated = bool(mask.all()) and tok.encode(ep.instruction, max_len=max_len).truncated
        return ids.astype(np.int32), mask, truncated
    enc = tok.encode(ep.instruction, max_len=max_len)
    return enc.ids, enc.mask, bool(enc.truncated)


class RerenderRows:
    """Frames of the fed observations of native episodes, rendered on demand from each
    episode's house seed and stored camera poses (``vln_jax.data.rerender``): the frame source
    of an :class:`~vln_jax.train.data.EpisodeArrays` too large for host memory. Row
    ``row_start[i] + t`` is episode ``i``'s observation ``t``. Every house of the episodes is
    stacked on the device once; each :meth:`gather` renders its rows in batches of ``batch``
    cameras (one compile for all). The frames are the ones the generator saw, bit for bit."""

    def __init__(self, episodes: Sequence[S.Episode], fed: Sequence[int], scene, geo, cam,
                 batch: int = 256, houses=None):  # noqa: ANN001
        import jax
        import jax.numpy as jnp

        from vln_jax.data.rerender import HouseCache
        from vln_jax.world.scene_arrays import stack

        houses = houses or HouseCache(scene, geo)
        seeds = sorted({int(e.fields["house_seed"]) for e in episodes})
        where = {s: i for i, s in enumerate(seeds)}
        self.scenes = jax.tree.map(jnp.asarray, stack([houses.arrays(s) for s in seeds]))
        self.house = np.concatenate(  # [R] int32 index into scenes
            [np.full(t, where[int(e.fields["house_seed"])], np.int32) for e, t in zip(episodes, fed)])
        self.pos = np.concatenate([e.steps["camera_pos"][:t] for e, t in zip(episodes, fed)]).astype(np.float32)
        self.quat = np.concatenate([e.steps["camera_quat"][:t] for e, t in zip(episodes, fed)]).astype(np.float32)
        self.cam, self.batch = cam, int(batch)

    def __len__(self) -> int:
        return int(self.house.shape[0])

    @property
    def frame_hw(self) -> tuple[int, int]:
        return int(self.cam.height), int(self.cam.width)

    @property
    def nbytes(self) -> int:  # host bytes held (poses only; frames are rendered per call)
        return int(self.house.nbytes + self.pos.nbytes + self.quat.nbytes)

    def row_bytes(self) -> int:
        """Bytes of one raw frame (uint8 RGB + float32 depth) held in memory."""
        h, w = self.frame_hw
        return h * w * (3 + 4)

    def gather(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """rows [R'] -> (rgb [R', H, W, 3] uint8, depth [R', H, W] float32), rendered now."""
        from vln_jax.data.rerender import render_poses

        fr = render_poses(self.scenes, self.house[rows], self.pos[rows], self.quat[rows], self.cam, self.batch)
        return fr["rgb"], fr["depth"]


FRAME_MODES = ("auto", "memory", "rerender")


def encode_native(
    ds: NativeDataset,
    tokenizer: Tokenizer,
    vision: VisionConfig,
    max_len: int,
    num_actions: int,
    t_max: int | None = None,
    render_batch: int = 256,
    rows_per_group: int = 8192,
    frames: str = "auto",
    frame_memory_gib: float = 32.0,
    reencode_tokens: bool = False,
) -> data_mod.EpisodeArrays:
    """Every episode of ``ds`` -> padded tokens / labels and a frame source (module docstring).
    ``reencode_tokens``: ``tokenizer`` is not the dataset's vocab; every instruction is encoded
    with it (:func:`episode_tokens`).

    ``frames``: ``"memory"`` re-renders every fed observation now (``render_batch`` cameras per
    call, ``rows_per_group`` rows at a time) and holds them raw in a
    :class:`~vln_jax.train.data.FrameRows` (7 bytes per pixel); ``"rerender"`` keeps only the
    poses and renders each batch's frames when it is drawn (:class:`RerenderRows`; no host
    memory for frames, one render per batch); ``"auto"`` picks memory when the raw frames fit
    in ``frame_memory_gib`` GiB, else rerender."""
    if frames not in FRAME_MODES:
        raise ValueError(f"frames={frames!r}: must be one of {list(FRAME_MODES)}")
    if not frame_memory_gib > 0:
        raise ValueError(f"frame_memory_gib={frame_memory_gib}: must be > 0")
    eps = ds.episodes
    t_max = max(e.num_actions for e in eps) if t_max is None else int(t_max)
    n = len(eps)
    ids, lmask, actions, valid = data_mod.padded_labels(n, t_max, max_len)
    n_trunc = 0
    for i, e in enumerate(eps):
        where = f"episode {e.index} ({e.shard})"
        ids[i], lmask[i], tr = episode_tokens(e, tokenizer, max_len, reencode_tokens)
        n_trunc += int(tr)
        t = fed_rows(e, t_max)
        actions[i, :t] = navigator_labels(e.actions[:t], num_actions, where)
        valid[i, :t] = True

    cfg = ds.config
    fed = [fed_rows(e, t_max) for e in eps]
    source = RerenderRows(eps, fed, cfg.scene, cfg.nav.geodesic, cfg.nav.camera, render_batch)
    need = len(source) * source.row_bytes()
    if frames == "memory" or (frames == "auto" and need <= frame_memory_gib * 2**30):
        h, w = source.frame_hw
        rgb = np.empty((len(source), h, w, 3), np.uint8)  # [R, H, W, 3]
        depth = np.empty((len(source), h, w), np.float32)  # [R, H, W] metres
        for a in range(0, len(source), rows_per_group):
            rows = np.arange(a, min(a + rows_per_group, len(source)))
            rgb[rows], depth[rows] = source.gather(rows)
        source = data_mod.FrameRows(rgb, depth)
    if n_trunc:
        import warnings

        warnings.warn(f"{n_trunc} of {n} instructions fill all max_len={max_len} tokens and were "
                      f"truncated (their endings are lost)", stacklevel=2)
    return data_mod.EpisodeArrays(ids, lmask, actions, valid, data_mod.row_starts(valid), source, vision, n_trunc)
