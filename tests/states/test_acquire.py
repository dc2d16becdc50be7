"""Acquire on a stub rig: the twin's arm sweeps a flat slab, a probe images one straight vessel.

The vessel (radius 5 mm) runs at 8.5 degrees to the sweep (direction (1, 0.15, 0)), so its
cross-section walks 9 mm across the image over the 60 mm sweep: a stack with a wrong slice
order, spacing or origin would not overlap it. H_US's mask is compared, voxel by voxel in
the base frame, with the analytic cylinder on the same grid.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import SimpleITK as sitk

from liverfsm.geometry import apply, image_T_physical_from_index
from liverfsm.states.acquire import Acquire, Acquisition, AcquireParams

from tests.states.stub_rig import EllipticSlab, Vessel, pressed_on, run_state, stub_rig

SLAB = EllipticSlab(top_mm=100.0, centre_xy_mm=(460.0, 40.0), semi_axes_mm=(120.0, 80.0))
VESSEL = Vessel(point_mm=(460.0, 40.0, 74.0), direction=(1.0, 0.15, 0.0), radius_mm=5.0)


def acquire_at_branch(slab: EllipticSlab = SLAB, **params: Any):
    stub = stub_rig(slab, (460.0, 40.0, 110.0), vessel=VESSEL)
    pressed_on(stub.rig)
    p_branch = stub.rig.robot.tcp_pose()[:3, 3].copy()  # where Centralize left the probe
    state = Acquire("Acquire", AcquireParams(segmenter="classical", **params))
    outcome, ctx = run_state(state, stub, {"body_surface": slab.map(), "p_branch": p_branch})
    return outcome, ctx, p_branch


def voxel_points_mm(image: sitk.Image) -> np.ndarray:
    """(k, j, i, 3) base-frame position of every voxel of a stacked volume."""
    k, j, i = np.indices(sitk.GetArrayViewFromImage(image).shape)
    return apply(image_T_physical_from_index(image), np.stack([i, j, k], axis=-1).astype(float))


def test_the_sweep_stacks_a_volume_whose_vessel_is_the_analytic_cylinder() -> None:
    outcome, ctx, p_branch = acquire_at_branch()
    assert outcome == "done"
    a: Acquisition = ctx.get("acquisition")
    assert (a.frames, a.planned, a.stopped_early) == (64, 64, [])
    assert a.x_range_mm == pytest.approx((430.0, 490.0)) and a.spacing_mm == pytest.approx(60.0 / 63.0)
    assert a.mean_force_n == pytest.approx(20.0, abs=0.5) and len(a.frame_t_s) == 64
    assert ctx.get("acquired_slices") == 64 and ctx.get("acquired_frames").shape == (64, 120, 128)

    h_us: sitk.Image = ctx.get("h_us")
    assert h_us.GetSize() == (128, 120, 64)
    assert h_us.GetSpacing() == pytest.approx((0.5, 0.5, 60.0 / 63.0))
    # i along base +y, j down (-z), k along the sweep (+x); origin: the first pixel centre of the first frame
    np.testing.assert_allclose(np.reshape(h_us.GetDirection(), (3, 3)), [[0, 0, 1], [1, 0, 0], [0, -1, 0]], atol=1e-9)
    assert h_us.GetOrigin() == pytest.approx((430.0, p_branch[1] - 63.5 * 0.5, p_branch[2] - 0.25), abs=1e-6)

    points = voxel_points_mm(h_us)
    mask = sitk.GetArrayFromImage(h_us) > 0
    cylinder = VESSEL.distance_mm(points) <= VESSEL.radius_mm
    dice = 2.0 * float((mask & cylinder).sum()) / float(mask.sum() + cylinder.sum())
    assert dice > 0.95  # 0.978 when written: the classical segmenter's smoothing rounds the rim
    centroid_error_mm = np.linalg.norm(points[mask].mean(axis=0) - points[cylinder].mean(axis=0))
    assert centroid_error_mm < 0.1  # 0.011 mm when written


def test_a_sweep_that_sees_only_dark_frames_is_too_few_and_stacks_nothing() -> None:
    """Every frame under the dark level (here above the tissue's grey): none on the body, nothing kept."""
    outcome, ctx, _ = acquire_at_branch(n_frames=8, min_frames=4, length_mm=14.0, dark_level=200.0)
    assert outcome == "too_few"
    assert ctx.get("acquired_slices") == 0
    assert "h_us" not in ctx and "acquisition" not in ctx


def test_a_sweep_past_the_body_edge_stops_that_side_and_keeps_the_frames_on_the_body() -> None:
    """The slab ends at x = 475 mm, inside the 430-490 mm sweep: the +x side stops at the edge
    (no skin to press on), the frames before it make the volume."""
    edge = EllipticSlab(top_mm=100.0, centre_xy_mm=(355.0, 40.0), semi_axes_mm=(120.0, 80.0))
    outcome, ctx, _ = acquire_at_branch(edge)
    assert outcome == "done"
    a: Acquisition = ctx.get("acquisition")
    assert 32 <= a.frames < 64 and a.x_range_mm[0] == pytest.approx(430.0)
    assert 470.0 <= a.x_range_mm[1] <= 476.0
    assert len(a.stopped_early) == 1 and a.stopped_early[0].startswith("+x side") and "off the body" in a.stopped_early[0]
