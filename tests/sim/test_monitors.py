"""Watchdog monitors: each trips exactly past its limit, and a trip in a move stops the arm."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from liverfsm.cancel import Cancelled, CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.drivers.base import ProbeTick, RobotTick
from liverfsm.drivers.monitors import (
    BlackFrames,
    BlackFramesParams,
    ForceLimit,
    ForceLimitParams,
    FrameStall,
    FrameStallParams,
    WorkspaceBox,
    WorkspaceBoxParams,
)
from liverfsm.drivers.sim.robot import ArmParams, SimArm, SimRobot
from liverfsm.geometry import probe_down_pose
from liverfsm.watchdog import Watchdogs

from tests.sim.doubles import ArmRecorder, Slab


def robot_tick(force=(0.0, 0.0, 0.0), tcp=(400.0, 0.0, 200.0), t=1.0) -> RobotTick:
    return RobotTick(t, np.array(tcp, dtype=float), np.array(force, dtype=float), 10.0, True)


def test_force_limit_trips_on_the_norm_above_the_limit():
    m = ForceLimit("force_limit", ForceLimitParams(max_force_n=30.0))
    assert m.check(robot_tick((0, 0, 29.9))) is None
    assert m.check(robot_tick((18.0, 0, 24.0))) is None  # norm 30.0: at the limit, not above
    trip = m.check(robot_tick((18.0, 0, 24.1), t=2.5))
    assert trip is not None and trip.monitor == "force_limit"
    assert trip.value == pytest.approx(np.hypot(18.0, 24.1)) and trip.limit == 30.0 and trip.t_s == 2.5
    assert "30" in trip.detail
    assert m.check(ProbeTick(1.0, 1.0, 0.0)) is None  # other samples are ignored
    with pytest.raises(ValidationError):
        ForceLimitParams(max_force_n=-1.0)
    with pytest.raises(ValidationError):
        ForceLimitParams(max_force_n=float("nan"))


def test_workspace_box_trips_outside_on_any_axis():
    m = WorkspaceBox("workspace", WorkspaceBoxParams(min_mm=(100, -200, 10), max_mm=(700, 200, 600)))
    assert m.check(robot_tick(tcp=(400, 0, 200))) is None
    assert m.check(robot_tick(tcp=(100, -200, 10))) is None  # on the boundary
    for tcp, value, limit in [((99, 0, 200), 99, 100), ((400, 201, 200), 201, 200), ((400, 0, 9.5), 9.5, 10)]:
        trip = m.check(robot_tick(tcp=tcp))
        assert trip is not None and trip.value == value and trip.limit == limit
    with pytest.raises(ValidationError, match="below"):
        WorkspaceBoxParams(min_mm=(0, 0, 0), max_mm=(10, 0, 10))


def test_workspace_trip_stops_a_move_at_the_box():
    arm = SimArm(Slab(top_mm=0.0, half_mm=1.0), ArmParams(), 0, probe_down_pose(np.array([400.0, 0, 300])))
    clock, scope = VirtualClock(), CancelScope()
    box = WorkspaceBox("workspace", WorkspaceBoxParams(min_mm=(150, -450, 0), max_mm=(450, 450, 900)))
    dogs = Watchdogs([box], scope)
    robot = SimRobot(arm, clock, scope, dogs)
    with pytest.raises(Cancelled) as exc:
        robot.move_linear(probe_down_pose(np.array([600.0, 0, 300])), 30.0, 100.0)
    assert exc.value.reason.monitor == "workspace"
    x = robot.tcp_pose()[0, 3]
    assert 450.0 < x <= 450.0 + 30.0 * 0.002 + 1e-9  # stopped on the first tick past the wall


def test_frame_stall_trips_when_the_newest_frame_is_too_old():
    m = FrameStall("frame_stall", FrameStallParams(max_age_s=0.5))
    assert m.check(ProbeTick(t_s=10.0, frame_t_s=9.6, mean_intensity=80.0)) is None
    assert m.check(ProbeTick(t_s=10.0, frame_t_s=9.5, mean_intensity=80.0)) is None
    trip = m.check(ProbeTick(t_s=10.01, frame_t_s=9.5, mean_intensity=80.0))
    assert trip is not None and trip.value == pytest.approx(0.51) and trip.limit == 0.5
    assert m.check(robot_tick()) is None


def test_black_frames_counts_consecutive_distinct_dark_frames():
    m = BlackFrames("black_frames", BlackFramesParams(min_mean_intensity=5.0, frames=3))
    t = 0.0

    def frame(mean: float, same: bool = False):
        nonlocal t
        if not same:
            t += 0.05
        return m.check(ProbeTick(t, t, mean))

    assert frame(1.0) is None and frame(1.0) is None
    assert frame(60.0) is None  # a good frame resets the run
    assert frame(0.0) is None and frame(0.0) is None
    assert frame(0.0, same=True) is None  # the same frame read twice counts once
    trip = frame(2.0)
    assert trip is not None and trip.value == 3.0 and trip.limit == 3.0


def test_monitor_trip_cancels_the_scope_only_when_armed():
    scope = CancelScope()
    dogs = Watchdogs([ForceLimit("force_limit", ForceLimitParams(max_force_n=10.0))], scope)
    dogs.armed = False
    assert dogs.tick(robot_tick((0, 0, 11.0))) is not None
    assert not scope.is_cancelled()  # recorded, but the safe state's retract is not cancelled
    dogs.armed = True
    dogs.tick(robot_tick((0, 0, 11.0)))
    assert scope.is_cancelled() and len(dogs.trips) == 2


def test_disarmed_trip_lets_the_retract_finish():
    arm = SimArm(Slab(top_mm=100.0), ArmParams(), 0, probe_down_pose(np.array([0.0, 0, 90.0])))
    clock, scope = VirtualClock(), CancelScope()
    rec = ArmRecorder(arm)
    dogs = Watchdogs([rec, ForceLimit("force_limit", ForceLimitParams(max_force_n=10.0))], scope)
    dogs.armed = False
    robot = SimRobot(arm, clock, scope, dogs)
    robot.move_linear(probe_down_pose(np.array([0.0, 0, 150.0])), 20.0, 100.0)
    assert robot.tcp_pose()[2, 3] == pytest.approx(150.0) and dogs.trips
