"""Overlap metrics for binary arrays, exactly as the paper's appendix defines them.

With ``Y`` the prediction, ``Ỹ`` the ground truth and ``|.|`` the count of non-zero entries:

- precision = |Y ∩ Ỹ| / |Y|
- recall    = |Y ∩ Ỹ| / |Ỹ|
- Dice      = 2 |Y ∩ Ỹ| / (|Y| + |Ỹ|)

The appendix leaves the empty cases open; here they are defined so that "nothing to find and
nothing found" is a perfect score and every other empty case follows the formula's limit:

- precision with an empty prediction is 1.0 (no pixel was predicted wrongly);
- recall with an empty truth is 1.0 (there was nothing to miss);
- Dice with both empty is 1.0; with exactly one empty it is 0.0 (the formula already gives it).

So an empty prediction on a frame with vessels scores precision 1, recall 0, Dice 0, and a
prediction on a frame without vessels scores precision 0, recall 1, Dice 0. All functions take
arrays of any dimension (2D masks, 3D volumes) and treat any non-zero value as foreground.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict


class OverlapMetrics(BaseModel):
    """Precision, recall and Dice of one prediction against one truth, with the counts."""

    model_config = ConfigDict(frozen=True)

    precision: float
    recall: float
    dice: float
    n_pred: int
    n_truth: int
    n_intersection: int


def _counts(pred: np.ndarray, truth: np.ndarray) -> tuple[int, int, int]:
    p = np.asarray(pred) != 0
    t = np.asarray(truth) != 0
    if p.shape != t.shape:
        raise ValueError(f"prediction shape {p.shape} differs from truth shape {t.shape}")
    return int(p.sum()), int(t.sum()), int(np.logical_and(p, t).sum())


def _precision(n_pred: int, n_inter: int) -> float:
    return 1.0 if n_pred == 0 else n_inter / n_pred


def _recall(n_truth: int, n_inter: int) -> float:
    return 1.0 if n_truth == 0 else n_inter / n_truth


def _dice(n_pred: int, n_truth: int, n_inter: int) -> float:
    total = n_pred + n_truth
    return 1.0 if total == 0 else 2.0 * n_inter / total


def precision(pred: np.ndarray, truth: np.ndarray) -> float:
    """|Y ∩ Ỹ| / |Y|; 1.0 when the prediction is empty."""
    n_pred, _, n_inter = _counts(pred, truth)
    return _precision(n_pred, n_inter)


def recall(pred: np.ndarray, truth: np.ndarray) -> float:
    """|Y ∩ Ỹ| / |Ỹ|; 1.0 when the truth is empty."""
    _, n_truth, n_inter = _counts(pred, truth)
    return _recall(n_truth, n_inter)


def dice(pred: np.ndarray, truth: np.ndarray) -> float:
    """2 |Y ∩ Ỹ| / (|Y| + |Ỹ|); 1.0 when both are empty."""
    n_pred, n_truth, n_inter = _counts(pred, truth)
    return _dice(n_pred, n_truth, n_inter)


def overlap_metrics(pred: np.ndarray, truth: np.ndarray) -> OverlapMetrics:
    """All three metrics in one pass, for reports and JSON files."""
    n_pred, n_truth, n_inter = _counts(pred, truth)
    return OverlapMetrics(
        precision=_precision(n_pred, n_inter),
        recall=_recall(n_truth, n_inter),
        dice=_dice(n_pred, n_truth, n_inter),
        n_pred=n_pred,
        n_truth=n_truth,
        n_intersection=n_inter,
    )


def false_positive_fraction(pred: np.ndarray, distractor_mask: np.ndarray) -> float:
    """Fraction of predicted pixels that lie on a distractor (e.g. portal veins); 0.0 if none predicted.

    The paper's networks must tell hepatic veins from portal veins, which look alike in
    B-mode; this says how much of a prediction is spent on the wrong vessel tree.
    """
    n_pred, _, n_inter = _counts(pred, distractor_mask)
    return 0.0 if n_pred == 0 else n_inter / n_pred
