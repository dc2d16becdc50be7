"""Centralize on a stub rig: the twin's arm pressed on a flat slab, a probe that images one vessel.

The vessel (radius 5 mm, 22 mm under the pressed probe) crosses the image plane at
y = 40 mm; the probe starts 12 mm to its side. Centralize's moves are known in closed form:
the proportional rule steps min(d, offset) (d = 5 mm), the paper's fixed rule always d, and
the state stops when the offset is within epsilon_1 (7 px = 3.5 mm at 0.5 mm by default).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from liverfsm.states.centralize import Centralize, CentralizeParams

from tests.states.stub_rig import EllipticSlab, Vessel, pressed_on, run_state, stub_rig

SLAB = EllipticSlab(top_mm=100.0, centre_xy_mm=(460.0, 40.0), semi_axes_mm=(120.0, 80.0))
VESSEL = Vessel(point_mm=(460.0, 40.0, 74.0), direction=(1.0, 0.15, 0.0), radius_mm=5.0)


def centralize_from(y_mm: float, vessel: Vessel = VESSEL, **params: Any):
    stub = stub_rig(SLAB, (460.0, y_mm, 110.0), vessel=vessel)
    pressed_on(stub.rig)
    state = Centralize("Centralize", CentralizeParams(segmenter="classical", **params))
    outcome, ctx = run_state(state, stub, {"body_surface": SLAB.map()})
    lateral_mm = [float(T[1, 3]) for T in stub.probe.poses]  # one frame per iteration: moves = frames - 1
    return outcome, ctx, stub, lateral_mm


def test_two_moves_of_d_bring_a_vessel_12_mm_off_within_epsilon_1() -> None:
    outcome, ctx, stub, lateral = centralize_from(28.0)
    assert outcome == "centred"
    assert lateral == pytest.approx([28.0, 33.0, 38.0], abs=1e-6)  # two moves of d = 5 mm, then 2 mm (4 px) <= 7 px
    p_branch = ctx.get("p_branch")
    assert abs(p_branch[1] - 40.0) == pytest.approx(2.0, abs=0.05)  # the final lateral error
    assert p_branch[0] == pytest.approx(460.0, abs=1e-6)
    assert stub.arm.contact_force_n() == pytest.approx(20.0, abs=1.0)  # the slides held the force


def test_the_proportional_rule_settles_on_the_vessel_where_the_fixed_step_hunts() -> None:
    """epsilon_1 of 1 px (0.5 mm): 5, 5 and then the 2 mm left; the fixed d overshoots 2 -> -3 -> 2 ... mm."""
    outcome, ctx, _, lateral = centralize_from(28.0, tolerance_px=1.0, rule="proportional")
    assert outcome == "centred"
    assert len(lateral) - 1 == 3
    assert lateral[:3] == pytest.approx([28.0, 33.0, 38.0], abs=1e-6)
    assert abs(ctx.get("p_branch")[1] - 40.0) < 0.25  # the final lateral error: within half a pixel

    outcome, ctx, _, lateral = centralize_from(28.0, tolerance_px=1.0, rule="fixed", max_iterations=6)
    assert outcome == "lost" and "p_branch" not in ctx
    assert lateral == pytest.approx([28.0, 33.0, 38.0, 43.0, 38.0, 43.0, 38.0], abs=1e-6)  # six moves, never centred


def test_no_vessel_in_view_is_lost_without_a_move() -> None:
    outcome, ctx, _, lateral = centralize_from(28.0, vessel=Vessel(point_mm=(460.0, 40.0, 20.0)))  # 76 mm deep: below the 60 mm image
    assert outcome == "lost" and "p_branch" not in ctx
    assert lateral == [pytest.approx(28.0)]
