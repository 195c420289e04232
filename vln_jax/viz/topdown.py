"""Top-down map of a house: rooms coloured and named, walls, doors, objects labelled."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.patches as mpatches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vln_jax.world.scene import House  # noqa: E402


def draw_house(ax: plt.Axes, house: House, labels: bool = True) -> None:
    for r in house.rooms:
        x0, y0, x1, y1 = r.rect
        ax.add_patch(
            mpatches.Rectangle((x0, y0), x1 - x0, y1 - y0, color=r.floor_rgb, alpha=0.55, lw=0)
        )
        if labels:
            ax.text(
                (x0 + x1) / 2,
                y1 - 0.35,
                r.name.replace("_", " "),
                ha="center",
                va="top",
                fontsize=8,
                weight="bold",
                color="black",
                bbox=dict(fc="white", ec="none", alpha=0.6, pad=1),
            )
    for w in house.walls:
        (cx, cy, cz), (hx, hy, hz) = w.center, w.size
        if cz - hz > 0.5:  # lintel above a doorway
            continue
        ax.add_patch(mpatches.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="0.15", lw=0))
    for o in house.objects:
        for p in o.parts:
            if p.kind == "box":
                (cx, cy, _), (hx, hy, _) = p.center, p.size
                ax.add_patch(
                    mpatches.Rectangle(
                        (cx - hx, cy - hy), 2 * hx, 2 * hy, fc=p.rgb, ec="0.3", lw=0.3
                    )
                )
            else:
                ax.add_patch(mpatches.Circle(p.center[:2], p.size[0], fc=p.rgb, ec="0.3", lw=0.3))
        if labels:
            ax.text(
                o.center[0],
                o.center[1],
                o.name,
                ha="center",
                va="center",
                fontsize=5.5,
                color="black",
                bbox=dict(fc="white", ec="none", alpha=0.5, pad=0.5),
            )


def save_map(
    house: House,
    path: str,
    *,
    paths: Sequence[np.ndarray] = (),
    path_labels: Sequence[str] = (),
    poses: np.ndarray | None = None,
    free: np.ndarray | None = None,
    origin: np.ndarray | None = None,
    cell_size: float = 0.1,
    title: str | None = None,
) -> None:
    """Write a PNG map. ``paths``: [L, 2] xy polylines; ``poses``: [K, 3] (x, y, yaw) arrows;
    ``free``/``origin``: an occupancy grid drawn faintly underneath."""
    x0, y0, x1, y1 = house.bounds
    scale = 0.75
    fig, ax = plt.subplots(
        figsize=(max(4.0, (x1 - x0) * scale + 1), max(4.0, (y1 - y0) * scale + 1)), dpi=130
    )
    if free is not None and origin is not None:
        g = free.shape[0]
        ext = (origin[0], origin[0] + g * cell_size, origin[1], origin[1] + g * cell_size)
        ax.imshow(
            np.where(free.T, 1.0, np.nan),
            extent=ext,
            origin="lower",
            cmap="Greens",
            vmin=0,
            vmax=3,
            alpha=0.5,
        )
    draw_house(ax, house)
    for k, p in enumerate(paths):
        lab = path_labels[k] if k < len(path_labels) else None
        ax.plot(p[:, 0], p[:, 1], lw=1.6, label=lab)
    if poses is not None:
        for x, y, yaw in poses:
            ax.arrow(x, y, 0.4 * np.cos(yaw), 0.4 * np.sin(yaw), width=0.04, color="crimson")
    if path_labels:
        ax.legend(loc="upper right", fontsize=7)
    ax.set_xlim(x0 - 0.3, x1 + 0.3)
    ax.set_ylim(y0 - 0.3, y1 + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        title or f"house seed {house.seed}: {len(house.rooms)} rooms, {len(house.objects)} objects",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
