"""Evaluation metrics per episode, summaries with breakdowns, and the written report.

Per episode (host numpy, from :func:`vln_jax.eval.closed_loop.episode_results` plus the
subtask index after every decision):

- R2R-style (:func:`r2r_row`): ``vln_jax.nav.metrics.episode_metrics`` (success, oracle
  success, NE, path length, SPL with l_gt = the start-to-goal geodesic distance, the source
  work's progress), plus falls, collisions and decisions.
- Long-horizon (:func:`lh_row`): per navigation subtask i < N: s_i (the env's subtask success,
  set when the agent stops within D_s), NE_i (the geodesic distance when it stopped; for the
  subtask it was still on when the episode ended, the distance at the end; None if never
  reached), GT_i (the geodesic distance to goal i where subtask i started: the start for i = 0,
  the pose of the stop that ended subtask i - 1 otherwise; None if never reached), g_i (the
  expert's recorded actions on subtask i, for CGT). :func:`summarize` feeds these to
  ``metrics.long_horizon_metrics`` (SR, ISR, CSR, CGT, TAR exactly as defined there).
- Both: ``action_counts`` (how often the agent took each action, :func:`action_counts`); the
  summaries give the shares over all decisions (``action_share``), so an agent that spins in
  place (turns, no forward moves, never a Stop) shows at a glance; ``turn_pairs`` (a turn right
  after a turn, and how many of those reversed it, :func:`turn_pairs`), summed into
  ``turn_reversal_share``: ~0 for an agent that sweeps one way, ~1 for one that dithers left /
  right in place (session 45's mirrored pilot).

:func:`summarize` gives the overall numbers and breakdowns by camera mount and (long-horizon)
by task length (2 / 3 / 4 subtasks); :func:`write_markdown` the table; :func:`save_path_map`,
:func:`save_episode_video` and :func:`save_attention` the figures.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from vln_jax.nav import metrics as M
from vln_jax.nav.expert import ACTION_NAMES, LEFT, RIGHT
from vln_jax.sim_jit import sim_jit

R2R_KEYS = ("success", "oracle_success", "ne", "spl", "progress", "path_length", "d0", "fell", "collisions",
            "decisions")
R2R_COLUMNS = (("SR", "success"), ("OSR", "oracle_success"), ("NE (m)", "ne"), ("SPL", "spl"),
               ("progress", "progress"), ("path (m)", "path_length"), ("fell", "fell"))
LH_COLUMNS = (("SR", "sr"), ("ISR", "isr"), ("CSR", "csr"), ("CGT", "cgt"), ("TAR", "tar"),
              ("NE (m)", "ne"), ("path (m)", "path_length"), ("fell", "fell"))


def action_counts(actions: Any) -> dict[str, int]:
    """``{action name: times taken}`` of one episode (``actions`` [T]: env action ids,
    ``expert.STOP`` / ``FORWARD`` / ``LEFT`` / ``RIGHT``)."""
    a = np.asarray(actions, np.int64).ravel()
    if a.size and (a.min() < 0 or a.max() >= len(ACTION_NAMES)):
        raise ValueError(f"actions: ids must be in [0, {len(ACTION_NAMES) - 1}], got {a.min()}..{a.max()}")
    return dict(zip(ACTION_NAMES, map(int, np.bincount(a, minlength=len(ACTION_NAMES)))))


def turn_pairs(actions: Any) -> dict[str, int]:
    """Of one episode's decisions ``actions`` [T] (env ids), ``{"turn_after_turn": turns made
    right after a turn, "reversed": those that turned the other way}``."""
    a = np.asarray(actions, np.int64).ravel()
    turn = (a == LEFT) | (a == RIGHT)  # [T]
    both = turn[1:] & turn[:-1]  # [T-1]
    return {"turn_after_turn": int(both.sum()), "reversed": int((both & (a[1:] != a[:-1])).sum())}


def turn_reversal_share(rows: Sequence[dict]) -> float | None:
    """Over ``rows`` (each with ``turn_pairs``): the share of turns-after-a-turn that reversed it
    (None when no turn followed a turn)."""
    n = sum(r["turn_pairs"]["turn_after_turn"] for r in rows)
    return sum(r["turn_pairs"]["reversed"] for r in rows) / n if n else None


def action_shares(rows: Sequence[dict]) -> dict[str, float]:
    """Each action's share of all decisions of ``rows`` (each with ``action_counts``)."""
    total = {n: sum(r["action_counts"][n] for r in rows) for n in ACTION_NAMES}
    n_all = sum(total.values())
    return {n: (c / n_all if n_all else 0.0) for n, c in total.items()}


def r2r_row(res: dict[str, Any], d_s: float) -> dict[str, Any]:
    """Metrics of one R2R-style episode (``res``: one ``episode_results`` dict)."""
    m = M.episode_metrics(res["dist"], res["xy"], res["valid"], res["gt_length"], d_s)
    m.update(fell=float(res["fell"]), collisions=float(res["collisions"]), decisions=float(len(res["actions"])))
    return {**{k: m[k] for k in R2R_KEYS}, "action_counts": action_counts(res["actions"]),
            "turn_pairs": turn_pairs(res["actions"])}


def lh_row(res: dict[str, Any], subtask: np.ndarray, gt_steps: np.ndarray, d_s: float) -> dict[str, Any]:
    """One long-horizon episode. ``subtask`` [T+1]: the subtask index at the start (0) and after
    every decision; ``gt_steps`` [N] the expert's actions per subtask."""
    valid = np.asarray(res["valid"], bool)
    d = np.asarray(res["dist"], np.float64)[valid]
    s = np.asarray(subtask, np.int64)[valid]
    n = int(res["n_subtasks"])
    cur = int(s[-1])
    succ, ne, gt = [], [], []
    for i in range(n):
        first = np.nonzero(s == i)[0]
        gt_i = float(d[first[0]]) if len(first) else None
        ne_saved = float(res["subtask_ne"][i])
        if math.isfinite(ne_saved):
            ne_i = ne_saved
        elif i == cur and gt_i is not None:
            ne_i = float(d[-1])  # on it when the episode ended (budget / fall): not stopped
        else:
            ne_i = None
        succ.append(float(bool(res["subtask_success"][i])))
        ne.append(ne_i)
        gt.append(gt_i)
    xy = np.asarray(res["xy"], np.float64)[valid]
    length = float(np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum()) if len(xy) > 1 else 0.0
    tars = [0.0 if a is None or b is None else M.tar(a, b, d_s) for a, b in zip(ne, gt)]
    return {"success": float(all(succ)), "subtask_success": succ, "subtask_ne": ne, "subtask_gt": gt,
            "gt_steps": [float(g) for g in gt_steps[:n]], "subtask_tar": tars, "n_subtasks": n,
            "path_length": length, "fell": float(res["fell"]), "collisions": float(res["collisions"]),
            "decisions": float(len(res["actions"])), "action_counts": action_counts(res["actions"]),
            "turn_pairs": turn_pairs(res["actions"])}


def _mean(rows: Sequence[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


def r2r_summary(rows: Sequence[dict]) -> dict[str, Any]:
    return {**M.aggregate([{k: r[k] for k in R2R_KEYS} for r in rows]), "action_share": action_shares(rows),
            "turn_reversal_share": turn_reversal_share(rows)}


def lh_summary(rows: Sequence[dict], d_s: float) -> dict[str, Any]:
    out = M.long_horizon_metrics([r["subtask_success"] for r in rows], [r["gt_steps"] for r in rows],
                                 [r["subtask_ne"] for r in rows], [r["subtask_gt"] for r in rows], d_s)
    for k in ("path_length", "fell", "collisions", "decisions"):
        out[k] = _mean(rows, k)
    reached = [float(x) for r in rows for x in r["subtask_ne"] if x is not None]
    out["ne"] = float(np.mean(reached)) if reached else None  # mean final NE of the subtasks reached
    out["episodes"] = len(rows)
    out["action_share"] = action_shares(rows)
    out["turn_reversal_share"] = turn_reversal_share(rows)
    return out


def summarize(rows: Sequence[dict], long_horizon: bool, d_s: float) -> dict[str, Any]:
    """Overall metrics and breakdowns (``rows`` carry ``mount`` and, long-horizon, ``n_subtasks``)."""
    fn = (lambda g: lh_summary(g, d_s)) if long_horizon else r2r_summary
    out = {"overall": fn(rows), "by_mount": M.breakdown(rows, "mount", fn)}
    if long_horizon:
        out["by_task_length"] = M.breakdown(rows, "n_subtasks", fn)
    return out


def finite(x: Any) -> bool:
    """Every number in a nested summary is finite (None allowed)."""
    if isinstance(x, dict):
        return all(finite(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return all(finite(v) for v in x)
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return math.isfinite(x)
    return True


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]],
                   fmt: Callable[[Any], str] = _fmt) -> list[str]:
    """The lines of a Markdown table, each cell written by ``fmt`` (floats to 3 decimals)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return lines


def write_markdown(path: str, results: dict[str, Any]) -> str:
    """The results table (overall, per mount, per task length) with the run's facts and notes."""
    s = results["summary"]
    lh = results["long_horizon"]
    cols = LH_COLUMNS if lh else R2R_COLUMNS
    header = ["agent", "split", "group", "episodes", *[c for c, _ in cols]]
    agent, split = results["agent"], results["split"]

    def row(group: str, m: dict) -> list:
        return [agent, split, group, m["episodes"], *[m[k] for _, k in cols]]

    body = [row("all", s["overall"])]
    body += [row(f"mount={k}", v) for k, v in s["by_mount"].items()]
    if lh:
        body += [row(f"{k} subtasks", v) for k, v in s["by_task_length"].items()]
    if results.get("expert_recorded"):
        body.append(["expert (dataset, recorded)", split, "all", *row("", results["expert_recorded"])[3:]])
    h = results["houses"]
    lines = [f"# Closed-loop evaluation: {agent} on {split}", ""]
    lines += [f"- dataset: `{results['data']}` ({results['episodes']} of {results['available']} episodes, "
              f"dataset_hash `{results['dataset_hash'][:16]}`)",
              f"- checkpoint: `{results.get('checkpoint') or '-'}`",
              f"- task: {'long-horizon (4 actions, stop ends a subtask)' if lh else 'R2R-style (3 actions, ends on arrival)'}"
              f"; success distance D_s = {results['success_distance']} m (geodesic); "
              f"{results['decisions']} decisions max",
              f"- houses: {len(h['eval'])} evaluation houses; training houses "
              + ("unknown (the checkpoint's run config does not record them)" if h["train_known"] is False
                 else ("n/a (baseline agent)" if h["train_known"] is None
                       else f"known ({h['train_count']}), overlap with evaluation houses: {len(h['overlap'])}")),
              f"- locomotion policy: `{results['policy']}`", ""]
    lines += markdown_table(header, body)
    lines += ["", "SR/OSR/SPL/progress/fell are fractions of episodes; NE and path in metres. The expert row is "
              "the dataset's recorded expert on the same episodes (datasets keep successful expert episodes "
              "unless generated with keep_failures)."]
    if lh:
        lines += ["ISR, CSR, CGT and TAR as defined in `vln_jax/nav/metrics.py` (LH-VLN)."]
    t = results.get("timing", {})
    if t:
        lines += ["", f"Timing on {t.get('device', '?')}: {t.get('episodes_per_s', 0):.2f} episodes/s (batch "
                      f"{t.get('batch', '?')}; batches after the first, or the first incl. compile when it is the "
                      f"only one); {t.get('rollout_s', 0):.1f} s of rollouts, first batch incl. compile "
                      f"{t.get('first_batch_s', 0):.1f} s."]
        if t.get("phases_s"):
            lines += ["", "Wall time by part (s): " + ", ".join(f"{k} {v:.1f}" for k, v in t["phases_s"].items())
                      + f"; total {results.get('wall_s', sum(t['phases_s'].values())):.1f}."]
    if results.get("notes"):
        lines += ["", "## Notes", ""] + [f"- {n}" for n in results["notes"]]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path


def write_json(path: str, doc: Any) -> str:
    def default(o: Any) -> Any:
        if isinstance(o, (np.generic,)):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(f"{type(o).__name__} is not JSON-serialisable")

    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1, default=default)
        f.write("\n")
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------


def save_path_map(path: str, house, expert_xy: np.ndarray, agent_xy: np.ndarray, start: np.ndarray,  # noqa: ANN001
                  title: str, agent: str) -> str:
    """Top-down map: the dataset's expert path vs the agent's path, the start pose as an arrow."""
    from vln_jax.viz.topdown import save_map

    save_map(house, path, paths=[np.asarray(expert_xy), np.asarray(agent_xy)],
             path_labels=["expert (dataset)", agent], poses=np.asarray(start, np.float64)[None], title=title)
    return path


_RENDER: dict[Any, Any] = {}


def render_poses(scene, pos: np.ndarray, quat: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """RGB [T, H, W, 3] uint8 and depth [T, H, W] metres re-rendered at the robot poses
    pos [T, 3] / quat [T, 4] (``camera.camera_pose`` for ``cam.mount``), jitted per camera. The
    mount's offset is an argument (as in the closed-loop rollout), so the mounts of one camera
    share a program (``_RENDER`` is keyed by the camera with the default mount)."""
    import dataclasses

    from vln_jax.config import CameraConfig
    from vln_jax.world import camera, render

    key = dataclasses.replace(cam, mount=CameraConfig.mount)  # the renderer does not read the mount
    if key not in _RENDER:
        def one(sc, p, q, offset):
            cp, cq = camera.camera_pose(p, q, offset)
            fr = render.render(sc, cp, cq, key)
            return fr.rgb, fr.depth

        _RENDER[key] = sim_jit(jax.vmap(one, in_axes=(None, 0, 0, None)))
    # poses padded (last one repeated) to a power of two >= 8: one compile per length bucket,
    # not one per episode length
    pos, quat = np.asarray(pos, np.float32), np.asarray(quat, np.float32)  # [T, 3], [T, 4]
    t = len(pos)
    pad = max(8, 1 << max(t - 1, 0).bit_length()) - t
    pos_p = np.concatenate([pos, np.repeat(pos[-1:], pad, 0)])  # [T + pad, 3]
    quat_p = np.concatenate([quat, np.repeat(quat[-1:], pad, 0)])  # [T + pad, 4]
    rgb, depth = _RENDER[key](scene, pos_p, quat_p, camera.mount_offset(cam.mount))
    return np.asarray(rgb)[:t], np.asarray(depth)[:t]


def save_episode_video(path: str, house, scene, cam, pos0: np.ndarray, quat0: np.ndarray,  # noqa: ANN001
                       pos: np.ndarray, quat: np.ndarray, probs: np.ndarray, actions: np.ndarray,
                       goal_xy: np.ndarray | None, expert_xy: np.ndarray | None) -> str:
    """The mp4 of one episode: the frame before decision t is re-rendered at the start pose
    (t = 0) or the pose after decision t - 1. pos/quat [T, ...] after each of the T decisions
    taken, probs [T, 4], actions [T]."""
    from vln_jax.viz.episode import write_video

    t = len(actions)
    p = np.concatenate([np.asarray(pos0)[None], np.asarray(pos)[: t - 1]]) if t else np.zeros((0, 3))
    q = np.concatenate([np.asarray(quat0)[None], np.asarray(quat)[: t - 1]]) if t else np.zeros((0, 4))
    rgb, depth = render_poses(scene, p, q, cam)
    return write_video(path, house, rgb, depth, p[:, :2], probs[:t], actions, cam.max_depth, goal_xy=goal_xy,
                       expert_xy=expert_xy)


def save_attention(path: str, lang_attention: np.ndarray, visual_attention: np.ndarray, probs: np.ndarray,
                   actions: np.ndarray, tokens: Sequence[str], title: str) -> str:
    from vln_jax.viz.episode import save_attention_plot

    return save_attention_plot(path, lang_attention, visual_attention, probs, tokens, actions, title=title)
