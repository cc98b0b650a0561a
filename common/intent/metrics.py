"""Classification figures of Fig. 6.6: confusion matrix, precision, recall, ROC and AUC."""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata

__all__ = ["confusion", "precision_recall", "roc_curve", "roc_auc", "classification_report"]


def confusion(pred: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """C[i, j] = samples of true class j predicted as i (the thesis's layout: rows = output)."""
    C = np.zeros((n, n), dtype=int)
    np.add.at(C, (pred, labels), 1)
    return C


def precision_recall(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.diag(C) / C.sum(axis=1)
        recall = np.diag(C) / C.sum(axis=0)
    return np.nan_to_num(precision), np.nan_to_num(recall)


def roc_curve(score: np.ndarray, positive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """False- and true-positive rates over all thresholds of a one-vs-rest score."""
    order = np.argsort(-score, kind="stable")
    pos = positive[order].astype(float)
    tp = np.concatenate([[0.0], np.cumsum(pos)])
    fp = np.concatenate([[0.0], np.cumsum(1 - pos)])
    return fp / max(fp[-1], 1.0), tp / max(tp[-1], 1.0)


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U / (n_pos n_neg), ties counted half)."""
    positive = positive.astype(bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = rankdata(score)
    return float((r[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def classification_report(logp: np.ndarray, labels: np.ndarray) -> dict:
    """Accuracy, confusion, per-goal precision/recall and one-vs-rest AUC over real samples."""
    m = labels >= 0
    lp, y = logp[m], labels[m].astype(int)
    n = lp.shape[-1]
    pred = np.argmax(lp, axis=-1)
    C = confusion(pred, y, n)
    precision, recall = precision_recall(C)
    names = [f"G{i}" for i in range(n)]
    return {
        "accuracy": float(np.mean(pred == y)),
        "confusion": C.tolist(),
        "precision": dict(zip(names, np.round(precision, 4).tolist())),
        "recall": dict(zip(names, np.round(recall, 4).tolist())),
        "roc_auc": {k: round(roc_auc(lp[:, i], y == i), 4) for i, k in enumerate(names)},
        "samples": int(m.sum()),
    }
