"""Sweep matching: a known x error of a sweep is recovered, and the acceptance gate asks for
more evidence the larger the offset."""

from __future__ import annotations

import numpy as np
import pytest

from liverfsm.states.slice_match import accept_offset
from liverfsm.vision.sweep_match import SweepMatch, sweep_offset

ROWS, COLS = 60, 50


def vessel_planes(n: int) -> np.ndarray:
    """(n, rows, cols) planes 1 mm apart through a tilted tube and a branch that appears at plane 12."""
    planes = np.zeros((n, ROWS, COLS), dtype=bool)
    rr, cc = np.mgrid[:ROWS, :COLS]
    for j in range(n):
        planes[j] |= (rr - (20 + 0.8 * j)) ** 2 + (cc - 25) ** 2 < 16
        if j >= 12:
            planes[j] |= (rr - 40) ** 2 + (cc - (10 + 1.2 * (j - 12))) ** 2 < 9
    return planes


@pytest.mark.parametrize("error", [-3, 0, 2, 4])
def test_a_known_offset_and_in_plane_shift_are_recovered(error: int) -> None:
    K, n = 6, 11
    ct = vessel_planes(n + 2 * K + 10)
    start = K + 5
    # frame i shows the CT plane at i + error (the registration is off by error mm), shifted 2 px down
    us = np.roll(ct[start + error : start + error + n], 2, axis=1)
    match = sweep_offset(us, ct[start - K : start + n + K], step_mm=1.0, max_shift_px=(5, 5))
    assert match.best_offset_mm == pytest.approx(error, abs=0.5)
    assert match.best_shift_px == (-2, 0)  # from a US pixel to its CT counterpart: 2 rows up
    assert max(match.scores) == pytest.approx(1.0, abs=1e-6)


def _match(best_offset: float, gain: float) -> SweepMatch:
    offsets = [float(k) for k in range(-10, 11)]
    scores = [0.9 - 0.001 * abs(o - best_offset) for o in offsets]
    scores[offsets.index(0.0)] = scores[offsets.index(best_offset)] - gain
    return SweepMatch(offsets_mm=offsets, scores=scores, best_offset_mm=best_offset, best_shift_px=(0, 0))


def test_the_gate_asks_more_evidence_for_a_larger_offset() -> None:
    # 3 mm with a 0.024 gain (a real 3 mm error, measured on bench) passes; 9 mm with the same gain does not
    assert accept_offset(_match(3.0, 0.024), 0.02, 0.005)
    assert not accept_offset(_match(9.0, 0.024), 0.02, 0.005)
    assert accept_offset(_match(9.0, 0.05), 0.02, 0.005)
    assert accept_offset(_match(9.0, 0.024), 0.02, 0.0)  # without the per-mm term the fixed gain decides
    assert not accept_offset(_match(2.0, 0.015), 0.02, 0.005)  # below the fixed floor
    assert not accept_offset(_match(10.0, 0.2), 0.02, 0.005)  # at the search's edge: never
