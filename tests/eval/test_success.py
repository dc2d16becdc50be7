"""The success criterion and its curve over the scan range (fast, no sim)."""

from __future__ import annotations

import math

from liverfsm.eval.success import EPS_CURVE_MM, found_at, success_curve


def test_found_when_some_frame_lies_within_half_a_millimetre() -> None:
    # frames at r_x + k mm, |k| <= eps: a target d mm off r_x is within 0.5 mm of one iff d <= eps + 0.5
    assert found_at(0.4, True, 0.0)
    assert not found_at(0.6, True, 0.0)
    assert found_at(1.45, True, 1.0) and not found_at(1.55, True, 1.0)
    assert found_at(9.5, True, 9.0) and not found_at(9.51, True, 9.0)
    assert not found_at(0.0, False, 5.0)  # out of the field of view
    assert not found_at(None, True, 5.0) and not found_at(math.nan, True, 5.0)


def test_curve_counts_every_target_and_rises_with_eps() -> None:
    d = [0.2, 1.2, 2.7, 6.0, None]
    inside = [True, True, True, True, True]
    curve = dict(zip(EPS_CURVE_MM, success_curve(d, inside)))
    assert curve[0.0] == 0.2  # only 0.2 mm; the missing target counts in the denominator
    assert curve[1.0] == 0.4
    assert curve[3.0] == 0.6
    assert curve[5.0] == 0.6
    assert curve[6.0] == 0.8
    assert curve[10.0] == 0.8
    values = list(curve.values())
    assert values == sorted(values)
