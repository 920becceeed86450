"""Evaluation metrics: AUPRC of the map, arc length to a detection level, curves.

AUPRC is scikit-learn's ``average_precision_score`` (step-wise, no interpolation).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from sklearn.metrics import average_precision_score, precision_recall_curve

__all__ = ["auprc", "length_at_detection", "pr_curve"]


def auprc(labels: NDArray[np.bool_], scores: NDArray[np.floating]) -> float:
    """Area under the precision-recall curve; NaN when there is no positive label."""
    labels = np.asarray(labels, dtype=bool)
    if labels.size == 0 or not labels.any():
        return math.nan
    return float(average_precision_score(labels, np.asarray(scores, dtype=np.float64)))


def pr_curve(
    labels: NDArray[np.bool_], scores: NDArray[np.floating]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(recall, precision) arrays of the precision-recall curve."""
    precision, recall, _ = precision_recall_curve(np.asarray(labels, bool), scores)
    return recall, precision


def length_at_detection(curve: list[list[float]], fraction: float) -> float:
    """First arc length (mm) at which the detection curve reaches ``fraction``; NaN if never."""
    for arc, frac in curve:
        if frac >= fraction - 1e-12:
            return float(arc)
    return math.nan
