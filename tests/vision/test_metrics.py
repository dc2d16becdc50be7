"""The paper's appendix metrics on hand-made arrays, including the empty cases."""

from __future__ import annotations

import numpy as np
import pytest

from liverfsm.vision.metrics import (
    dice,
    false_positive_fraction,
    overlap_metrics,
    precision,
    recall,
)


def test_hand_made_2d() -> None:
    pred = np.zeros((4, 5), bool)
    truth = np.zeros((4, 5), bool)
    pred[0, :4] = True  # 4 predicted
    truth[0, 2:] = True  # 3 true; overlap = columns 2, 3
    assert precision(pred, truth) == pytest.approx(2 / 4)
    assert recall(pred, truth) == pytest.approx(2 / 3)
    assert dice(pred, truth) == pytest.approx(2 * 2 / 7)
    m = overlap_metrics(pred, truth)
    assert (m.n_pred, m.n_truth, m.n_intersection) == (4, 3, 2)
    assert m.dice == pytest.approx(4 / 7)


def test_3d_and_nonbool_values() -> None:
    pred = np.zeros((3, 3, 3), np.uint8)
    truth = np.zeros((3, 3, 3), np.uint8)
    pred[1] = 7  # 9 voxels, any non-zero counts
    truth[1, 1] = 1  # 3 voxels, all inside pred
    assert precision(pred, truth) == pytest.approx(3 / 9)
    assert recall(pred, truth) == 1.0
    assert dice(pred, truth) == pytest.approx(6 / 12)


def test_empty_cases() -> None:
    empty = np.zeros((2, 2), bool)
    full = np.ones((2, 2), bool)
    assert (precision(empty, empty), recall(empty, empty), dice(empty, empty)) == (1.0, 1.0, 1.0)
    # nothing predicted on a frame with vessels
    assert (precision(empty, full), recall(empty, full), dice(empty, full)) == (1.0, 0.0, 0.0)
    # something predicted on a frame without vessels
    assert (precision(full, empty), recall(full, empty), dice(full, empty)) == (0.0, 1.0, 0.0)


def test_shape_mismatch_raises() -> None:
    with pytest.raises(ValueError):
        dice(np.zeros((2, 2)), np.zeros((2, 3)))


def test_false_positive_fraction() -> None:
    pred = np.zeros((10,), bool)
    portal = np.zeros((10,), bool)
    pred[:4] = True
    portal[3:6] = True
    assert false_positive_fraction(pred, portal) == pytest.approx(1 / 4)
    assert false_positive_fraction(np.zeros(10, bool), portal) == 0.0
