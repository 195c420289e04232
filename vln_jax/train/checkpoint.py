"""Checkpoints: safetensors + JSON, written atomically, verified on load (DESIGN.md 6 and 10).

Layout of one checkpoint (``dir/ckpt_{step:08d}/`` or ``dir/{tag}/``)::

    params.safetensors     every params leaf, keyed by its '/'-joined pytree key path
    opt_state.safetensors  the same for the optimizer state (``step``, ``mu/...``, ``nu/...``)
    config.json            the full config dict (``vln_jax.config.to_dict``)
    manifest.json          format/version, step, tag, per-file sha256 / size / array count,
                           the arrays' shapes and dtypes, and ``extra`` (rng key, data-iterator
                           position, best validation loss, ...)
    <attachments>          optional further files of the run's state (``save(attachments=...)``,
                           e.g. a DAgger run's buffer), each with its sha256 / size in the
                           manifest's ``attachments``

Usage::

    save(run_dir, step, params, opt_state, cfg, extra={"rng": key, "batch_index": i})
    path = latest(run_dir)                      # newest complete, verified step checkpoint
    params, opt_state, cfg_dict, extra = load(path, params, opt_state)   # templates
    params, cfg_dict, extra = load_params(path, params)   # inference: no optimizer state needed
    check_config(cfg_dict, to_dict(cfg))        # refuse a checkpoint of another preset

Atomicity: everything is written (and fsynced) into ``dir/.tmp-<name>-<random>/``, the
manifest last, and the folder is then renamed into place with ``os.replace``; a killed run
leaves at most a ``.tmp-*`` folder, which :func:`latest` ignores. :func:`load` checks the
sha256 of every file before parsing it, then every key, shape and dtype against the templates,
so a resumed run continues bit-exactly or fails with a :class:`CheckpointError` naming the file
and what differs. Loading never unpickles anything. Attachments are written into the same
temporary folder (so they appear with the checkpoint or not at all) and checked by
:func:`attachment` when read: a corrupt one is an error naming it, not a reason for
:func:`latest` to fall back silently to an older checkpoint.

``extra`` must be JSON-serialisable, except that numpy / jax arrays (e.g. a legacy
``jax.random.PRNGKey`` or ``jax.random.key_data(key)``) are stored exactly as tagged lists and
come back as ``np.ndarray`` with their dtype and shape. bfloat16 leaves are stored as uint16
bit patterns (safetensors' numpy loader has no BF16) and restored as bfloat16.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import shutil
import uuid
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
from safetensors.numpy import load as _st_load
from safetensors.numpy import save as _st_save

PyTree = Any

FORMAT = "vln_jax.checkpoint"
VERSION = 1
PARAMS_FILE = "params.safetensors"
OPT_FILE = "opt_state.safetensors"
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"
_STEP_RE = re.compile(r"^ckpt_(\d{8,})$")
_TMP_PREFIX = ".tmp-"
_RESERVED = frozenset((PARAMS_FILE, OPT_FILE, CONFIG_FILE, MANIFEST_FILE))

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt, truncated, or does not match what is loading it."""


# ------------------------------------------------------------------------------- pytrees


def _key_str(k: Any) -> str:
    if isinstance(k, jax.tree_util.DictKey):
        return str(k.key)
    if isinstance(k, jax.tree_util.GetAttrKey):
        return k.name
    if isinstance(k, jax.tree_util.SequenceKey):
        return str(k.idx)
    if isinstance(k, jax.tree_util.FlattenedIndexKey):
        return str(k.key)
    return str(k)


def _flatten(tree: PyTree, what: str) -> tuple[list[str], list[Any], Any]:
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    names: list[str] = []
    leaves: list[Any] = []
    for path, leaf in leaves_with_path:
        name = "/".join(_key_str(k) for k in path) or "."
        names.append(name)
        leaves.append(leaf)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CheckpointError(f"{what}: key paths {dup} are ambiguous once '/'-joined")
    return names, leaves, treedef


def _leaf_shape_dtype(leaf: Any) -> tuple[tuple[int, ...], np.dtype]:
    if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):  # arrays, ShapeDtypeStruct
        return tuple(int(d) for d in leaf.shape), np.dtype(leaf.dtype)
    a = np.asarray(leaf)
    return a.shape, a.dtype


def _to_numpy(leaf: Any, what: str, name: str) -> np.ndarray:
    if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        raise CheckpointError(
            f"{what}: {name} is a typed PRNG key; store jax.random.key_data(key) instead"
        )
    return np.asarray(jax.device_get(leaf), order="C")  # keeps 0-d arrays 0-d


def _encode_tree(tree: PyTree, what: str) -> tuple[bytes, dict[str, Any]]:
    names, leaves, _ = _flatten(tree, what)
    tensors: dict[str, np.ndarray] = {}
    arrays: dict[str, Any] = {}
    for name, leaf in zip(names, leaves):
        a = _to_numpy(leaf, what, name)
        arrays[name] = {"shape": list(a.shape), "dtype": a.dtype.name}
        if a.dtype == ml_dtypes.bfloat16:
            a = a.view(np.uint16)
        tensors[name] = a
    return _st_save(tensors), arrays


# ------------------------------------------------------------------------------- files


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write(path: str, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.ndarray, jax.Array, np.generic)):
        a = _to_numpy(o, "extra", "value")
        return {"__ndarray__": a.tolist(), "dtype": a.dtype.name, "shape": list(a.shape)}
    raise TypeError(f"extra: {type(o).__name__} is not JSON-serialisable")


def _json_hook(d: dict[str, Any]) -> Any:
    if set(d) == {"__ndarray__", "dtype", "shape"}:
        return np.asarray(d["__ndarray__"], dtype=np.dtype(d["dtype"])).reshape(d["shape"])
    return d


def _config_dict(config: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if not isinstance(config, dict):
        raise CheckpointError(f"config: expected a config dataclass or dict, got {type(config)}")
    return json.loads(json.dumps(config))  # tuples -> lists, as they come back from disk


# ------------------------------------------------------------------------------- save


def _plain_name(name: Any) -> bool:
    """A file / folder name: not empty, not hidden, no path separator."""
    return isinstance(name, str) and bool(name) and not name.startswith(".") and "/" not in name \
        and os.sep not in name


def _fsync_file(path: str) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _step_dirs(directory: str) -> list[tuple[int, str]]:
    out = []
    if not os.path.isdir(directory):
        return out
    for name in os.listdir(directory):
        m = _STEP_RE.match(name)
        if m and os.path.isdir(os.path.join(directory, name)):
            out.append((int(m.group(1)), os.path.join(directory, name)))
    return sorted(out)


def save(
    directory: str,
    step: int,
    params: PyTree,
    opt_state: PyTree,
    config: Any,
    extra: dict[str, Any] | None = None,
    *,
    keep: int | None = 3,
    tag: str | None = None,
    attachments: Mapping[str, Callable[[str], None]] | None = None,
) -> str:
    """Write a checkpoint atomically and return its folder.

    ``dir/ckpt_{step:08d}/`` unless ``tag`` (e.g. ``"best"``) names the folder ``dir/{tag}/``,
    replacing an earlier one of that tag. After a step checkpoint only the newest ``keep`` step
    checkpoints are kept (``keep=None``: all); tagged folders are never pruned.
    ``attachments``: ``{file name: write(path)}``, each called to write its file into the
    checkpoint's temporary folder (streamed by the caller: nothing is held here); read them
    back with :func:`attachment`.
    """
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise CheckpointError(f"step={step!r}: must be an integer >= 0")
    step = int(step)
    if keep is not None and (isinstance(keep, bool) or not isinstance(keep, int) or keep < 1):
        raise CheckpointError(f"keep={keep!r}: must be an integer >= 1 or None")
    if tag is not None:
        if not _plain_name(tag) or _STEP_RE.match(tag):
            raise CheckpointError(
                f"tag={tag!r}: must be a plain folder name, not hidden and not ckpt_<digits>"
            )
    if extra is not None and not isinstance(extra, dict):
        raise CheckpointError(f"extra: expected a dict or None, got {type(extra).__name__}")
    attachments = dict(attachments or {})
    for fname in attachments:
        if not _plain_name(fname) or fname in _RESERVED:
            raise CheckpointError(f"attachment {fname!r}: must be a plain file name other than "
                                  f"{sorted(_RESERVED)}")
    name = tag if tag is not None else f"ckpt_{step:08d}"

    params_bytes, params_arrays = _encode_tree(params, PARAMS_FILE)
    opt_bytes, opt_arrays = _encode_tree(opt_state, OPT_FILE)
    config_bytes = json.dumps(_config_dict(config), indent=2, sort_keys=True).encode()
    try:
        extra_json = json.loads(json.dumps(extra or {}, default=_json_default))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"extra: {e}") from e

    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f"{_TMP_PREFIX}{name}-{uuid.uuid4().hex[:8]}")
    os.makedirs(tmp)
    try:
        files: dict[str, Any] = {}
        for fname, data, arrays in (
            (PARAMS_FILE, params_bytes, params_arrays),
            (OPT_FILE, opt_bytes, opt_arrays),
            (CONFIG_FILE, config_bytes, None),
        ):
            _write(os.path.join(tmp, fname), data)
            entry: dict[str, Any] = {
                "sha256": hashlib.sha256(data).hexdigest(),
                "bytes": len(data),
            }
            if arrays is not None:
                entry["array_count"] = len(arrays)
                entry["arrays"] = arrays
            files[fname] = entry
        attached: dict[str, Any] = {}
        for fname, write in attachments.items():
            fpath = os.path.join(tmp, fname)
            write(fpath)
            _fsync_file(fpath)
            attached[fname] = {"sha256": _sha256(fpath), "bytes": os.path.getsize(fpath)}
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "step": step,
            "tag": tag,
            "files": files,
            "array_count": len(params_arrays) + len(opt_arrays),
            "extra": extra_json,
        }
        if attached:
            manifest["attachments"] = attached
        _write(os.path.join(tmp, MANIFEST_FILE), json.dumps(manifest, indent=2).encode())
        _fsync_dir(tmp)

        final = os.path.join(directory, name)
        old = None
        if os.path.exists(final):  # re-saving a tag (or a step): move the old one aside first
            old = os.path.join(directory, f"{_TMP_PREFIX}old-{name}-{uuid.uuid4().hex[:8]}")
            os.replace(final, old)
        os.replace(tmp, final)
        _fsync_dir(directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)

    if tag is None and keep is not None:
        for _, path in _step_dirs(directory)[:-keep]:
            shutil.rmtree(path, ignore_errors=True)
    return final


# ------------------------------------------------------------------------------- verify / scan


def read_manifest(path: str) -> dict[str, Any]:
    mpath = os.path.join(path, MANIFEST_FILE)
    if not os.path.isfile(mpath):
        raise CheckpointError(f"{path}: {MANIFEST_FILE} is missing (incomplete checkpoint)")
    try:
        with open(mpath, "rb") as f:
            manifest = json.loads(f.read().decode(), object_hook=_json_hook)
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: {MANIFEST_FILE} is not valid JSON ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise CheckpointError(f"{path}: {MANIFEST_FILE} is not a {FORMAT} manifest")
    if manifest.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: {MANIFEST_FILE} has version {manifest.get('version')!r}, "
            f"this code reads version {VERSION}"
        )
    for key in ("step", "files", "extra"):
        if key not in manifest:
            raise CheckpointError(f"{path}: {MANIFEST_FILE} lacks {key!r}")
    return manifest


def _verify_file(path: str, fname: str, entry: dict[str, Any]) -> str:
    """``path/fname`` exists with the manifest ``entry``'s size and sha256; returns its path."""
    fpath = os.path.join(path, fname)
    if not os.path.isfile(fpath):
        raise CheckpointError(f"{fname}: missing from {path}")
    size = os.path.getsize(fpath)
    if size != entry["bytes"]:
        raise CheckpointError(
            f"{fname}: {size} bytes, manifest says {entry['bytes']} (truncated or corrupt)"
            f" in {path}"
        )
    digest = _sha256(fpath)
    if digest != entry["sha256"]:
        raise CheckpointError(
            f"{fname}: sha256 {digest[:12]}... does not match the manifest's "
            f"{entry['sha256'][:12]}... (corrupt) in {path}"
        )
    return fpath


def _verify_files(path: str, manifest: dict[str, Any], fnames: tuple[str, ...]) -> None:
    for fname in fnames:
        entry = manifest["files"].get(fname)
        if entry is None:
            raise CheckpointError(f"{path}: {MANIFEST_FILE} does not list {fname}")
        _verify_file(path, fname, entry)


def verify(path: str, *, opt_state: bool = True) -> dict[str, Any]:
    """Check the manifest and every file's size and sha256; return the manifest.
    ``opt_state=False``: the optimizer state is not checked and may be absent (inference, see
    :func:`load_params`)."""
    manifest = read_manifest(path)
    _verify_files(path, manifest, (PARAMS_FILE, OPT_FILE, CONFIG_FILE) if opt_state else (PARAMS_FILE, CONFIG_FILE))
    return manifest


def attachments(path: str) -> list[str]:
    """The attachment file names the checkpoint folder ``path``'s manifest lists."""
    return sorted(read_manifest(path).get("attachments", {}))


def attachment(path: str, fname: str) -> str:
    """The path of the attachment ``fname`` of the checkpoint folder ``path``, after checking
    its size and sha256 against the manifest. Raises :class:`CheckpointError` naming the file
    when it is not listed, missing, truncated or corrupt."""
    entry = read_manifest(path).get("attachments", {}).get(fname)
    if entry is None:
        raise CheckpointError(f"{fname}: not an attachment of {path} (its {MANIFEST_FILE} lists "
                              f"{attachments(path) or 'none'})")
    return _verify_file(path, fname, entry)


def scan(directory: str, *, tagged: bool = False) -> tuple[list[str], list[tuple[str, str]]]:
    """``(good, skipped)``: verified step checkpoints oldest first, and ``(path, reason)`` for
    every step checkpoint (or ``.tmp-*`` leftover) that is incomplete or corrupt.
    ``tagged=True`` also considers tagged folders (ordered by their manifest's step)."""
    good: list[tuple[int, str, str]] = []
    skipped: list[tuple[str, str]] = []
    if not os.path.isdir(directory):
        return [], []
    for name in sorted(os.listdir(directory)):
        path = os.path.join(directory, name)
        if not os.path.isdir(path):
            continue
        if name.startswith(_TMP_PREFIX):
            skipped.append((path, "temporary folder of an unfinished save"))
            continue
        if not _STEP_RE.match(name) and not tagged:
            continue
        try:
            manifest = verify(path)
        except CheckpointError as e:
            if _STEP_RE.match(name) or os.path.exists(os.path.join(path, MANIFEST_FILE)):
                skipped.append((path, str(e)))
            continue
        good.append((int(manifest["step"]), name, path))
    return [p for _, _, p in sorted(good)], skipped


def latest(directory: str, *, tagged: bool = False) -> str | None:
    """The newest complete, verified step checkpoint in ``directory`` (None if there is none).

    Incomplete or corrupt ones are skipped and logged (``scan`` returns them as a list)."""
    good, skipped = scan(directory, tagged=tagged)
    for path, reason in skipped:
        log.warning("checkpoint skipped: %s: %s", path, reason)
    return good[-1] if good else None


# ------------------------------------------------------------------------------- load


def _decode_tree(path: str, fname: str, template: PyTree, manifest: dict[str, Any]) -> PyTree:
    try:
        with open(os.path.join(path, fname), "rb") as f:
            tensors = _st_load(f.read())
    except Exception as e:  # safetensors raises its own SafetensorError
        raise CheckpointError(f"{fname}: cannot be parsed ({e}) in {path}") from e
    meta = manifest["files"][fname].get("arrays", {})
    names, leaves, treedef = _flatten(template, fname)
    missing = [n for n in names if n not in tensors]
    unexpected = sorted(set(tensors) - set(names))
    if missing or unexpected:
        raise CheckpointError(
            f"{fname}: keys differ from the template: missing {missing[:10]}"
            f"{' ...' if len(missing) > 10 else ''}, unexpected {unexpected[:10]}"
            f"{' ...' if len(unexpected) > 10 else ''} ({len(missing)} / {len(unexpected)})"
        )
    out, errors = [], []
    for name, leaf in zip(names, leaves):
        a = tensors[name]
        saved_dtype = meta.get(name, {}).get("dtype", a.dtype.name)
        if saved_dtype == "bfloat16":
            a = a.view(ml_dtypes.bfloat16)
        shape, dtype = _leaf_shape_dtype(leaf)
        if tuple(a.shape) != shape:
            errors.append(f"{name} has shape {tuple(a.shape)}, expected {shape}")
        elif a.dtype != dtype:
            errors.append(f"{name} has dtype {a.dtype}, expected {dtype}")
        else:
            out.append(jnp.asarray(a))
    if errors:  # every differing leaf, so one failed resume shows the whole story
        more = f"; ... ({len(errors)} leaves differ)" if len(errors) > 10 else ""
        raise CheckpointError(f"{fname}: " + "; ".join(errors[:10]) + more)
    return jax.tree_util.tree_unflatten(treedef, out)


def load(
    path: str, params_template: PyTree, opt_template: PyTree
) -> tuple[PyTree, PyTree, dict[str, Any], dict[str, Any]]:
    """``(params, opt_state, config_dict, extra)`` from a checkpoint folder, nested like the
    templates (any pytrees of arrays or ``jax.ShapeDtypeStruct``); every file's sha256 and every
    key, shape and dtype are checked first. Raises :class:`CheckpointError`."""
    manifest = verify(path)
    params = _decode_tree(path, PARAMS_FILE, params_template, manifest)
    opt_state = _decode_tree(path, OPT_FILE, opt_template, manifest)
    return params, opt_state, _read_config(path), manifest["extra"]


def load_params(path: str, params_template: PyTree) -> tuple[PyTree, dict[str, Any], dict[str, Any]]:
    """``(params, config_dict, extra)`` for inference: like :func:`load`, but the optimizer state
    is neither read nor required, so a checkpoint folder copied without ``opt_state.safetensors``
    (a third of the size of one with it; enough to evaluate or to ``--init`` a DAgger run, not to
    resume training) loads. The manifest, ``params.safetensors`` and ``config.json`` are checked
    as in :func:`load`. Raises :class:`CheckpointError`."""
    manifest = verify(path, opt_state=False)
    params = _decode_tree(path, PARAMS_FILE, params_template, manifest)
    return params, _read_config(path), manifest["extra"]


def read_config(path: str) -> dict[str, Any]:
    """``config.json`` of the checkpoint folder ``path``, checked against its manifest (size and
    sha256); neither the params nor the optimizer state are read. Raises :class:`CheckpointError`."""
    _verify_files(path, read_manifest(path), (CONFIG_FILE,))
    return _read_config(path)


def _read_config(path: str) -> dict[str, Any]:
    try:
        with open(os.path.join(path, CONFIG_FILE), "rb") as f:
            return json.loads(f.read().decode())
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{CONFIG_FILE}: not valid JSON ({e}) in {path}") from e


# ------------------------------------------------------------------------------- config


def _diff(a: Any, b: Any, prefix: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            name = f"{prefix}.{k}" if prefix else str(k)
            if k not in a:
                out.append(f"{name}: absent in the checkpoint, current {b[k]!r}")
            elif k not in b:
                out.append(f"{name}: saved {a[k]!r}, absent in the current config")
            else:
                _diff(a[k], b[k], name, out)
    elif a != b:
        out.append(f"{prefix}: saved {a!r}, current {b!r}")


def check_config(saved: Any, current: Any, keys: tuple[str, ...] = ("navigator",)) -> None:
    """Raise :class:`CheckpointError` naming every differing field under ``keys`` (top-level
    sections; ``keys=()`` compares everything). Dataclasses or dicts; tuples equal lists."""
    saved_d, current_d = _config_dict(saved), _config_dict(current)
    diffs: list[str] = []
    if keys:
        for k in keys:
            _diff(
                {k: saved_d[k]} if k in saved_d else {},
                {k: current_d[k]} if k in current_d else {},
                "",
                diffs,
            )
    else:
        _diff(saved_d, current_d, "", diffs)
    if diffs:
        raise CheckpointError(
            "checkpoint config differs from the current one (another preset?): " + "; ".join(diffs)
        )
