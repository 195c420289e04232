"""Per-episode figures of a closed-loop run: an mp4 (RGB | depth | map | action probabilities)
and the attention plot (state-to-instruction and state-to-visual attention, action logits)."""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vln_jax.viz.topdown import draw_house  # noqa: E402
from vln_jax.world.scene import House  # noqa: E402

ACTION_NAMES = ("stop", "forward", "left", "right")  # env action order
BAR_LABELS = ("stop", "fwd", "left", "right")  # fit under a bar of the probabilities panel
PANEL = 224  # pixels per video panel


def _figure_to_rgb(fig: plt.Figure) -> np.ndarray:
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()  # [H, W, 3] uint8
    return img


def map_background(house: House, size: int = PANEL) -> tuple[np.ndarray, callable]:
    """The house map as an RGB image [size, size, 3] and a function world xy [.., 2] -> pixel
    (col, row) [.., 2] on it."""
    x0, y0, x1, y1 = house.bounds
    span = max(x1 - x0, y1 - y0) + 0.6
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    fig = plt.figure(figsize=(size / 100, size / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    draw_house(ax, house, labels=False)
    ax.set_xlim(cx - span / 2, cx + span / 2)
    ax.set_ylim(cy - span / 2, cy + span / 2)
    ax.set_axis_off()
    img = _figure_to_rgb(fig)
    plt.close(fig)
    h, w = img.shape[:2]

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64)
        col = (xy[..., 0] - (cx - span / 2)) / span * w
        row = (1.0 - (xy[..., 1] - (cy - span / 2)) / span) * h
        return np.stack([col, row], axis=-1)

    return img, to_px


def depth_to_rgb(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """depth [H, W] metres (NaN invalid) -> [H, W, 3] uint8 (turbo colour map, black = invalid)."""
    d = np.nan_to_num(np.asarray(depth, np.float32), nan=max_depth)
    g = np.clip(d / max_depth * 255.0, 0, 255).astype(np.uint8)
    col = cv2.applyColorMap(g, cv2.COLORMAP_TURBO)[..., ::-1]
    col[~np.isfinite(depth)] = 0
    return col


def probs_panel(probs: np.ndarray, action: int, size: int = PANEL) -> np.ndarray:
    """A bar chart of the 4 action probabilities [4] (the taken action highlighted)."""
    img = np.full((size, size, 3), 255, np.uint8)
    bw = size // 5
    for k, p in enumerate(np.asarray(probs, np.float64)):
        x = 10 + k * (bw + 8)
        top = int(size - 40 - p * (size - 70))
        col = (220, 60, 60) if k == action else (90, 120, 200)
        cv2.rectangle(img, (x, top), (x + bw, size - 40), col, -1)
        cv2.putText(img, BAR_LABELS[k], (x, size - 22), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1)
        cv2.putText(img, f"{p:.2f}", (x, top - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    return img


def write_video(path: str, house: House, rgb: np.ndarray, depth: np.ndarray, xy: np.ndarray,
                probs: np.ndarray, actions: np.ndarray, max_depth: float, goal_xy: np.ndarray | None = None,
                expert_xy: np.ndarray | None = None, fps: float = 2.5) -> str:
    """rgb [T, H, W, 3] uint8, depth [T, H, W] metres: the frame seen before decision t;
    xy [T, 2] robot position at that frame; probs [T, 4]; actions [T] env ids. Writes an mp4
    (``mp4v``) of T frames, each [PANEL, 4 * PANEL] = RGB | depth | map | probabilities."""
    t = len(actions)
    if not (len(rgb) == len(depth) == len(xy) == len(probs) == t):
        raise ValueError(f"write_video: {len(rgb)} rgb, {len(depth)} depth, {len(xy)} poses, "
                         f"{len(probs)} probs and {t} actions must be equal")
    bg, to_px = map_background(house)
    bg = cv2.resize(bg, (PANEL, PANEL))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (4 * PANEL, PANEL))
    if not vw.isOpened():
        raise RuntimeError(f"write_video: OpenCV cannot open {path} for writing (mp4v)")
    trail = to_px(xy).astype(np.int32)  # [T, 2]
    ref = None if expert_xy is None else to_px(expert_xy).astype(np.int32)
    try:
        for k in range(t):
            m = bg.copy()
            if ref is not None:
                cv2.polylines(m, [ref.reshape(-1, 1, 2)], False, (40, 160, 40), 1)
            cv2.polylines(m, [trail[: k + 1].reshape(-1, 1, 2)], False, (200, 30, 30), 2)
            cv2.circle(m, tuple(int(v) for v in trail[k]), 4, (200, 30, 30), -1)
            if goal_xy is not None:
                g = to_px(goal_xy).astype(int)
                cv2.drawMarker(m, (int(g[0]), int(g[1])), (0, 0, 0), cv2.MARKER_STAR, 10, 2)
            panels = [
                cv2.resize(np.asarray(rgb[k], np.uint8), (PANEL, PANEL), interpolation=cv2.INTER_NEAREST),
                cv2.resize(depth_to_rgb(depth[k], max_depth), (PANEL, PANEL), interpolation=cv2.INTER_NEAREST),
                m,
                probs_panel(probs[k], int(actions[k])),
            ]
            frame = np.concatenate(panels, axis=1)
            cv2.putText(frame, f"t={k}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
            vw.write(np.ascontiguousarray(frame[..., ::-1]))
    finally:
        vw.release()
    return path


def save_attention_plot(path: str, lang_attention: np.ndarray, visual_attention: np.ndarray,
                        probs: np.ndarray, tokens: Sequence[str], actions: np.ndarray,
                        title: str = "") -> str:
    """lang_attention [T, N, nh, L], visual_attention [T, N, nh, 2] (state -> [state, visual]),
    probs [T, A]: three panels over the steps of one episode, as in the source work's analysis —
    the last LXRT layer's head-averaged state-to-instruction weights (tokens on the y axis), the
    state-to-visual weight per layer, and the action probabilities with the taken action."""
    la = np.asarray(lang_attention)[:, -1].mean(axis=1)  # [T, L]
    n_tok = len(tokens)
    la = la[:, :n_tok]
    va = np.asarray(visual_attention)[..., 1].mean(axis=2)  # [T, N] weight on the visual token
    t = la.shape[0]
    fig, axes = plt.subplots(3, 1, figsize=(max(6, 0.18 * t + 3), 3 + 0.14 * n_tok + 4),
                             gridspec_kw={"height_ratios": [max(2, 0.14 * n_tok), 1.2, 1.6]})
    ax = axes[0]
    ax.imshow(la.T, aspect="auto", cmap="viridis", interpolation="nearest")
    ax.set_yticks(range(n_tok))
    ax.set_yticklabels(tokens, fontsize=6)
    ax.set_ylabel("instruction token")
    ax.set_title(title or "state -> instruction attention (last LXRT layer, mean over heads)", fontsize=9)
    ax = axes[1]
    for n in range(va.shape[1]):
        ax.plot(va[:, n], marker=".", label=f"layer {n}")
    ax.set_ylim(0, 1)
    ax.set_ylabel("state -> visual")
    ax.legend(fontsize=6, ncol=4)
    ax = axes[2]
    p = np.asarray(probs)
    for k in range(p.shape[1]):
        if np.any(p[:, k] > 0):
            ax.plot(p[:, k], marker=".", label=ACTION_NAMES[k])
    ax.scatter(range(t), [p[i, int(a)] for i, a in enumerate(actions)], s=8, c="k", label="taken")
    ax.set_ylim(0, 1)
    ax.set_xlabel("decision")
    ax.set_ylabel("p(action)")
    ax.legend(fontsize=6, ncol=5)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
