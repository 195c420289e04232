"""The issue-7 experiment table from the reports of ``experiments.ablation`` runs.

Each run folder holds ``eval/<task>.<row>/results.json`` (``experiments.evaluate``),
``steps/<step>.json`` (the step's wall seconds) and ``runs/<task>.<row>.<stage>/log.jsonl``
(teacher-forced training: samples/s per iteration). :func:`collect` reads them (a later folder's
report of the same task and row replaces an earlier one), :func:`write_table` writes
``table.json`` and ``table.md``: per task one row per variant with its metrics on the shared
evaluation split, SR minus the baseline's, and the cost (teacher-forced training samples/s,
the training and DAgger wall seconds, closed-loop episodes/s, peak device memory of the
evaluation, the bytes of recurrent state + memory one episode carries); long-horizon tasks also
get the breakdown by task length (2/3/4 subtasks) and camera mount, and the reference row
``floor`` (``evaluate --agent stop``: what standing still scores) after the variants. Every row also shows its
teacher-forced run's validation accuracy beside the majority-class floor
(``runs/<task>.<row>.tf/confusion.json``) and its recall per action (F / L / R / S: a long-horizon
navigator that never predicts Stop ends no subtask), and the table warns when that run collapsed
onto one action, so a row that learned nothing cannot pass for a result. A run trained with
per-action loss weights (``optim.class_weights`` in its ``config.json``) has them in its label.
A report or training log kept gzipped (``results.json.gz``, ``log.jsonl.gz``: committed raw
folders stay small) is read as if it were the plain file.
"""

from __future__ import annotations

import gzip
import json
import os
from typing import Any

import numpy as np

from vln_jax.eval.report import markdown_table
from vln_jax.train.val_report import read_summary

ROW_ORDER = ("baseline", "dagger", "short_long", "topological", "combined")
REFERENCE_ROWS = ("floor",)  # shown after the rows: an agent, not a trained variant
ROW_LABEL = {
    "floor": "reference: stand still (Stop at every decision)",
    "baseline": "baseline (teacher forcing, single state)",
    "dagger": "+ on-policy imitation (DAgger)",
    "short_long": "+ short/long-term memory (MGDM)",
    "topological": "+ topological memory",
    "combined": "combined (both memories + DAgger)",
}
R2R_METRICS = (("SR", "success"), ("OSR", "oracle_success"), ("NE (m)", "ne"), ("SPL", "spl"),
               ("progress", "progress"), ("fell", "fell"))
LH_METRICS = (("SR", "sr"), ("ISR", "isr"), ("CSR", "csr"), ("CGT", "cgt"), ("TAR", "tar"), ("NE (m)", "ne"))
COST = (("train samples/s", "train_samples_per_s"), ("train s", "train_s"), ("DAgger s", "dagger_s"),
        ("eval episodes/s", "eval_episodes_per_s"), ("eval peak GiB", "eval_peak_gib"),
        ("carry KiB", "carry_kib"))


def _found(path: str) -> str | None:
    """``path``, else ``path + ".gz"`` when only the gzipped copy is there, else None."""
    for p in (path, path + ".gz"):
        if os.path.exists(p):
            return p
    return None


def _open_text(path: str):
    """``path`` (or its ``.gz`` copy, see :func:`_found`) opened for reading text."""
    p = _found(path)
    if p is None:
        raise FileNotFoundError(path)
    return gzip.open(p, "rt") if p.endswith(".gz") else open(p)


def _load(path: str) -> Any:
    with _open_text(path) as f:
        return json.load(f)


def train_samples_per_s(log_path: str, skip: int = 2) -> float | None:
    """Median samples/s of the teacher-forced iterations after the first ``skip`` (compile)."""
    if _found(log_path) is None:
        return None
    with _open_text(log_path) as f:
        sps = [r["samples_per_s"] for r in map(json.loads, f) if r.get("kind") == "train"]
    sps = sps[skip:] or sps
    return float(np.median(sps)) if sps else None


def teacher_forced_val(confusion_path: str) -> dict[str, Any] | None:
    """Validation accuracy of the row's teacher-forced run against its majority-class floor
    (``summarise_confusion`` of its ``confusion.json``; None when the file is not there)."""
    s = read_summary(confusion_path)
    if s is None:
        return None
    doc = _load(confusion_path)
    conf = np.asarray(doc.get("confusion_true_by_pred", []), float)  # [A, A] true x predicted
    per = np.diag(conf) / np.maximum(conf.sum(axis=1), 1) if conf.ndim == 2 else []
    recall = dict(zip(doc.get("actions", []), per))
    return {"val_accuracy": s["accuracy"], "majority_accuracy": s["majority_accuracy"],
            "collapsed": s["collapsed"], "dominant_prediction": s["dominant_prediction"],
            "recall": {a: float(v) for a, v in recall.items()}}


def training_settings(config_path: str) -> dict[str, Any]:
    """What a training run's label shows, from its ``config.json`` (one read): ``class_weights``
    (``optim.class_weights``; None when unweighted), ``prev_action`` (``navigator.prev_action``;
    False when absent), ``prev_action_feed`` ("all" when absent) and ``mirror``
    (``optim.mirror``; 0 when absent); all at their defaults when the file is not there."""
    cfg = _load(config_path) if os.path.exists(config_path) else {}
    nav = cfg.get("navigator", {})
    return {"class_weights": cfg.get("optim", {}).get("class_weights"),
            "prev_action": bool(nav.get("prev_action", False)),
            "prev_action_feed": nav.get("prev_action_feed", "all"),
            "mirror": float(cfg.get("optim", {}).get("mirror", 0.0))}


def _recall_text(recall: dict[str, float]) -> str:
    """``{"Move forward": 0.85, "Turn left": 0.0, ...}`` -> ``"F 0.85 / L 0.00 / ..."``."""
    return " / ".join(f"{a.split()[-1][0].upper()} {v:.2f}" for a, v in recall.items()) or "-"


def collect(folders: list[str]) -> dict[tuple[str, str], dict[str, Any]]:
    """``{(task, row): entry}`` over the run folders (later folders win)."""
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for d in folders:
        ev = os.path.join(d, "eval")
        if not os.path.isdir(ev):
            continue
        for name in sorted(os.listdir(ev)):
            p = os.path.join(ev, name, "results.json")
            if "." not in name or _found(p) is None:
                continue
            task, row = name.split(".", 1)
            res = _load(p)
            steps = os.path.join(d, "steps")
            marks = {}
            for stage in ("train", "dagger", "eval"):
                m = os.path.join(steps, f"{task}.{row}.{stage}.json")
                marks[stage] = _load(m) if os.path.exists(m) else {}
            tf_row = "baseline" if row == "dagger" else row
            if not marks["train"] and row == "dagger":
                m = os.path.join(steps, f"{task}.baseline.train.json")
                marks["train"] = _load(m) if os.path.exists(m) else {}
            secs = {k: v.get("seconds") for k, v in marks.items()}
            t = res.get("timing", {})
            peak = t.get("peak_device_bytes")
            carry = t.get("carry_bytes")
            out[(task, row)] = {
                "task": task, "row": row, "folder": d, "agent": res["agent"], "split": res["split"],
                "episodes": res["episodes"], "long_horizon": res["long_horizon"],
                "dataset_hash": res["dataset_hash"], "device": t.get("device"), "summary": res["summary"],
                "bank": res.get("bank"),
                "teacher_forced": teacher_forced_val(
                    os.path.join(d, "runs", f"{task}.{tf_row}.tf", "confusion.json")),
                **training_settings(os.path.join(d, "runs", f"{task}.{tf_row}.tf", "config.json")),
                "cost": {"train_samples_per_s": train_samples_per_s(
                            os.path.join(d, "runs", f"{task}.{tf_row}.tf", "log.jsonl")),
                         "train_s": secs["train"], "dagger_s": secs["dagger"],
                         "train_where": marks["train"].get("adopted", {}).get("where"),
                         "eval_episodes_per_s": t.get("episodes_per_s"),
                         "eval_peak_gib": None if peak is None else peak / 2**30,
                         "carry_kib": None if carry is None else carry / 1024},
            }
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def task_tables(entries: dict[tuple[str, str], dict[str, Any]], task: str) -> list[str]:
    rows = [entries[(task, r)] for r in ROW_ORDER + REFERENCE_ROWS if (task, r) in entries]
    if not rows:
        return []
    lh = rows[0]["long_horizon"]
    metrics = LH_METRICS if lh else R2R_METRICS
    sr_key = "sr" if lh else "success"
    base = entries.get((task, "baseline"))
    base_sr = base["summary"]["overall"][sr_key] if base else None
    hashes = {e["dataset_hash"] for e in rows}
    lines = [f"### {task}: {rows[0]['split']} split, {rows[0]['episodes']} episodes per row", ""]
    if len(hashes) > 1:
        lines += [f"**Warning: the rows were evaluated on {len(hashes)} different datasets** "
                  f"(dataset_hash {sorted(h[:12] for h in hashes)}); they are not comparable.", ""]
    header = ["variant", "episodes", *[c for c, _ in metrics], "SR - baseline (pts)",
              "TF val acc", "majority floor", "TF recall per action", *[c for c, _ in COST]]
    body, collapsed = [], []
    for e in rows:
        o = e["summary"]["overall"]
        d_sr = None if base_sr is None else 100.0 * (o[sr_key] - base_sr)
        tf = e.get("teacher_forced") or {}
        acc = tf.get("val_accuracy")
        if tf.get("collapsed"):
            collapsed.append(e["row"])
            acc = f"{acc:.3f} (collapsed)"
        label = ROW_LABEL[e["row"]]
        if e.get("class_weights"):
            label += f" [loss weights {','.join(f'{w:g}' for w in e['class_weights'])}]"
        if e.get("prev_action"):
            label += " [previous Stop fed]" if e.get("prev_action_feed") == "stop" else " [previous action fed]"
        if e.get("mirror"):
            label += f" [mirrored p={e['mirror']:g}]"
        body.append([label, e["episodes"], *[o.get(k) for _, k in metrics], d_sr,
                     acc, tf.get("majority_accuracy"), _recall_text(tf.get("recall", {})),
                     *[e["cost"][k] for _, k in COST]])
    lines += markdown_table(header, body, _fmt)
    elsewhere = [f"{e['row']} ({e['cost']['train_where']})" for e in rows if e["cost"].get("train_where")]
    if elsewhere:
        lines += ["", f"Teacher-forced training ran on another machine (`--adopt`) for {', '.join(elsewhere)}: "
                  f"their train s is that machine's wall time, and train samples/s its rate.", ""]
    if collapsed:
        lines += ["", f"**Warning: the teacher-forced run of {', '.join(collapsed)} collapsed onto one "
                  f"action** (validation predictions >= 98% one action): those rows show what that "
                  f"action alone scores, not a learned navigator.", ""]
    floor = entries.get((task, "floor"))
    if floor:
        f = floor["summary"]["overall"]
        lines += ["", f"The reference row Stops at every decision, so each subtask is judged where the robot "
                  f"stands: ISR {f.get('isr', 0):.3f}, CSR {f.get('csr', 0):.3f}, CGT {f.get('cgt', 0):.3f}, TAR "
                  f"{f.get('tar', 0):.3f} need no navigation; at or below them a row shows none beyond standing still.", ""]
    if lh:
        lines += ["", f"{task} by task length and camera mount:", ""]
        hb = ["variant", "group", "tasks", *[c for c, _ in LH_METRICS]]
        bb = []
        for e in rows:
            s = e["summary"]
            for k, v in s.get("by_task_length", {}).items():
                bb.append([e["row"], f"{k} subtasks", v.get("tasks"), *[v.get(m) for _, m in LH_METRICS]])
            for k, v in s["by_mount"].items():
                bb.append([e["row"], f"mount={k}", v.get("tasks"), *[v.get(m) for _, m in LH_METRICS]])
        lines += markdown_table(hb, bb, _fmt)
    devices = sorted({str(e["device"]) for e in rows})
    lines += ["", f"Device: {', '.join(devices)}. Run folders: "
              f"{', '.join(sorted({os.path.basename(os.path.normpath(e['folder'])) for e in rows}))}.", ""]
    return lines


def write_table(folders: list[str], out: str) -> dict[str, Any]:
    """Collect the reports of ``folders`` and write ``out/table.json`` and ``out/table.md``."""
    entries = collect(folders)
    tasks = sorted({t for t, _ in entries}, key=lambda t: (t != "r2r", t))
    lines = ["# On-policy imitation and memory (issue 7)", ""]
    for t in tasks:
        lines += task_tables(entries, t)
    os.makedirs(out, exist_ok=True)
    doc = {"folders": folders, "rows": [entries[k] for k in sorted(entries)]}
    with open(os.path.join(out, "table.json"), "w") as f:
        json.dump(doc, f, indent=1)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return doc
