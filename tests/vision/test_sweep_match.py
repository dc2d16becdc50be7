"""Sweep matching: a known x error of a sweep is recovered, and the acceptance gate asks for
more evidence the larger the offset."""

from __future__ import annotations

import numpy as np
import pytest

from liverfsm.states.slice_match import SliceMatchParams, accept_offset, offset_evidence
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


@pytest.mark.parametrize("error", [-3, 1, 2])
def test_a_sweep_shot_every_other_plane_recovers_the_offset_at_the_planes_resolution(error: int) -> None:
    """Frames 2 mm apart against planes 1 mm apart: odd offsets too, the score curve as fine as the planes'."""
    K, n, stride = 6, 6, 2
    span = stride * (n - 1) + 1
    ct = vessel_planes(span + 2 * K + 10)
    start = K + 5
    us = ct[start + error : start + error + span : stride]
    match = sweep_offset(us, ct[start - K : start + span + K], step_mm=1.0, max_shift_px=(5, 5), frame_stride=stride)
    assert match.offsets_mm == [float(k) for k in range(-K, K + 1)]
    assert match.best_offset_mm == pytest.approx(error, abs=0.5)
    assert max(match.scores) == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match="ct_planes must be"):
        sweep_offset(us, ct[start - K : start + n + K], step_mm=1.0, frame_stride=stride)  # planes for a stride of 1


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


# A score curve SliceMatch measured (bench, the convex probe, 2026-12-15: the sweep of a trial whose
# registration was 0.4 mm off along x): it rises steeply to offset 0 and stays level beyond, so its
# maximum at +3 mm is the knee of a ramp. Kept, it moved ten targets 2.8 mm off their planes.
RAMP_KNEE = [-0.131, -0.114, -0.098, -0.085, -0.073, -0.059, -0.048, -0.037, -0.024, -0.012, 0.0,
             0.01, 0.018, 0.021, 0.02, 0.019, 0.017, 0.016, 0.016, 0.016, 0.017]


def test_the_knee_of_a_ramp_is_not_a_peak() -> None:
    offsets = [float(k) for k in range(-10, 11)]
    knee = SweepMatch(offsets_mm=offsets, scores=[0.9 + s for s in RAMP_KNEE], best_offset_mm=3.3, best_shift_px=(0, 0))
    p = SliceMatchParams()
    evidence = offset_evidence(knee, p.peak_side_mm)
    assert evidence.gain == pytest.approx(0.021) and evidence.side_drop == pytest.approx(0.002)
    assert accept_offset(knee, p.min_gain, p.min_gain_per_mm)  # the gain alone would keep it
    assert not accept_offset(knee, p.min_gain, p.min_gain_per_mm, p.min_peak_drop, p.peak_side_mm)
    # the same gain on a curve that falls away on both sides is a peak, and is kept
    peak = [0.9 - 0.004 * abs(o - 3.0) for o in offsets]
    peak[10] = peak[13] - 0.021
    peaked = SweepMatch(offsets_mm=offsets, scores=peak, best_offset_mm=3.0, best_shift_px=(0, 0))
    assert offset_evidence(peaked, p.peak_side_mm).side_drop == pytest.approx(0.008)
    assert accept_offset(peaked, p.min_gain, p.min_gain_per_mm, p.min_peak_drop, p.peak_side_mm)
    # a best offset within peak_side_mm of the search's edge cannot show its far side
    near_edge = [0.9 - 0.004 * abs(o - 9.0) for o in offsets]
    near_edge[10] = near_edge[19] - 0.06
    edge = SweepMatch(offsets_mm=offsets, scores=near_edge, best_offset_mm=9.0, best_shift_px=(0, 0))
    assert offset_evidence(edge, p.peak_side_mm).side_drop is None
    assert not accept_offset(edge, p.min_gain, p.min_gain_per_mm, p.min_peak_drop, p.peak_side_mm)


@pytest.mark.parametrize("error", [-3, 2])
def test_a_real_offset_is_a_peak(error: int) -> None:
    """The synthetic sweep of a known error (above) passes the shipped gate, peak included."""
    K, n = 6, 11
    ct = vessel_planes(n + 2 * K + 10)
    start = K + 5
    us = ct[start + error : start + error + n]
    match = sweep_offset(us, ct[start - K : start + n + K], step_mm=1.0, max_shift_px=(5, 5))
    p = SliceMatchParams()
    assert accept_offset(match, p.min_gain, p.min_gain_per_mm, p.min_peak_drop, p.peak_side_mm)
