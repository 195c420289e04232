"""Native dataset shards: a JSON manifest + ``.npz`` shard files (no pickle, written atomically).

Layout of a dataset folder::

    manifest.json        format, config, config_hash, shards [{file, chunk, attempts, successes,
                         episodes, sha256, bytes}], totals, complete, dataset_hash
    config.json          the full generation config (the same dict as manifest["config"])
    vocab.txt            the WordPiece vocab the instruction tokens use
    shard_00000.npz ...  one shard per generation chunk

A shard holds E episodes as columns (every array is a plain numeric ``.npy`` inside the zip):

- episode columns, leading axis E (``EPISODE_FIELDS``): attempt id, house seed, start pose,
  targets, ground-truth distances, outcome, instruction tokens.
- step columns, concatenated over episodes (``STEP_FIELDS``): episode ``i`` owns rows
  ``step_offset[i]:step_offset[i + 1]`` (``T_i + 1`` rows: observation ``t`` = after ``t``
  actions, row 0 the reset observation); ``action[t]`` is the action taken from observation
  ``t`` (``-1`` on the last row).
- optional image columns (``IMAGE_FIELDS``), same rows as the step columns.
- ``meta_json`` (uint8 bytes of a JSON list): per episode the instruction text(s), subtasks,
  target names / regions / positions, trajectory segments and their tags.

Shard files are byte-deterministic (fixed zip timestamps, sorted member names), so the same
data gives the same sha256. The manifest records each shard's sha256; :func:`read_shard`
checks it, so a corrupt or truncated shard is reported by name with the reason and the other
shards still load (:func:`load_dataset`). ``dataset_hash`` is the sha256 of the config hash and
the ordered (file, episodes, sha256) of every shard.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FORMAT = "vln_jax.dataset/1"
MANIFEST = "manifest.json"
CONFIG = "config.json"
VOCAB = "vocab.txt"
MAX_SUBTASKS = 4  # == vln_jax.nav.env.MAX_SUBTASKS (kept here so loading needs no JAX)
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)

# name: (dtype, trailing shape); shapes with "K"/"L" are filled from the shard.
EPISODE_FIELDS: dict[str, tuple[Any, tuple]] = {
    "attempt": (np.int64, ()),  # global attempt id (the task is a pure function of seed + attempt)
    "house_seed": (np.int64, ()),
    "start": (np.float32, (3,)),  # x, y, yaw (radians), world frame
    "n_subtasks": (np.int8, ()),  # navigation subtasks (1 for R2R)
    "targets": (np.int32, (MAX_SUBTASKS,)),  # object id per navigation subtask, -1 padded
    "gt_distances": (np.float32, (MAX_SUBTASKS,)),  # geodesic metres per subtask, 0 padded
    "success": (np.bool_, ()),
    "fell": (np.bool_, ()),
    "control_steps": (np.int32, ()),
    "path_length": (np.float32, ()),  # metres walked (xy)
    "collisions": (np.int32, ()),  # decisions during which a body sphere touched the house
    "subtask_success": (np.bool_, (MAX_SUBTASKS,)),
    "subtask_ne": (np.float32, (MAX_SUBTASKS,)),  # geodesic distance when the subtask ended
    "tokens": (np.int32, ("K", "L")),  # row 0 the instruction, rows 1.. per-subtask instructions
    "token_mask": (np.bool_, ("K", "L")),
}
STEP_FIELDS: dict[str, tuple[Any, tuple]] = {
    "robot_pos": (np.float32, (3,)),  # trunk position, metres, world frame
    "robot_quat": (np.float32, (4,)),  # trunk orientation (w, x, y, z)
    "camera_pos": (np.float32, (3,)),  # camera centre (camera.camera_pose), metres
    "camera_quat": (np.float32, (4,)),  # camera -> world (w, x, y, z), normalised
    "geodesic": (np.float32, ()),  # geodesic distance to the current subtask's goal set
    "subtask": (np.int8, ()),  # current subtask index
    "room": (np.int8, ()),  # room id under the trunk (-1: none, e.g. in a doorway's wall line)
    "action": (np.int8, ()),  # expert action from this observation (expert ids), -1 last
    "collided": (np.bool_, ()),  # that action touched the house
    "depth_stats": (np.float32, (4,)),  # depth min, max, mean, mean of squares of the frame
}
IMAGE_FIELDS: dict[str, tuple[Any, tuple]] = {
    "rgb": (np.uint8, ("H", "W", 3)),
    "depth": (np.float32, ("H", "W")),  # metres
    "semantic": (np.int16, ("H", "W", 3)),  # (object, category, region) ids
}


class ShardError(ValueError):
    """A shard that is missing, corrupt, truncated or inconsistent; names the file and reason."""


class DatasetError(ValueError):
    """A dataset folder that cannot be used (missing/invalid manifest, a different dataset)."""


@dataclass
class Episode:
    """One stored episode (host numpy)."""

    index: int  # position in the dataset (0 .. N-1)
    fields: dict[str, np.ndarray]  # EPISODE_FIELDS, no leading axis
    steps: dict[str, np.ndarray]  # STEP_FIELDS, leading axis T + 1
    meta: dict[str, Any]
    images: dict[str, np.ndarray] | None = None  # IMAGE_FIELDS, leading axis T + 1
    shard: str = ""

    @property
    def num_actions(self) -> int:
        return int(self.steps["action"].shape[0]) - 1

    @property
    def actions(self) -> np.ndarray:
        """[T] int expert action ids (vln_jax.nav.expert: stop 0, forward 1, left 2, right 3)."""
        return self.steps["action"][:-1].astype(np.int32)

    @property
    def instruction(self) -> str:
        return self.meta["instruction"]


@dataclass
class ShardInfo:
    file: str
    chunk: int
    attempts: int
    successes: int
    episodes: int
    sha256: str
    bytes: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Manifest:
    config: dict[str, Any]
    config_hash: str
    vocab_sha256: str
    shards: list[ShardInfo] = field(default_factory=list)
    complete: bool = False

    @property
    def episodes(self) -> int:
        return sum(s.episodes for s in self.shards)

    @property
    def attempts(self) -> int:
        return sum(s.attempts for s in self.shards)

    @property
    def successes(self) -> int:
        return sum(s.successes for s in self.shards)

    def dataset_hash(self) -> str:
        doc = {"config_hash": self.config_hash, "vocab_sha256": self.vocab_sha256,
               "shards": [[s.file, s.episodes, s.sha256] for s in self.shards]}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        a = self.attempts
        return {
            "format": FORMAT,
            "config": self.config,
            "config_hash": self.config_hash,
            "vocab_sha256": self.vocab_sha256,
            "shards": [s.to_dict() for s in self.shards],
            "episodes": self.episodes,
            "attempts": a,
            "expert_successes": self.successes,
            "expert_success_rate": (self.successes / a) if a else None,
            "complete": self.complete,
            "dataset_hash": self.dataset_hash(),
        }


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def sha256_bytes(raw: bytes) -> str:
    return hashlib.sha256(raw).hexdigest()


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_hash(config: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def write_npz(path: str, arrays: dict[str, np.ndarray]) -> tuple[str, int]:
    """Atomically write ``arrays`` as an uncompressed, byte-deterministic ``.npz`` (temp file +
    fsync + rename; no pickle). Returns (sha256, bytes)."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
                for name in sorted(arrays):
                    arr = np.ascontiguousarray(arrays[name])
                    if arr.dtype == object:
                        raise TypeError(f"{path}: array {name!r} has dtype object (pickle is never written)")
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
                    info.compress_type = zipfile.ZIP_STORED
                    info.external_attr = 0o644 << 16
                    with zf.open(info, "w", force_zip64=True) as g:
                        np.lib.format.write_array(g, arr, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        digest, size = sha256_file(tmp), os.path.getsize(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return digest, size


def copy_file(src: str, dst: str) -> None:
    """Copy ``src`` to ``dst`` atomically (temp file + rename): ``dst`` is old or whole."""
    tmp = f"{dst}.tmp"
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def write_json(path: str, doc: Any) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_bytes(doc: Any) -> np.ndarray:
    return np.frombuffer(json.dumps(doc, sort_keys=True).encode(), dtype=np.uint8)


# ---------------------------------------------------------------------------------------------
# Episodes <-> shard arrays
# ---------------------------------------------------------------------------------------------


def pack_episodes(episodes: Sequence[Episode]) -> dict[str, np.ndarray]:
    """Column arrays of a shard from episodes (all with or all without images)."""
    if not episodes:
        raise ValueError("pack_episodes: no episodes")
    out: dict[str, np.ndarray] = {}
    for name, (dtype, _) in EPISODE_FIELDS.items():
        out[f"ep/{name}"] = np.stack([np.asarray(e.fields[name], dtype) for e in episodes])
    lengths = [int(e.steps["action"].shape[0]) for e in episodes]
    out["step_offset"] = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    for name, (dtype, _) in STEP_FIELDS.items():
        out[f"step/{name}"] = np.concatenate([np.asarray(e.steps[name], dtype) for e in episodes])
    with_images = {e.images is not None for e in episodes}
    if len(with_images) != 1:
        raise ValueError("pack_episodes: some episodes have images and some do not")
    if with_images == {True}:
        for name, (dtype, _) in IMAGE_FIELDS.items():
            out[f"img/{name}"] = np.concatenate([np.asarray(e.images[name], dtype) for e in episodes])
    out["index"] = np.asarray([e.index for e in episodes], np.int64)
    out["meta_json"] = _json_bytes([e.meta for e in episodes])
    return out


def unpack_episodes(arrays: dict[str, np.ndarray], where: str) -> list[Episode]:
    """Episodes of a shard's arrays; raises ShardError (naming ``where``) on inconsistencies."""

    def bad(reason: str) -> ShardError:
        return ShardError(f"shard {where}: {reason}")

    required = (["step_offset", "index", "meta_json"] + [f"ep/{k}" for k in EPISODE_FIELDS]
                + [f"step/{k}" for k in STEP_FIELDS])
    missing = [k for k in required if k not in arrays]
    if missing:
        raise bad(f"missing arrays {missing[:5]}")
    off = arrays["step_offset"]
    e = int(off.shape[0]) - 1
    if e < 0 or off[0] != 0 or np.any(np.diff(off) < 1):
        raise bad("step_offset is not an increasing offset table")
    try:
        metas = json.loads(arrays["meta_json"].tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise bad(f"meta_json is not valid JSON ({err})") from None
    if len(metas) != e or arrays["index"].shape != (e,):
        raise bad(f"{e} episodes in step_offset but {len(metas)} meta entries / index {arrays['index'].shape}")
    n_steps = int(off[-1])
    for k in EPISODE_FIELDS:
        if arrays[f"ep/{k}"].shape[:1] != (e,):
            raise bad(f"ep/{k} has {arrays[f'ep/{k}'].shape[:1]} rows, expected {e}")
    groups = [("step", STEP_FIELDS)]
    if "img/rgb" in arrays:
        groups.append(("img", IMAGE_FIELDS))
    for prefix, spec in groups:
        for k in spec:
            key = f"{prefix}/{k}"
            if key not in arrays:
                raise bad(f"missing array {key}")
            if arrays[key].shape[:1] != (n_steps,):
                raise bad(f"{key} has {arrays[key].shape[:1]} rows, step_offset says {n_steps}")
    eps = []
    for i in range(e):
        a, b = int(off[i]), int(off[i + 1])
        images = None
        if "img/rgb" in arrays:
            images = {k: arrays[f"img/{k}"][a:b] for k in IMAGE_FIELDS}
            images["semantic"] = images["semantic"].astype(np.int32)
        eps.append(Episode(
            index=int(arrays["index"][i]),
            fields={k: arrays[f"ep/{k}"][i] for k in EPISODE_FIELDS},
            steps={k: arrays[f"step/{k}"][a:b] for k in STEP_FIELDS},
            meta=metas[i], images=images, shard=where))
    return eps


def write_shard(path: str, episodes: Sequence[Episode]) -> tuple[str, int]:
    """Atomically write one shard; returns (sha256, bytes)."""
    return write_npz(path, pack_episodes(episodes))


def read_shard(path: str, sha256: str | None = None, images: bool = True) -> list[Episode]:
    """Episodes of one shard file, sha256-checked when given. Raises ShardError naming the file
    and the reason (missing, truncated, checksum mismatch, not a zip, inconsistent arrays)."""
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise ShardError(f"shard {name}: file is missing ({path})")
    with open(path, "rb") as f:
        raw = f.read()
    if sha256 is not None and sha256_bytes(raw) != sha256:
        raise ShardError(f"shard {name}: sha256 mismatch (corrupt or truncated: {len(raw)} bytes on disk)")
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            keys = [k for k in z.files if images or not k.startswith("img/")]
            arrays = {k: np.asarray(z[k]) for k in keys}
    except (zipfile.BadZipFile, ValueError, EOFError, OSError, KeyError) as err:
        raise ShardError(f"shard {name}: unreadable ({type(err).__name__}: {err})") from None
    return unpack_episodes(arrays, name)


# ---------------------------------------------------------------------------------------------
# Manifest
# ---------------------------------------------------------------------------------------------


def manifest_path(root: str) -> str:
    return os.path.join(root, MANIFEST)


def save_manifest(root: str, m: Manifest) -> None:
    write_json(manifest_path(root), m.to_dict())


def load_manifest(root: str) -> Manifest:
    p = manifest_path(root)
    if not os.path.isfile(p):
        raise DatasetError(f"{root}: no {MANIFEST} (not a vln_jax dataset folder)")
    try:
        with open(p) as f:
            doc = json.load(f)
        if doc.get("format") != FORMAT:
            raise DatasetError(f"{p}: format {doc.get('format')!r}, expected {FORMAT!r}")
        shards = [ShardInfo(**s) for s in doc["shards"]]
        m = Manifest(doc["config"], doc["config_hash"], doc["vocab_sha256"], shards, bool(doc["complete"]))
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise DatasetError(f"{p}: invalid manifest ({type(err).__name__}: {err})") from None
    if config_hash(m.config) != m.config_hash:
        raise DatasetError(f"{p}: config_hash does not match its config (edited by hand?)")
    return m


def load_dataset(root: str, images: bool = True) -> tuple[list[Episode], list[str]]:
    """Every episode of a dataset folder in order, and a list of errors (one per bad shard,
    naming the shard and the reason); the good shards still load."""
    m = load_manifest(root)
    eps: list[Episode] = []
    errors: list[str] = []
    for s in m.shards:
        if not s.file:  # a chunk that kept no episode
            continue
        try:
            got = read_shard(os.path.join(root, s.file), s.sha256, images=images)
            if len(got) != s.episodes:
                raise ShardError(f"shard {s.file}: {len(got)} episodes, manifest says {s.episodes}")
            eps.extend(got)
        except ShardError as err:
            errors.append(str(err))
    return eps, errors
