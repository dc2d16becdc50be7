"""The segmentation experiment: the pipeline's own segmenters on the frames it acquired.

The paper annotated the 64 frames of each of 10 acquisitions by hand and reported precision,
recall and Dice (appendix definitions) of the full-vessel and the branching-point models.
Here the twin's label images at the same true poses are the annotation (the truth observer's
``truth/Acquire.npz``: :mod:`liverfsm.drivers.sim.truth_observer`), and the scores are
per-frame means, as the paper's.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel

from liverfsm.vision.metrics import overlap_metrics
from liverfsm.vision.segment import make_segmenter


class SegmentationScores(BaseModel):
    model: Literal["full", "branch"]
    kind: str
    frames: int
    precision: float
    recall: float
    dice: float
    frames_with_vessel: int


def score_segmentation(model: Literal["full", "branch"], frames: np.ndarray, truth: np.ndarray) -> SegmentationScores:
    """Mean per-frame precision, recall and Dice of the ``model`` segmenter against ``truth``."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        segmenter = make_segmenter("unet", model)
    pred = np.asarray(segmenter.segment(np.asarray(frames)), dtype=bool)
    rows = [overlap_metrics(p, t) for p, t in zip(pred, np.asarray(truth, dtype=bool))]
    return SegmentationScores(
        model=model,
        kind=type(segmenter).__name__,
        frames=len(rows),
        precision=float(np.mean([r.precision for r in rows])),
        recall=float(np.mean([r.recall for r in rows])),
        dice=float(np.mean([r.dice for r in rows])),
        frames_with_vessel=int(sum(r.n_truth > 0 for r in rows)),
    )
