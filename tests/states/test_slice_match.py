"""SliceMatch on a stub rig: two tilted vessels whose CT annotation the registration places 3 mm off.

The probe images two straight vessels in the slab: the IVC, which sinks 0.6 mm per mm along x,
and a hepatic vein, which runs 0.8 mm sideways per mm along x. The CT label holds the same
two vessels (0.5 mm voxels), and the registration handed to SliceMatch maps them 3 mm too far
along +x, so each target's g_hat_x lies 3 mm beyond the plane that images it. One in-plane
shift cannot move both vessels back at a wrong offset (one would have to go down, the other
sideways): the sweep's score peaks at +3 mm. Three targets 1 and 4 mm apart share their
waypoints on the 2 mm grid: 14 stops, not 33.
"""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from liverfsm.geometry import apply, invert
from liverfsm.states.slice_match import SliceMatch, SliceMatchParams, TargetEstimate
from liverfsm.vision.volume import HEPATIC_VEIN_LABELS, IVC_LABEL

from tests.states.stub_rig import EllipticSlab, Vessel, pressed_on, run_state, stub_rig

SLAB = EllipticSlab(top_mm=100.0, centre_xy_mm=(460.0, 40.0), semi_axes_mm=(120.0, 80.0))
IVC = Vessel(point_mm=(460.0, 40.0, 75.0), direction=(1.0, 0.0, 0.6), radius_mm=4.0)
HV = Vessel(point_mm=(460.0, 55.0, 60.0), direction=(1.0, 0.8, 0.0), radius_mm=4.0)
ERROR_MM = 3.0  # the registration's error along base x
# CT axes in the base frame: CT z (superior) along base x, CT x along base y, CT y along base z
T_BASE_FROM_CT = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
TRUE_X_MM = (452.0, 456.0, 457.0)  # where the probe images each target


def ct_label(spacing_mm: float = 0.5) -> sitk.Image:
    """The two vessels rasterised in CT coordinates over base x 410-510, y 5-75, z 40-105."""
    origin_ct = np.array([5.0, 40.0, 410.0])  # CT (x, y, z) = base (y, z, x)
    size = (140, 130, 200)  # voxels along CT x, y, z
    k, j, i = np.meshgrid(*(np.arange(n) for n in size[::-1]), indexing="ij")
    ct = origin_ct + spacing_mm * np.stack([i, j, k], axis=-1)
    base = apply(T_BASE_FROM_CT, ct.reshape(-1, 3)).reshape(ct.shape)
    arr = np.zeros(k.shape, np.uint8)
    arr[IVC.distance_mm(base) <= IVC.radius_mm] = IVC_LABEL
    arr[HV.distance_mm(base) <= HV.radius_mm] = HEPATIC_VEIN_LABELS[2]
    image = sitk.GetImageFromArray(arr)
    image.SetOrigin(tuple(float(v) for v in origin_ct))
    image.SetSpacing((spacing_mm,) * 3)
    return image


def run_slice_match(**params: object) -> tuple[list[TargetEstimate], int]:
    """SliceMatch over the three targets under the 3 mm-off registration: its estimates and the frames it took."""
    stub = stub_rig(SLAB, (460.0, 40.0, 110.0), vessel=[IVC, HV])
    pressed_on(stub.rig)
    T_reg = T_BASE_FROM_CT.copy()
    T_reg[0, 3] = ERROR_MM
    targets_ct = apply(invert(T_BASE_FROM_CT), np.array([[x, 40.0, 70.0] for x in TRUE_X_MM]))
    before = len(stub.probe.poses)
    state = SliceMatch("SliceMatch", SliceMatchParams(segmenter="classical", **params))  # type: ignore[arg-type]
    values = {
        "T_base_from_ct": T_reg, "hv_label": ct_label(), "targets": targets_ct, "p_branch": np.array([460.0, 40.0, 75.0]),
        "body_surface": SLAB.map(),
    }
    outcome, ctx = run_state(state, stub, values)
    assert outcome == "done"
    return ctx.get("target_estimates"), len(stub.probe.poses) - before


def test_the_sweep_finds_the_registrations_3_mm_error_and_overlapping_sweeps_share_their_stops() -> None:
    estimates, frames = run_slice_match()
    for e, true_x in zip(estimates, TRUE_X_MM):
        assert e.g_hat_mm[0] == pytest.approx(true_x + ERROR_MM, abs=1e-9)
        assert e.accepted and e.evidence is not None and e.evidence.side_drop is not None
        assert e.r_mm[0] == pytest.approx(true_x, abs=0.5)
        # 11 waypoints 2 mm apart on the grid of even x, centred within 1 mm of g_hat_x
        xs = np.array(e.sweep_x_mm)
        assert len(xs) == 11 and np.allclose(np.diff(xs), 2.0) and np.allclose(xs % 2.0, 0.0)
        assert abs(0.5 * (xs[0] + xs[-1]) - e.g_hat_mm[0]) <= 1.0
        assert e.offsets_mm == [float(k) for k in range(-10, 11)]  # scored 1 mm apart
    union = sorted({x for e in estimates for x in e.sweep_x_mm})
    assert union == [float(x) for x in range(444, 471, 2)]
    assert frames == len(union) == 14


def test_the_paper_spacing_shoots_21_stops_per_sweep_and_finds_the_same_error() -> None:
    estimates, frames = run_slice_match(n_waypoints=21)
    for e, true_x in zip(estimates, TRUE_X_MM):
        assert e.accepted and e.r_mm[0] == pytest.approx(true_x, abs=0.5)
        assert len(e.sweep_x_mm) == 21 and np.allclose(np.diff(e.sweep_x_mm), 1.0)
    # 445-465 and 449-469; the third target lies within share_mm (1 mm) of the second sweep's centre and reuses it
    assert estimates[2].sweep_x_mm == estimates[1].sweep_x_mm
    assert frames == len({x for e in estimates for x in e.sweep_x_mm}) == 21 + 4


def test_waypoints_off_the_plane_grid_are_refused() -> None:
    with pytest.raises(ValueError, match="must be a whole multiple of offset_step_mm"):
        SliceMatchParams(search_mm=15.0, n_waypoints=11)
    SliceMatchParams(search_mm=15.0, n_waypoints=11, mode="single")  # the paper's mode has no plane grid
