"""The VLN-Go2-Matterport folder format: export and import (also of the source work's folders).

One folder per episode:
    instructions.txt        one line
    actions.txt             "Move forward" / "Turn left" / "Turn right", one per line
    rgbs/rgb_{t}.png        uint8 RGB, frame t = the observation after action t
    depths/depth_{t}.npy    float32 metres
Frames are ordered by their number, never as text (the source work's loader sorted rgb_10
before rgb_2). A malformed folder is reported with the episode and the reason, and the rest of
the dataset still loads.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

ACTION_STRINGS = ("Move forward", "Turn left", "Turn right")
_RGB = re.compile(r"^rgb_(\d+)\.png$")
_DEPTH = re.compile(r"^depth_(\d+)\.npy$")


class EpisodeFormatError(ValueError):
    """A malformed episode folder; the message names the folder and the reason."""


@dataclass(frozen=True)
class Go2Episode:
    path: str
    instruction: str
    actions: tuple[str, ...]
    rgbs: np.ndarray  # [T, H, W, 3] uint8
    depths: np.ndarray  # [T, H, W] float32 metres


def numbered(folder: str, pattern: re.Pattern) -> list[tuple[int, str]]:
    """(number, filename) of the files matching ``pattern``, sorted by number."""
    out = []
    for name in os.listdir(folder):
        m = pattern.match(name)
        if m:
            out.append((int(m.group(1)), name))
    return sorted(out)


def write_episode(path: str, instruction: str, actions: Sequence[str], rgbs: np.ndarray, depths: np.ndarray) -> str:
    """Write one episode folder atomically (temp folder + rename). Returns ``path``."""
    rgbs, depths = np.asarray(rgbs), np.asarray(depths)
    if "\n" in instruction.strip() or not instruction.strip():
        raise ValueError(f"{path}: the instruction must be one non-empty line")
    for a in actions:
        if a not in ACTION_STRINGS:
            raise ValueError(f"{path}: unknown action {a!r}; accepted: {list(ACTION_STRINGS)}")
    if not (len(actions) == len(rgbs) == len(depths)):
        raise ValueError(f"{path}: {len(actions)} actions, {len(rgbs)} rgb and {len(depths)} depth frames")
    if rgbs.dtype != np.uint8 or rgbs.ndim != 4 or rgbs.shape[-1] != 3:
        raise ValueError(f"{path}: rgbs must be uint8 [T, H, W, 3], got {rgbs.dtype} {rgbs.shape}")
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp_", dir=parent)
    try:
        os.makedirs(os.path.join(tmp, "rgbs"))
        os.makedirs(os.path.join(tmp, "depths"))
        with open(os.path.join(tmp, "instructions.txt"), "w") as f:
            f.write(instruction.strip() + "\n")
        with open(os.path.join(tmp, "actions.txt"), "w") as f:
            f.write("".join(a + "\n" for a in actions))
        for t in range(len(actions)):
            cv2.imwrite(os.path.join(tmp, "rgbs", f"rgb_{t}.png"), cv2.cvtColor(rgbs[t], cv2.COLOR_RGB2BGR))
            np.save(os.path.join(tmp, "depths", f"depth_{t}.npy"), depths[t].astype(np.float32))
        if os.path.exists(path):
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_episode(path: str) -> Go2Episode:
    name = os.path.basename(os.path.normpath(path))

    def bad(reason: str) -> EpisodeFormatError:
        return EpisodeFormatError(f"episode {name!r} ({path}): {reason}")

    for f in ("instructions.txt", "actions.txt", "rgbs", "depths"):
        if not os.path.exists(os.path.join(path, f)):
            raise bad(f"missing {f}")
    with open(os.path.join(path, "instructions.txt")) as f:
        lines = [ln.strip() for ln in f.read().splitlines() if ln.strip()]
    if len(lines) != 1:
        raise bad(f"instructions.txt must hold one line, it holds {len(lines)}")
    with open(os.path.join(path, "actions.txt")) as f:
        actions = [ln.strip() for ln in f.read().splitlines() if ln.strip()]
    for k, a in enumerate(actions):
        if a not in ACTION_STRINGS:
            raise bad(f"actions.txt line {k + 1}: unknown action {a!r} (accepted: {list(ACTION_STRINGS)})")
    rgb_files = numbered(os.path.join(path, "rgbs"), _RGB)
    depth_files = numbered(os.path.join(path, "depths"), _DEPTH)
    for kind, files in (("rgb", rgb_files), ("depth", depth_files)):
        nums = [n for n, _ in files]
        if nums != list(range(len(nums))):
            missing = sorted(set(range(max(nums, default=-1) + 1)) - set(nums))
            raise bad(f"{kind} frames are not numbered 0..{len(nums) - 1} (missing {missing[:5]})")
    if not (len(actions) == len(rgb_files) == len(depth_files)):
        raise bad(f"{len(actions)} actions but {len(rgb_files)} rgb and {len(depth_files)} depth frames")
    rgbs, depths = [], []
    for (_, rf), (_, df) in zip(rgb_files, depth_files):
        im = cv2.imread(os.path.join(path, "rgbs", rf), cv2.IMREAD_COLOR)
        if im is None:
            raise bad(f"rgbs/{rf} is not a readable PNG")
        try:
            d = np.load(os.path.join(path, "depths", df), allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise bad(f"depths/{df} is not a readable .npy ({e})") from None
        if d.ndim != 2 or d.shape != im.shape[:2]:
            raise bad(f"depths/{df} has shape {d.shape}, rgb frame is {im.shape[:2]}")
        rgbs.append(cv2.cvtColor(im, cv2.COLOR_BGR2RGB))
        depths.append(d.astype(np.float32))
    if not rgbs:
        raise bad("no frames")
    return Go2Episode(path, lines[0], tuple(actions), np.stack(rgbs), np.stack(depths))


def read_dataset(root: str) -> tuple[list[Go2Episode], list[str]]:
    """Every episode folder under ``root`` (sorted by name, numbers as numbers); returns
    (episodes, errors) where each error names the episode and the reason."""
    if not os.path.isdir(root):
        raise FileNotFoundError(f"dataset folder {root!r} does not exist")
    key = lambda s: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]
    eps, errors = [], []
    for name in sorted(os.listdir(root), key=key):
        p = os.path.join(root, name)
        if not os.path.isdir(p) or name.startswith("."):
            continue
        try:
            eps.append(read_episode(p))
        except EpisodeFormatError as e:
            errors.append(str(e))
    return eps, errors
