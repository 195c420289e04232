"""Issue 6's results table from ``tools/gpu_reproduce.sh`` output folders.

    python tools/repro_table.py RUN_DIR [RUN_DIR ...] [--out DIR]

Each RUN_DIR is one reproduction (one training-set size): ``gen_train/stats.json`` (the training
set), ``train/confusion.json`` (the navigator's final validation), and ``eval_<agent>/results.json``
for the navigator and the baselines on the same unseen-house episodes. Prints a Markdown table
(one row per training-set size and agent, the source work's reported numbers first) and writes
``table.md`` / ``table.json`` to ``--out`` (default: the first RUN_DIR). A missing part is a
blank cell and a line under the table naming the file, never a made-up number.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vln_jax.eval.report import markdown_table  # noqa: E402

# VLN-Go2-Matterport as reported (DESIGN.md): 869 episodes, validation action accuracy 70.38%,
# closed loop on 10 episodes that were also in its training data
SOURCE_ROW = {"run": "source work (reported)", "train_episodes": 869, "agent": "navigator",
              "eval_episodes": 10, "val_accuracy": 0.7038, "success": 0.40, "oracle_success": None,
              "spl": None, "progress": 0.53, "ne": None, "split": "seen (its training episodes)"}
METRICS = ("success", "oracle_success", "spl", "progress", "ne")
AGENT_ORDER = ("navigator", "oracle", "forward", "random")
HEADER = ("run", "training episodes", "agent", "eval episodes", "split", "val action accuracy",
          "SR", "OSR", "SPL", "progress", "NE (m)")


def _read(path: str, missing: list[str]) -> dict[str, Any] | None:
    if not os.path.isfile(path):
        missing.append(path)
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except ValueError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def run_rows(run_dir: str, missing: list[str]) -> list[dict[str, Any]]:
    """The rows of one reproduction folder: one per ``eval_<agent>`` in it."""
    if not os.path.isdir(run_dir):
        raise FileNotFoundError(f"{run_dir}: no such folder (a tools/gpu_reproduce.sh OUT)")
    stats = _read(os.path.join(run_dir, "gen_train", "stats.json"), missing)
    conf = _read(os.path.join(run_dir, "train", "confusion.json"), missing)
    evals = sorted(d[len("eval_"):] for d in os.listdir(run_dir)
                   if d.startswith("eval_") and os.path.isdir(os.path.join(run_dir, d)))
    evals.sort(key=lambda a: (AGENT_ORDER.index(a) if a in AGENT_ORDER else len(AGENT_ORDER), a))
    rows = []
    for agent in evals:
        res = _read(os.path.join(run_dir, f"eval_{agent}", "results.json"), missing)
        if res is None:
            continue
        overall = res.get("summary", {}).get("overall", {})
        rows.append({
            "run": os.path.basename(os.path.normpath(run_dir)),
            "train_episodes": None if stats is None else stats.get("episodes"),
            "agent": agent,
            "eval_episodes": overall.get("episodes", res.get("episodes")),
            "split": res.get("split"),
            "val_accuracy": conf.get("accuracy") if (conf is not None and agent == "navigator") else None,
            **{m: overall.get(m) for m in METRICS},
        })
    if not evals:
        missing.append(os.path.join(run_dir, "eval_*/results.json"))
    return rows


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def table(run_dirs: list[str]) -> tuple[list[dict[str, Any]], list[str], list[str]]:
    """``(rows, markdown lines, missing files)`` over ``run_dirs``, the source row first."""
    missing: list[str] = []
    rows = [dict(SOURCE_ROW)]
    for d in run_dirs:
        rows += run_rows(d, missing)
    lines = markdown_table(HEADER, [[r["run"], r["train_episodes"], r["agent"], r["eval_episodes"], r["split"],
                                     r["val_accuracy"], *(r[m] for m in METRICS)] for r in rows], _cell)
    return rows, lines, missing


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="tools/gpu_reproduce.sh output folders")
    ap.add_argument("--out", default=None, help="where table.md / table.json go (default: the first run)")
    args = ap.parse_args(argv)
    try:
        rows, lines, missing = table(args.runs)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = args.out or args.runs[0]
    os.makedirs(out, exist_ok=True)
    text = "\n".join(lines) + "\n"
    if missing:
        text += "\nNot found (blank cells): " + ", ".join(missing) + "\n"
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(text)
    with open(os.path.join(out, "table.json"), "w") as f:
        json.dump({"rows": rows, "missing": missing, "runs": [os.path.abspath(r) for r in args.runs]}, f, indent=1)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
