"""Moves between points on the body (issue 20): they clear the body along the whole path, slide
within its surface band, and notice a body that is not where the map says."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest

from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.context import Context
from liverfsm.drivers.base import Calibration, Rig, RobotTick
from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig
from liverfsm.drivers.sim.phantom import PhantomSpec
from liverfsm.drivers.sim.profiles import sim_profile
from liverfsm.drivers.sim.robot import ArmParams, SimArm, SimRobot
from liverfsm.geometry import probe_down_pose
from liverfsm.states.body_surface import BodySurface, camera_surface
from liverfsm.states.contact import body_mask
from liverfsm.states.motion import BodyMoves, ContactLost, MotionParams, PressParams, touch_down
from liverfsm.states.path_order import sweep_order, visit_order
from liverfsm.watchdog import Monitor, Trip, Watchdogs

from tests.sim.doubles import EllipticCylinder

QUIET = ArmParams(force_noise_n=0.0, force_bias_n=0.0, force_drift_n_per_sqrt_s=0.0, repeatability_mm=0.0)


class TipRecorder(Monitor):
    """Never trips; per robot tick the true tip's penetration of the surface and the true force."""

    def __init__(self, arm: SimArm) -> None:
        super().__init__("tip_recorder", Monitor.Params())
        self.arm = arm
        self.penetration_mm: list[float] = []
        self.force_n: list[float] = []
        self.tip: list[np.ndarray] = []

    def check(self, sample: Any) -> Trip | None:
        if isinstance(sample, RobotTick):
            self.penetration_mm.append(self.arm.penetration_mm())
            self.force_n.append(self.arm.contact_force_n())
            self.tip.append(self.arm.true_tip_mm())
        return None


def cylinder_rig(start=(0.0, 90.0, 135.0), params: ArmParams = QUIET, seed: int = 0) -> tuple[Rig, SimArm, TipRecorder]:
    body = EllipticCylinder(a_mm=130.0, b_mm=170.0)
    arm = SimArm(body, params, seed, probe_down_pose(np.array(start, dtype=float)))
    clock, scope = VirtualClock(), CancelScope()
    recorder = TipRecorder(arm)
    robot = SimRobot(arm, clock, scope, Watchdogs([recorder], scope))
    rig = Rig(robot=robot, camera=None, probe=None, clock=clock, calibration=Calibration())  # type: ignore[arg-type]
    return rig, arm, recorder


def sampled_map(offset_mm: float | Callable[[np.ndarray], np.ndarray] = 0.0) -> BodySurface:
    """The cylinder's top sampled every 2 mm, shifted up by ``offset_mm`` (a wrong map when not 0), or by ``offset_mm(y)``."""
    x, y = np.meshgrid(np.arange(-100.0, 100.0, 2.0), np.arange(-128.0, 128.0, 2.0), indexing="ij")
    z = np.asarray(EllipticCylinder(a_mm=130.0, b_mm=170.0).surface_z_mm(x, y)) + (offset_mm(y) if callable(offset_mm) else offset_mm)
    return BodySurface.from_points(np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1), "test")


def moves_on(rig: Rig, surface: BodySurface, motion: MotionParams | None = None) -> BodyMoves:
    ctx = Context(rig.clock, CancelScope(), resources=rig, values={"body_surface": surface})
    return BodyMoves(ctx, motion or MotionParams())


def test_a_transfer_over_a_crown_60_mm_above_the_start_clears_it_on_the_twin() -> None:
    """The twin's phantom, its camera's map: from one flank to the other, never deeper than the press."""
    scope = CancelScope()
    dogs = Watchdogs([], scope)
    rig = make_sim_rig(SimSettings(seed=3, profile="bench", phantom=PhantomSpec(ct_spacing_mm=2.0)), scope, dogs)
    recorder = TipRecorder(rig.robot.arm)  # type: ignore[attr-defined]
    dogs.monitors.append(recorder)
    world = rig.world
    robot = rig.robot
    robot.move_linear(probe_down_pose(np.array([430.0, 0.0, 500.0])), 50.0, 200.0)
    frame = rig.camera.capture()
    surface = camera_surface(frame, body_mask(frame.rgb, (0, 80, 30), (25, 255, 255)))
    x = 430.0
    ys = np.arange(-150.0, 150.0, 0.5)
    z = np.asarray(world.surface_z_mm(np.full_like(ys, x), ys))
    crown = float(np.nanmax(z))
    flank = np.isfinite(z) & (np.abs(z - (crown - 60.0)) < 1.0)
    y_right, y_left = float(ys[flank].min()), float(ys[flank].max())
    assert y_left - y_right > 150.0  # the two flanks, the crown between them
    robot.move_linear(probe_down_pose(np.array([x, y_right, crown + 20.0])), 50.0, 200.0)
    touch_down(rig, PressParams())
    start_z = float(rig.robot.tcp_pose()[2, 3])
    assert crown - start_z > 60.0  # pressed into the flank: the crown is more than 60 mm above the probe
    recorder.penetration_mm.clear()
    recorder.tip.clear()
    moves = moves_on(rig, surface)
    moves.to(x, y_left)
    stats = moves.log.section.states["-"]
    assert stats.lifts == 1 and stats.air_touches == 0 and stats.missed_contacts == 0
    pen = np.asarray(recorder.penetration_mm)
    press = max(pen[0], pen[-1])  # the press depths at the start and the goal (vertical: the flanks are steep)
    assert rig.robot.arm.contact_force_n() == pytest.approx(20.0, abs=1.0)  # type: ignore[attr-defined]
    assert pen.max() <= press + 0.3, f"the tip went {pen.max():.2f} mm into the body, the press {press:.2f} mm"
    tips = np.asarray(recorder.tip)
    over_crown = np.abs(tips[:, 1] - ys[np.nanargmax(z)]) < 20.0
    assert over_crown.any() and (-pen[over_crown]).min() >= MotionParams().clearance_mm - 2.0  # cleared the crown by the margin
    assert 0.0 < stats.peak_force_n < 30.0


def test_a_slide_follows_the_mapped_rise_and_a_path_off_the_band_lifts() -> None:
    rig, arm, recorder = cylinder_rig()
    touch_down(rig, PressParams())
    moves = moves_on(rig, sampled_map())
    z0 = float(rig.robot.tcp_pose()[2, 3])
    moves.to(0.0, 70.0)  # 20 mm towards the crown on the flank: the surface rises ~15 mm, a slide
    stats = moves.log.section.states["-"]
    assert stats.slides == 1 and stats.lifts == 0
    assert float(rig.robot.tcp_pose()[2, 3]) - z0 > 10.0
    assert max(recorder.force_n) < 30.0
    moves.to(0.0, -70.0)  # across the crown: off the band, a lift
    assert stats.lifts == 1
    assert max(recorder.force_n) < 30.0 and arm.contact_force_n() == pytest.approx(20.0, abs=1.0)


def test_a_body_higher_than_mapped_is_touched_early_and_in_the_air_not_pushed_into() -> None:
    """The map 40 mm too low: the travel touches the crown, rises and goes on; the descent touches early."""
    rig, arm, recorder = cylinder_rig()
    touch_down(rig, PressParams())
    moves = moves_on(rig, sampled_map(-40.0))
    moves.to(0.0, -90.0)
    stats = moves.log.section.states["-"]
    assert stats.air_touches >= 1 and stats.early_contacts == 1
    assert max(recorder.force_n) < 30.0
    assert arm.contact_force_n() == pytest.approx(20.0, abs=1.0)


def test_a_body_lower_than_mapped_is_reported_not_searched_for_forever() -> None:
    """The map 40 mm too high (a body that moved away): no contact within search_below_mm raises ContactLost."""
    rig, arm, recorder = cylinder_rig()
    touch_down(rig, PressParams())
    moves = moves_on(rig, sampled_map(40.0))
    with pytest.raises(ContactLost, match="below the mapped surface"):
        moves.to(0.0, -90.0)
    assert moves.log.section.states["-"].missed_contacts == 1
    assert arm.contact_force_n() == 0.0  # stopped in the air, above the body
    # and a body 20 mm lower than mapped is found by the slow approach
    rig, arm, recorder = cylinder_rig()
    touch_down(rig, PressParams())
    moves = moves_on(rig, sampled_map(20.0))
    moves.to(0.0, -90.0)
    assert arm.contact_force_n() == pytest.approx(20.0, abs=1.0)
    assert max(recorder.force_n) < 30.0


def test_a_probe_far_under_the_map_lifts_instead_of_sliding_into_the_flank() -> None:
    """The map 30 mm too high on the flank where the probe stands (a body that moved, hard seed 6202:
    the probe 50 mm under the map, its tip against the side), 10 mm at the goal 20 mm towards the
    crown, smoothly (within the slide's band). A slide would follow the map's rise (5 mm down where
    the body rises 15: 36.7 N on seed 6202); the move lifts, travels and touches down instead."""
    wrong_on_the_flank = sampled_map(lambda y: 30.0 * np.clip((y - 60.0) / 30.0, 0.0, 1.0))
    rig, arm, recorder = cylinder_rig()
    touch_down(rig, PressParams())
    moves = moves_on(rig, wrong_on_the_flank)
    start = rig.robot.tcp_pose()[:3, 3]
    assert start[2] < float(wrong_on_the_flank.heights_at_mm(start[:2])[0]) - MotionParams().search_below_mm
    moves.to(0.0, 70.0)
    stats = moves.log.section.states["-"]
    assert stats.slides == 0 and stats.lifts == 1
    assert max(recorder.force_n) < 30.0 and arm.contact_force_n() == pytest.approx(20.0, abs=1.0)
    assert rig.robot.tcp_pose()[1, 3] == pytest.approx(70.0, abs=0.5)


def test_no_map_no_move_in_the_air() -> None:
    rig, _, _ = cylinder_rig()
    touch_down(rig, PressParams())
    ctx = Context(rig.clock, CancelScope(), resources=rig)
    with pytest.raises(ContactLost, match="no body surface"):
        BodyMoves(ctx, MotionParams()).to(0.0, -90.0)


def test_the_surface_map_combines_checkpoints_and_clears_under_the_footprint() -> None:
    cam = sampled_map()
    ct = sampled_map(3.0)
    both = cam.higher(ct)
    assert both.source == "test+test"
    np.testing.assert_allclose(both.grid()[np.isfinite(both.grid())], ct.grid()[np.isfinite(ct.grid())])
    again = BodySurface.model_validate(both.model_dump(mode="json"))
    np.testing.assert_array_equal(again.grid(), both.grid())
    # the crown is under a path across it; a footprint sees the higher cell beside the tip
    assert cam.path_heights_mm(np.array([0.0, 100.0]), np.array([0.0, -100.0]), 0.0).max() == pytest.approx(170.0, abs=0.5)
    beside = cam.footprint_heights_mm(np.array([0.0, 60.0]), 15.0)[0]
    assert beside > float(cam.footprint_heights_mm(np.array([0.0, 60.0]), 0.0)[0]) + 5.0


def test_visit_order_walks_grid_columns_in_contact() -> None:
    """The paper's 10 x 10 grid (2.2 mm inferior-superior, 11.1 mm left-right): no move needs a lift."""
    x, y = np.meshgrid(np.linspace(-10, 10, 10), np.linspace(-50, 50, 10), indexing="ij")
    grid = np.stack([x.ravel(), y.ravel()], axis=1)
    order = visit_order(np.array([0.0, 0.0]), grid, slide_mm=25.0)
    assert sorted(order) == list(range(100))
    steps = np.linalg.norm(np.diff(grid[order], axis=0), axis=1)
    assert steps.max() < 25.0
    assert steps.sum() < 0.25 * np.linalg.norm(np.diff(grid, axis=0), axis=1).sum()  # the list's order: 9 jumps back of 100 mm


def test_sweeps_up_the_line_slide_between_them_whatever_the_rounding() -> None:
    """SliceMatch's sweeps (20 mm each, towards +x) of the eval grid's 10 centres, 2.3 mm apart,
    from a probe in the middle: every transfer from a sweep's end to the next one's start slides,
    and a 1e-12 mm change of the centres (the paper registration's run-to-run noise) keeps the order."""
    rng = np.random.default_rng(0)
    centres = 413.7 + 2.35 * rng.permutation(10)
    order = sweep_order(centres)
    assert sorted(order) == list(range(10)) and np.all(np.diff(centres[order]) > 0)
    ends, starts = centres[order][:-1] + 10.0, centres[order][1:] - 10.0
    assert np.abs(starts - ends).max() < 25.0
    assert sweep_order(centres + rng.normal(0.0, 1e-12, 10)) == order
    # an order of the centres alone walks down the line from a probe above it: each transfer is gap + 20 mm
    tour = centres[visit_order(np.array([440.0, 0.0]), np.column_stack([centres, np.zeros(10)]), 25.0)]
    assert np.all(np.diff(tour) < 0)
    assert np.abs(np.diff(tour)).sum() + 9 * 20.0 > 1.2 * np.abs(starts - ends).sum()
    assert sweep_order([5.0, 1.0, 5.0, 3.0]) == [1, 3, 0, 2]  # equal centres keep the given order


def test_the_way_back_from_the_camera_view_touches_down_through_the_hard_sensors_drift() -> None:
    """SurfaceRegister's way back: from 300 mm above the body, on the sensor zeroed up there.

    The hard profile's F/T sensor (0.8 N noise, 0.15 N/sqrt(s) drift) can read the touch-down
    threshold in the air on so long a way down; on seeds 0, 18 and 35 it did, and the probe pressed
    100 steps into the air (hard seed 6200's abort). A touch on the fast part is now checked by
    backing off, zeroing and coming down slowly. On seed 143 single samples over the threshold
    after the travel counted as four touches in the air; an air touch now needs the averaged force
    to agree. Every way back ends on the body at the force.
    """
    arm_params = sim_profile("hard").arm
    false_touches = 0
    for seed in (0, 18, 35, 143):  # 4 of the 13 of 200 seeds whose way back failed before the checks
        rig, arm, recorder = cylinder_rig((0.0, 30.0, 200.0), arm_params, seed)
        robot = rig.robot
        touch_down(rig, PressParams())
        moves = moves_on(rig, sampled_map())
        back = robot.tcp_pose()[:3, 3].copy()
        moves.clear_body()
        robot.move_linear(probe_down_pose(np.array([60.0, 0.0, 500.0])), 30.0, 100.0)  # the camera view
        recorder.force_n.clear()
        moves.to(back[0], back[1])
        stats = moves.log.section.states["-"]
        assert stats.missed_contacts == 0 and stats.early_contacts == 0  # the map is right: nothing was there early
        false_touches += stats.false_touches
        assert arm.contact_force_n() == pytest.approx(20.0, abs=1.5), f"seed {seed}"
        assert float(np.linalg.norm(robot.tcp_pose()[:2, 3] - back[:2])) < 0.5
        assert max(recorder.force_n) < 30.0
    assert false_touches >= 3  # each of them read a touch in the air, and went on down
