"""Measured confusion matrices of the classifiers, and the metrics they are computed with.

The dry run must never hand the DVFS layer the true class: it draws the *predicted* class from
the measured confusion matrix of the configured classifier (:func:`measured_confusion`), rows
true S/M/L, columns predicted S/M/L, each row summing to 1.

Where a model carries no measured matrix, :data:`DEFAULT_CONFUSION` is used: a documented
55 %-accuracy matrix at the ShareGPT class shares (S 17 %, M 44 %, L 38 %), shaped like the
measured TF-IDF matrices (most errors are to the neighbouring class, S is rarely predicted).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from daemon.config import ClassifierConfig

#: Class shares of the ShareGPT prompts (all splits), S/M/L.
SHAREGPT_CLASS_SHARES = np.array([0.17, 0.44, 0.39])

#: Fallback confusion (rows true, cols predicted); accuracy at the class shares = 0.551.
DEFAULT_CONFUSION = np.array(
    [
        [0.40, 0.50, 0.10],
        [0.10, 0.62, 0.28],
        [0.03, 0.43, 0.54],
    ]
)

METADATA_FILE = "coolserve_classifier.json"


def confusion_counts(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int = 3) -> np.ndarray:
    """Count matrix, rows true, cols predicted (int64)."""
    cm = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(cm, (np.asarray(y_true, dtype=np.int64), np.asarray(y_pred, dtype=np.int64)), 1)
    return cm


def row_stochastic(counts: np.ndarray) -> np.ndarray:
    """Normalise each row to sum 1; an empty row becomes the identity row (no information)."""
    c = np.asarray(counts, dtype=float)
    sums = c.sum(axis=1, keepdims=True)
    out = np.where(sums > 0, c / np.where(sums > 0, sums, 1.0), np.eye(c.shape[0]))
    return out


def metrics(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, object]:
    """Accuracy, macro F1 and the count confusion matrix (rows true S/M/L, cols predicted)."""
    cm = confusion_counts(y_true, y_pred)
    n = int(cm.sum())
    acc = float(np.trace(cm) / n) if n else 0.0
    f1s = []
    for k in range(cm.shape[0]):
        tp = cm[k, k]
        prec = tp / cm[:, k].sum() if cm[:, k].sum() else 0.0
        rec = tp / cm[k, :].sum() if cm[k, :].sum() else 0.0
        f1s.append(2 * prec * rec / (prec + rec) if prec + rec else 0.0)
    return {"accuracy": acc, "macro_f1": float(np.mean(f1s)), "confusion": cm.tolist(), "n": n}


def _validate(m: np.ndarray, where: str) -> np.ndarray:
    if m.shape != (3, 3) or not np.all(np.isfinite(m)) or np.any(m < 0):
        raise ValueError(f"{where}: confusion matrix must be 3x3 and non-negative")
    return row_stochastic(m)


def confusion_from_metadata(meta: dict) -> np.ndarray | None:
    """The row-stochastic val confusion stored in a model's metadata, or None."""
    val = meta.get("val_metrics") or {}
    cm = val.get("confusion")
    if cm is None:
        return None
    return _validate(np.asarray(cm, dtype=float), "model metadata")


def measured_confusion(classifier_config: ClassifierConfig | None = None) -> np.ndarray:
    """3x3 row-stochastic confusion (true -> predicted) of the configured classifier.

    Read from the model's metadata (``val_metrics.confusion``); the length rule uses the matrix
    measured when its table was fitted; :data:`DEFAULT_CONFUSION` when none is available.
    """
    from daemon.classify.length_rule import LENGTH_RULE_VAL_CONFUSION
    from daemon.classify.tfidf import DEFAULT_MODEL_PATH, read_model_dict

    kind = "default" if classifier_config is None else classifier_config.kind
    path = None if classifier_config is None else classifier_config.model_path
    if kind == "length":
        return row_stochastic(np.asarray(LENGTH_RULE_VAL_CONFUSION, dtype=float))
    meta: dict | None = None
    try:
        if kind == "transformer":
            if path is not None:
                mf = Path(path) / METADATA_FILE
                if mf.is_file():
                    meta = json.loads(mf.read_text())
        else:
            meta = read_model_dict(Path(path) if path else DEFAULT_MODEL_PATH)["meta"]
    except (OSError, ValueError, KeyError):
        meta = None
    cm = confusion_from_metadata(meta) if meta else None
    return cm if cm is not None else DEFAULT_CONFUSION.copy()


def sample_predicted(true_class: int, confusion: np.ndarray, rng: np.random.Generator) -> int:
    """Draw a predicted class for a job of ``true_class`` from a row-stochastic confusion."""
    return int(rng.choice(confusion.shape[1], p=confusion[int(true_class)]))
