"""What a validation confusion matrix says beyond accuracy: the majority-class floor and collapse.

Expert action streams are forward-heavy (about half of the R2R steps are ``forward``), so a
navigator that always answers ``forward`` already scores the majority share as accuracy. A
run whose validation accuracy sits at that floor has learned nothing from the frames or the
instruction; :func:`summarise_confusion` names the floor and whether the predictions collapsed
onto one action, and :func:`collapse_warning` turns that into one line for the runner's log.
Host-side numpy; no jax.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import numpy as np

COLLAPSE_SHARE = 0.98  # one action taking at least this share of the predictions = collapsed


def summarise_confusion(confusion: Sequence[Sequence[int]] | np.ndarray,
                        names: Sequence[str] | None = None) -> dict:
    """``confusion[true, predicted]`` counts [A, A] -> a summary dict (plain Python values).

    - ``accuracy``: trace / total (0 when empty);
    - ``majority_action`` / ``majority_accuracy``: the most frequent true action and the
      accuracy of always predicting it (its share of the true actions);
    - ``predicted_share``: ``{action name: column sum / total}``, how often each is predicted;
    - ``above_majority``: accuracy - majority_accuracy (a fraction, negative below the floor);
    - ``collapsed``: one action holds >= ``COLLAPSE_SHARE`` of the predictions;
    - ``dominant_prediction``: the most predicted action.
    """
    conf = np.asarray(confusion, np.int64)  # [A, A]
    if conf.ndim != 2 or conf.shape[0] != conf.shape[1] or conf.shape[0] < 1:
        raise ValueError(f"confusion: must be a square [A, A] matrix, got shape {conf.shape}")
    if (conf < 0).any():
        raise ValueError("confusion: counts must be >= 0")
    a = conf.shape[0]
    names = list(names) if names is not None else [str(i) for i in range(a)]
    if len(names) != a:
        raise ValueError(f"names: {len(names)} names for {a} actions")
    total = int(conf.sum())
    true_counts = conf.sum(axis=1)  # [A]
    pred_counts = conf.sum(axis=0)  # [A]
    denom = max(total, 1)
    acc = float(np.trace(conf)) / denom
    maj = int(np.argmax(true_counts))
    maj_acc = float(true_counts[maj]) / denom
    share = (pred_counts / denom).astype(float)  # [A]
    dom = int(np.argmax(pred_counts))
    return {
        "accuracy": acc,
        "majority_action": names[maj],
        "majority_accuracy": maj_acc,
        "above_majority": acc - maj_acc,
        "predicted_share": {n: float(s) for n, s in zip(names, share)},
        "dominant_prediction": names[dom],
        "collapsed": bool(total > 0 and share[dom] >= COLLAPSE_SHARE),
    }


def collapse_warning(summary: dict) -> str | None:
    """One warning line when the run learned no more than the majority class, else None."""
    if summary["collapsed"]:
        return (f"warning: validation predictions collapsed onto '{summary['dominant_prediction']}' "
                f"({100 * summary['predicted_share'][summary['dominant_prediction']]:.1f}% of steps; "
                f"accuracy {summary['accuracy']:.3f} vs the majority-class floor "
                f"{summary['majority_accuracy']:.3f}): the navigator has not learned from its inputs; "
                f"try a larger --lr or more --iterations")
    if summary["above_majority"] <= 0.0:
        return (f"warning: validation accuracy {summary['accuracy']:.3f} is not above the "
                f"majority-class floor {summary['majority_accuracy']:.3f} "
                f"(always '{summary['majority_action']}'); try a larger --lr or more --iterations")
    return None


def read_summary(confusion_path: str) -> dict | None:
    """The summary of a run's ``confusion.json`` (its ``summary``, or computed from the matrix
    for files written before it existed); None when the file is not there."""
    if not os.path.exists(confusion_path):
        return None
    with open(confusion_path) as f:
        c = json.load(f)
    return c.get("summary") or summarise_confusion(c["confusion_true_by_pred"], c.get("actions"))
