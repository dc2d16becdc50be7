"""The twin's truth observer scores what the states report, on a stub rig whose truth is known.

Image reports its estimates, the time it turned to each target and its frames' capture times;
the observer adds the true target (as it lay when the state turned to it), the errors, each
frame's true plane distance and ``found``. The stub truth slips the phantom 2 mm along x at
t = 1 s, so a target scored at the wrong moment gives other numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.context import Context
from liverfsm.drivers.base import Calibration, Rig, UsFrame
from liverfsm.fan import FanGeometry
from liverfsm.drivers.sim.scores import FOUND_WITHIN_MM, ScoredRetract, ScoredTarget
from liverfsm.drivers.sim.truth_observer import TruthObserver
from liverfsm.geometry import make_T
from liverfsm.observe import Observers, StateVisit
from liverfsm.states.image import Image, TargetResult
from liverfsm.states.safe_retract import RetractReport, SafeRetract
from liverfsm.states.surface_register import SurfaceRegister, SurfaceRegistration
from liverfsm.states.register import RegistrationReport
from liverfsm.vision.metrics import OverlapMetrics

SLIP_AT_S = 1.0
SHAPE = (100, 80)  # rows x cols at 0.3 mm: 30 mm deep, 24 mm wide
SPACING = (0.3, 0.3)


class StubTruth:
    """A phantom 10 mm along x from the CT (12 mm after the slip), a flat body top at z 100."""

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.pose = np.eye(4)  # the probe's true pose, set by the test
        self.table_z_mm = 0.0
        self.label_acquisitions = False
        self.body = True

    def _shift(self, at_s: float | None) -> np.ndarray:
        t = self.clock.now() if at_s is None else at_s
        return np.array([10.0 if t < SLIP_AT_S else 12.0, 0.0, 0.0])

    @property
    def T_base_from_ct(self) -> np.ndarray:
        return make_T(np.eye(3), self._shift(None))

    def ct_to_base(self, points_ct: np.ndarray, at_s: float | None = None) -> np.ndarray:
        return np.asarray(points_ct, dtype=float) + self._shift(at_s)

    def seen_by_probe(self, points_base: np.ndarray, at_s: float | None = None) -> np.ndarray:
        return np.atleast_2d(points_base) + [0.0, 0.5, 0.0]

    def T_seen_from_true(self, at_base: np.ndarray) -> np.ndarray:
        return make_T(np.eye(3), np.array([0.0, 0.5, 0.0]))

    def surface_z_mm(self, x_mm: float, y_mm: float) -> float:
        return 100.0 if self.body else math.nan

    def true_probe_pose(self) -> np.ndarray:
        return self.pose.copy()

    def label_image(self) -> np.ndarray:
        return np.zeros(SHAPE, np.uint8)

    def hv_masks(self, branch_radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(SHAPE, bool), np.zeros(SHAPE, bool)


class StubProbe:
    """Frames 50 ms apart whose reported pose is the truth's pose (a perfectly calibrated probe)."""

    def __init__(self, clock: VirtualClock, truth: StubTruth) -> None:
        self.clock, self.truth = clock, truth
        self.fan: FanGeometry | None = None  # a linear probe's frame unless the test sets a convex one's fan

    def frame(self, newer_than_s: float | None = None) -> UsFrame:
        self.clock.sleep(0.05)
        return UsFrame(image=np.zeros(SHAPE, np.uint8), spacing_mm=SPACING, t_s=self.clock.now(), T_base_from_probe=self.truth.pose.copy(), fan=self.fan)


def observed_run(values: dict | None = None) -> tuple[Context, Rig, StubTruth, Observers]:
    clock = VirtualClock()
    truth = StubTruth(clock)
    rig = Rig(robot=None, camera=None, probe=StubProbe(clock, truth), clock=clock, calibration=Calibration(), truth=truth)  # type: ignore[arg-type]
    observer = TruthObserver.attach(rig)
    assert observer is not None
    observers = Observers([observer])
    ctx = Context(clock, CancelScope(), None, rig, values=values, observers=observers)
    observers.bind(ctx, rig)
    return ctx, rig, truth, observers


def probe_at(x_mm: float, z_mm: float = 40.0) -> np.ndarray:
    """Probe pointing along +z in the base frame (its x, the plane normal, is base x)."""
    return make_T(np.eye(3), np.array([x_mm, 0.0, z_mm]))


def test_image_targets_are_scored_against_the_truth_of_their_moment() -> None:
    ctx, rig, truth, observers = observed_run()
    observers.state_entered(ctx, StateVisit("Image", Image))
    results = []
    # target 0 before the slip: truly at (10, 0, 50); one image 0.3 mm off its plane
    t0 = TargetResult(index=0, ct_mm=[0.0, 0.0, 50.0], estimate_mm=[10.5, 0.0, 50.0], g_hat_mm=[11.0, 0.0, 50.0], images=1, started_s=rig.clock.now())
    truth.pose = probe_at(10.3)
    t0.frame_t_s.append(rig.probe.frame().t_s)
    rig.clock.sleep(2.0)  # the phantom slips meanwhile
    # target 1 after it: truly at (17, 0, 50); images 0.8 and 1.0 mm off, so not found
    t1 = TargetResult(index=1, ct_mm=[5.0, 0.0, 50.0], estimate_mm=[17.0, 0.0, 50.0], g_hat_mm=[17.0, 0.0, 50.0], images=2, started_s=rig.clock.now())
    for x in (17.8, 18.0):
        truth.pose = probe_at(x)
        t1.frame_t_s.append(rig.probe.frame().t_s)
    results = ctx.report("targets", [t0, t1])
    assert all(isinstance(t, ScoredTarget) for t in results)
    a, b = results
    assert a.truth_mm == [10.0, 0.0, 50.0] and b.truth_mm == [17.0, 0.0, 50.0]
    assert a.error_mm == pytest.approx(0.5) and a.plane_error_mm == pytest.approx(0.5)
    assert a.registration_error_mm == pytest.approx(1.0)
    assert a.registration_error_probe_mm == pytest.approx(math.hypot(1.0, 0.5))  # seen 0.5 mm to the side
    assert a.true_plane_distance_mm == pytest.approx([0.3]) and a.best_plane_distance_mm == pytest.approx(0.3) and a.found is True
    assert a.true_in_view == [True] and b.true_in_view == [True, True]
    assert b.true_plane_distance_mm == pytest.approx([0.8, 1.0]) and b.best_plane_distance_mm == pytest.approx(0.8)
    assert b.found is False and FOUND_WITHIN_MM == 0.5
    assert b.error_mm == pytest.approx(0.0) and b.registration_error_mm == pytest.approx(0.0)


def test_a_target_out_of_view_is_not_found_however_close_its_plane() -> None:
    ctx, rig, truth, observers = observed_run()
    observers.state_entered(ctx, StateVisit("Image", Image))
    t = TargetResult(index=0, ct_mm=[0.0, 0.0, 50.0], estimate_mm=[10.0, 0.0, 50.0], g_hat_mm=[10.0, 0.0, 50.0], images=1, started_s=0.0)
    truth.pose = probe_at(10.1, z_mm=-10.0)  # 60 mm above the target: deeper than the 30 mm image
    t.frame_t_s.append(rig.probe.frame().t_s)
    (scored,) = ctx.report("targets", [t])
    assert scored.true_plane_distance_mm == pytest.approx([0.1]) and scored.found is False
    assert scored.true_in_view == [False]


def test_a_target_in_the_frame_but_outside_the_fan_is_not_in_view() -> None:
    """A convex probe's frame is black outside its fan: a target 11 mm to the side at 2 mm depth
    lies in the 24 mm wide frame but outside a 60 degree fan from a 10 mm radius (half-width
    there 12 tan 30 = 6.9 mm); the same target on the centre line is in view."""
    ctx, rig, truth, observers = observed_run()
    rig.probe.inner.fan = FanGeometry(radius_mm=10.0, angle_deg=60.0, depth_mm=30.0)  # type: ignore[attr-defined]  # the tapped stub probe
    observers.state_entered(ctx, StateVisit("Image", Image))
    found = []
    for y_mm in (11.0, 0.0):
        t = TargetResult(index=0, ct_mm=[0.0, y_mm, 52.0], estimate_mm=[10.0, y_mm, 52.0], g_hat_mm=[10.0, y_mm, 52.0], images=1, started_s=0.0)
        truth.pose = probe_at(10.1, z_mm=50.0)
        t.frame_t_s.append(rig.probe.frame().t_s)
        (scored,) = ctx.report("targets", [t])
        found.append((scored.true_in_view, scored.found))
    assert found == [([False], False), ([True], True)]


def test_retract_clearance_is_the_true_tip_above_the_body_or_the_table() -> None:
    ctx, rig, truth, observers = observed_run()
    observers.state_entered(ctx, StateVisit("SafeRetract", SafeRetract))
    truth.pose = probe_at(430.0, z_mm=140.0)
    report = RetractReport(tcp_mm=[430.0, 0.0, 140.0], cleared_protective_stop=False, safety_normal=True, arm_reachable=True, retracted=True)
    scored = ctx.report("retract", report)
    assert isinstance(scored, ScoredRetract) and scored.true_tip_mm == [430.0, 0.0, 140.0] and scored.clearance_mm == 40.0
    truth.body = False  # off the body: above the table
    assert ctx.report("retract", report).clearance_mm == 140.0
    unreachable = RetractReport(safety_normal=False, arm_reachable=False, retracted=False, detail="link lost")
    assert ctx.report("retract", unreachable) is unreachable  # no arm, no pose to score


def test_registration_gets_its_target_errors() -> None:
    overlap = OverlapMetrics(precision=0.5, recall=0.5, dice=0.5, n_pred=2, n_truth=2, n_intersection=1)
    T = make_T(np.eye(3), np.array([11.0, 0.0, 0.0]))  # 1 mm off the truth along x
    surface = SurfaceRegistration(
        T_base_from_ct=T.tolist(), rms_mm=0.4, quality=0.9, camera_points=500, skin_points=900, start_yaw_deg=0.0,
        iterations=10, wall_time_s=0.1, before=overlap, after=overlap,
    )
    targets = np.array([[0.0, 0.0, 50.0], [5.0, 5.0, 60.0]])
    ctx, rig, truth, observers = observed_run(values={"registration": surface, "targets": targets})
    observers.state_entered(ctx, StateVisit("SurfaceRegister", SurfaceRegister))
    report = RegistrationReport(method="surface", attempt=1, before=overlap, after=overlap, quality=0.9, wall_time_s=0.1, start_yaw_deg=0.0, rms_mm=0.4)
    scored = ctx.report("registration", report)
    assert scored.tre_mm.per_target == pytest.approx([1.0, 1.0]) and scored.tre_mm.median == pytest.approx(1.0)
    assert scored.tre_probe_mm.per_target == pytest.approx([math.hypot(1.0, 0.5)] * 2)
    assert scored.calibration_error_mm.max == pytest.approx(0.5)
    assert scored.at_truth is None  # a surface registration has no vessel ceiling
    assert scored.rms_mm == 0.4 and scored.method == "surface"
