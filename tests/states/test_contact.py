"""Contact on a stub rig: the twin's arm over a flat elliptic slab, a camera that sees its top.

The camera looks straight down at a body-coloured ellipse (the slab's top, 100 mm above a
grey table); a fronto-parallel ellipse images as an ellipse whose centroid is the image of
its centre, so the body point must be the slab's centre at its top height. The touch-down
must end where the tissue law puts 20 N: the top less the depth of F = k1 d + k2 d^2.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from liverfsm.drivers.base import Calibration
from liverfsm.drivers.sim.arm import tissue_force_n
from liverfsm.geometry import probe_down_pose
from liverfsm.states.contact import Contact, ContactPoint, ContactParams, body_mask
from liverfsm.states.body_surface import BodySurface

from tests.states.stub_rig import QUIET, EllipticSlab, run_state, stub_rig

CAMERA_AT = (430.0, 0.0, 500.0)  # Contact's default camera view: the probe starts there
SLAB = EllipticSlab(top_mm=100.0, centre_xy_mm=(460.0, 40.0), semi_axes_mm=(120.0, 80.0))


def contact_on(slab: EllipticSlab | None, camera_bodies: list[EllipticSlab] | None = None, **params: Any):
    stub = stub_rig(slab, CAMERA_AT, camera_bodies=camera_bodies)
    outcome, ctx = run_state(Contact("Contact", ContactParams(**params)), stub)
    return outcome, ctx, stub


def test_contact_finds_the_slab_centre_and_touches_down_on_its_top_at_the_target_force() -> None:
    outcome, ctx, stub = contact_on(SLAB)
    assert outcome == "done"
    c: ContactPoint = ctx.get("contact")
    # the body point: the ellipse's centre on the top, deprojected from the depth
    assert np.linalg.norm(np.subtract(c.body_point_mm, [460.0, 40.0, 100.0])) < 0.2
    # as many body pixels as the ellipse's image has: pi a b (f / depth)^2, depth = top below the camera
    k = stub.camera.intrinsics
    camera_z = (probe_down_pose(np.array(CAMERA_AT)) @ Calibration().T_tcp_from_camera())[2, 3]  # 111.3 mm above the tip
    expected_px = np.pi * 120.0 * 80.0 * k.fx * k.fy / (camera_z - 100.0) ** 2
    assert c.body_pixels == pytest.approx(expected_px, rel=0.02)
    # the touch-down: straight below the body point, pressed to 20 N, the tip 4 mm into the top
    assert c.force_n == pytest.approx(20.0, abs=0.5)
    assert c.p0_mm[:2] == pytest.approx(c.body_point_mm[:2], abs=1e-6)
    # the tip sits where the twin's tissue law gives that force: F(d) = k1 d + k2 d^2 = 20 N at d = 4 mm
    assert tissue_force_n(100.0 - c.surface_z_mm, QUIET) == pytest.approx(c.force_n, abs=0.05)
    assert stub.arm.contact_force_n() == pytest.approx(c.force_n, abs=0.05)
    assert c.surface_z_mm == pytest.approx(96.0, abs=0.1)


def test_the_body_surface_is_the_slab_top_over_the_ellipse_and_nothing_beyond() -> None:
    outcome, ctx, _ = contact_on(SLAB, surface_cell_mm=5.0)
    assert outcome == "done"
    surface: BodySurface = ctx.get("body_surface")
    assert surface.source == "camera" and surface.cell_mm == 5.0
    g = surface.grid()
    seen = np.isfinite(g)
    assert np.all(g[seen] == pytest.approx(100.0, abs=0.01))
    # each cell sampled on a 6 x 6 grid: wholly on the ellipse -> seen; wholly off it -> unseen
    c = surface.cell_mm
    s = (np.arange(6) + 0.5) / 6.0
    on_fraction = np.zeros(g.shape)
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            x, y = np.meshgrid((surface.ix0 + i + s) * c, (surface.iy0 + j + s) * c)
            on_fraction[i, j] = SLAB.inside(x, y).mean()
    assert seen[on_fraction == 1.0].all()
    assert not seen[on_fraction == 0.0].any()
    # and the map reaches the ellipse's extremes: x 340..580, y -40..120
    xs = (surface.ix0 + np.nonzero(seen)[0] + 0.5) * c
    ys = (surface.iy0 + np.nonzero(seen)[1] + 0.5) * c
    assert xs.min() < 345.0 and xs.max() > 575.0 and ys.min() < -35.0 and ys.max() > 115.0
    assert seen.sum() * c * c == pytest.approx(np.pi * 120.0 * 80.0, rel=0.05)


def test_the_body_is_the_largest_body_coloured_region_not_a_smaller_one_beside_it() -> None:
    """A brown towel (60 x 40 mm, 5 mm high) on the table beside the slab: the body point stays the slab's centre."""
    towel = EllipticSlab(top_mm=5.0, centre_xy_mm=(330.0, -150.0), semi_axes_mm=(60.0, 40.0))
    outcome, ctx, stub = contact_on(SLAB, camera_bodies=[SLAB, towel])
    assert outcome == "done"
    c: ContactPoint = ctx.get("contact")
    assert np.linalg.norm(np.subtract(c.body_point_mm, [460.0, 40.0, 100.0])) < 0.2
    (frame,) = stub.camera.frames  # the one view Contact took
    brown_px = int(np.all(frame.rgb == stub.camera.body_rgb, axis=-1).sum())
    towel_px = np.pi * 60.0 * 40.0 * (stub.camera.intrinsics.fx / (frame.T_base_from_camera[2, 3] - 5.0)) ** 2  # 919 px
    assert brown_px - c.body_pixels == pytest.approx(towel_px, rel=0.05)  # the towel shows, but is not the body
    assert np.isnan(ctx.get("body_surface").heights_at_mm(np.array([330.0, -150.0]))[0])  # and is not in the map


def test_no_body_in_view_is_no_body_and_the_probe_stays_at_the_camera_view() -> None:
    outcome, ctx, stub = contact_on(None)
    assert outcome == "no_body"
    assert "contact" not in ctx and "body_surface" not in ctx
    assert len(stub.camera.frames) == 1
    np.testing.assert_allclose(stub.rig.robot.tcp_pose()[:3, 3], CAMERA_AT, atol=1e-9)


def test_a_body_too_small_to_count_is_no_body() -> None:
    """An ellipse of 40 x 25 mm images as pi 40 25 (211.6 / 511.3)^2 = 538 px, under min_body_px (2000)."""
    outcome, ctx, stub = contact_on(EllipticSlab(semi_axes_mm=(40.0, 25.0)))
    assert outcome == "no_body"
    assert int(body_mask(stub.camera.frames[0].rgb, (0, 80, 30), (25, 255, 255)).sum()) == pytest.approx(538, rel=0.05)


@pytest.mark.parametrize("descent, stop_z_mm", [("mapped", 100.0 - 25.0), ("hover", 160.0 - 120.0)])
def test_a_body_the_camera_sees_but_the_probe_never_touches_is_no_contact(descent: str, stop_z_mm: float) -> None:
    """The camera sees the slab, the arm descends onto nothing: no contact, the probe stopped in the air.

    mapped: search_below_mm (25) under the camera's surface (z 100); hover: from 60 mm above
    the top (z 160) the whole press.max_descend_mm (120).
    """
    outcome, ctx, stub = contact_on(None, camera_bodies=[SLAB], descent=descent)
    assert outcome == "no_contact"
    assert "contact" not in ctx and ctx.get("body_surface").source == "camera"
    assert stub.rig.robot.tcp_pose()[2, 3] == pytest.approx(stop_z_mm, abs=1e-3)  # depth is float32


def test_the_mapped_descent_lands_where_the_hover_descent_does_8_s_sooner() -> None:
    """Both end 4 mm into the top at 20 N straight below the body point; the mapped one comes
    down the first 52 of the 60 mm at the air speed (30 mm/s) instead of 5 mm/s."""
    ends = {}
    for descent in ("mapped", "hover"):
        outcome, ctx, stub = contact_on(SLAB, descent=descent)
        assert outcome == "done"
        c: ContactPoint = ctx.get("contact")
        ends[descent] = (np.array(c.p0_mm), c.force_n, stub.rig.robot.clock.now())
    (p_map, f_map, t_map), (p_hov, f_hov, t_hov) = ends["mapped"], ends["hover"]
    np.testing.assert_allclose(p_map, p_hov, atol=0.05)
    assert f_map == pytest.approx(20.0, abs=0.5) and f_hov == pytest.approx(20.0, abs=0.5)
    # hover: 56 mm at 5 mm/s (11.2 s) to the touch; mapped: 52 mm at 30 mm/s and 4 mm at 5 mm/s
    # (2.5 s with the accelerations and the settle before the slow part); measured 8.4 s saved of 29.1
    assert 7.5 < t_hov - t_map < 9.5
