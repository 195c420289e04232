"""Navigation metrics, exactly as defined for the benchmark (host-side numpy on episode results).

Per episode (R2R-style) or per subtask: success (geodesic distance to the goal < D_s at the end),
oracle success (ever < D_s), navigation error NE (geodesic, metres), path length, SPL
= S * l_gt / max(l_gt, l_agent), and the source work's progress (d0 - d_final + 1) / d0, which is
1 on success.

Long-horizon (LH-VLN), M tasks, task j with N_j subtasks and s_{j,i} in {0, 1}:
  SR  = mean_j prod_i s_{j,i}
  ISR = sum_{j,i} s_{j,i} / sum_j N_j
  CSR = mean_j sum_i s_i (1 + (N - 1) s_{i-1}) / N^2            with s_{-1} = 1
  CGT = mean_j sum_i (g_i / sum_k g_k) s_i (1 + (N - 1) s_{i-1}) / N,  g_i = ground-truth steps
  TAR = mean over subtasks of 1 - max(NE - D_s, 0) / max(NE, GT), GT the geodesic distance from
        where the subtask started; 1 if NE = GT = 0, 0 if GT = 0 < NE; subtasks never reached
        count as failures (s = 0, TAR = 0).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SUCCESS_DISTANCE = 1.0  # D_s, metres (geodesic)


def episode_metrics(
    dist_to_goal: np.ndarray, positions: np.ndarray, valid: np.ndarray, gt_length: float,
    d_s: float = SUCCESS_DISTANCE,
) -> dict[str, float]:
    """One episode. dist_to_goal [T] geodesic metres after each step (index 0 = start);
    positions [T, 2] xy metres; valid [T] bool (steps that happened); gt_length the geodesic
    length of the expert route (metres)."""
    valid = np.asarray(valid, bool)
    if not valid.any():
        raise ValueError("episode_metrics: an episode needs at least its start step (valid[0])")
    d = np.asarray(dist_to_goal, np.float64)[valid]
    p = np.asarray(positions, np.float64)[valid]
    d0, ne = float(d[0]), float(d[-1])
    success = ne < d_s
    length = float(np.linalg.norm(np.diff(p, axis=0), axis=-1).sum()) if len(p) > 1 else 0.0
    spl = float(success) * gt_length / max(gt_length, length) if max(gt_length, length) > 0 else float(success)
    progress = 1.0 if success else ((d0 - ne + 1.0) / d0 if d0 > 0 else 0.0)
    return {"success": float(success), "oracle_success": float((d < d_s).any()), "ne": ne,
            "path_length": length, "spl": spl, "progress": progress, "d0": d0}


def aggregate(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    """Mean of every key over episodes (SR = mean success, OSR = mean oracle success, ...)."""
    if not rows:
        return {}
    keys = rows[0].keys()
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out["episodes"] = len(rows)
    return out


def tar(ne: float, gt: float, d_s: float = SUCCESS_DISTANCE) -> float:
    if ne == 0.0 and gt == 0.0:
        return 1.0
    if gt == 0.0:
        return 0.0
    return 1.0 - max(ne - d_s, 0.0) / max(ne, gt)


def long_horizon_metrics(
    successes: Sequence[Sequence[float]], gt_steps: Sequence[Sequence[float]],
    ne: Sequence[Sequence[float | None]], gt_dist: Sequence[Sequence[float | None]],
    d_s: float = SUCCESS_DISTANCE,
) -> dict[str, float]:
    """M tasks. successes[j][i] in {0, 1}; gt_steps[j][i] ground-truth steps of subtask i;
    ne[j][i] / gt_dist[j][i] the subtask's final NE and its start-to-goal geodesic distance, None
    for a subtask never reached (it counts as failed with TAR 0)."""
    if not successes:
        raise ValueError("long_horizon_metrics: no tasks")
    sr, csr, cgt, tars = [], [], [], []
    n_sub = n_succ = 0
    for s_j, g_j, ne_j, gt_j in zip(successes, gt_steps, ne, gt_dist):
        n = len(s_j)
        if n == 0 or not (len(g_j) == len(ne_j) == len(gt_j) == n):
            raise ValueError(f"long_horizon_metrics: task with {n} subtasks has mismatched lists")
        s = np.asarray([float(x) for x in s_j])
        prev = np.concatenate([[1.0], s[:-1]])
        terms = s * (1.0 + (n - 1) * prev)
        g = np.asarray(g_j, np.float64)
        w = g / g.sum() if g.sum() > 0 else np.full(n, 1.0 / n)
        sr.append(float(s.all()))
        csr.append(float(terms.sum() / n**2))
        cgt.append(float((w * terms).sum() / n))
        for nei, gti in zip(ne_j, gt_j):
            tars.append(0.0 if nei is None or gti is None else tar(float(nei), float(gti), d_s))
        n_sub += n
        n_succ += int(s.sum())
    return {"sr": float(np.mean(sr)), "isr": n_succ / n_sub, "csr": float(np.mean(csr)),
            "cgt": float(np.mean(cgt)), "tar": float(np.mean(tars)), "tasks": len(successes),
            "subtasks": n_sub}


def breakdown(rows: Sequence[dict], key: str, fn) -> dict[str, dict]:  # noqa: ANN001
    """Group ``rows`` by ``row[key]`` (e.g. task length 2/3/4, camera mount) and apply ``fn``."""
    groups: dict[str, list] = {}
    for r in rows:
        groups.setdefault(str(r[key]), []).append(r)
    return {k: fn(v) for k, v in sorted(groups.items())}
