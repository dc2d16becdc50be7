"""Image on a stub rig: a target whose skin point the map claims but the body does not reach.

The map is the slab's top drawn 30 mm wider than the slab (a body that moved, or a flank the
map's cells smooth over): the target at y = 122 mm lies on the map and just off the real slab
(which ends at y = 120 there); the tour visits it before the last target. Image images the target on the slab, reports the other as unreached
(no skin within search_below_mm under the map) and ends "done": one target's missing skin
does not abort the mission.
"""

from __future__ import annotations

import numpy as np
import pytest

from liverfsm.states.image import Image, ImageParams
from liverfsm.states.slice_match import TargetEstimate

from tests.states.stub_rig import EllipticSlab, pressed_on, run_state, stub_rig

SLAB = EllipticSlab(top_mm=100.0, centre_xy_mm=(460.0, 40.0), semi_axes_mm=(120.0, 80.0))
STALE_MAP = EllipticSlab(top_mm=100.0, centre_xy_mm=(460.0, 40.0), semi_axes_mm=(120.0, 110.0)).map()


def estimate(index: int, x_mm: float, y_mm: float) -> TargetEstimate:
    p = [x_mm, y_mm, 70.0]
    return TargetEstimate(index=index, ct_mm=p, g_hat_mm=p, r_mm=p, sweep_x_mm=[], scores=[])


def test_a_target_off_the_body_is_unreached_and_the_others_are_imaged() -> None:
    stub = stub_rig(SLAB, (460.0, 40.0, 110.0))
    pressed_on(stub.rig)
    state = Image("Image", ImageParams(eps_mm=0.0, save_png=False))
    outcome, ctx = run_state(state, stub, {"body_surface": STALE_MAP, "target_estimates": [estimate(0, 460.0, 40.0), estimate(1, 465.0, 122.0), estimate(2, 400.0, -25.0)]})
    assert outcome == "done"
    on, off, on2 = ctx.get("target_results")
    assert on.unreached == "" and on2.unreached == "" and len(on.frame_t_s) == 1 and len(on2.frame_t_s) == 1
    assert off.frame_t_s == [] and "no contact within 25 mm below the mapped surface (100.0 mm)" in off.unreached
    assert float(np.linalg.norm(stub.rig.robot.contact_force_n())) == pytest.approx(20.0, abs=1.0)  # back on the slab at the force, for the last target
