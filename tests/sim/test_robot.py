"""The twin's arm: contact physics, move timing, watchdog stops, force hold, contact search."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from liverfsm.cancel import CancelReason, Cancelled, CancelScope, CancelToken
from liverfsm.clock import VirtualClock
from liverfsm.drivers.base import ForceHold, ProtectiveStop
from liverfsm.drivers.monitors import ForceLimit, ForceLimitParams
from liverfsm.drivers.sim.robot import ArmParams, SimArm, SimRobot, tissue_force_n
from liverfsm.drivers.trajectory import linear_profile, trapezoid_arc_mm, trapezoid_duration_s
from liverfsm.geometry import probe_down_pose, rot_x, make_T
from liverfsm.watchdog import Watchdogs

from tests.sim.doubles import ArmRecorder, EllipticCylinder, Slab

TICK = 0.002


def make_robot(surface, start=(0.0, 0.0, 150.0), params: ArmParams | None = None, monitors=(), seed: int = 0):
    arm = SimArm(surface, params or ArmParams(), seed, probe_down_pose(np.array(start, dtype=float)))
    clock = VirtualClock()
    scope = CancelScope()
    dogs = Watchdogs(list(monitors), scope)
    return SimRobot(arm, clock, scope, dogs), arm, clock, scope, dogs


def pose_at(x: float, y: float, z: float) -> np.ndarray:
    return probe_down_pose(np.array([x, y, z]))


# -- trajectory ---------------------------------------------------------------------------


def test_trapezoid_duration_matches_the_formula():
    # 100 mm at 30 mm/s, 100 mm/s^2: two 0.3 s ramps (4.5 mm each) and 91 mm of cruise
    assert trapezoid_duration_s(100, 30, 100) == pytest.approx(0.6 + 91 / 30)
    # 2 mm never reaches 30 mm/s: triangular, 2 sqrt(d / a)
    assert trapezoid_duration_s(2, 30, 100) == pytest.approx(2 * math.sqrt(2 / 100))
    arc = trapezoid_arc_mm(100, 30, 100, TICK)
    assert arc[-1] == 100.0 and np.all(np.diff(arc) >= 0)
    assert np.diff(arc).max() / TICK == pytest.approx(30, abs=1e-6)
    assert np.abs(np.diff(arc, 2)).max() / TICK**2 <= 100 * (1 + 1e-6) + 1e-6 / TICK**2


def test_linear_profile_keeps_orientation_and_ends_on_goal():
    T0 = pose_at(0, 0, 100)
    T1 = pose_at(50, 20, 80)
    poses = list(linear_profile(T0, T1, 30, 100, TICK))
    assert len(poses) == math.ceil(trapezoid_duration_s(np.linalg.norm([50, 20, 20]), 30, 100) / TICK - 1e-9)
    np.testing.assert_array_equal(poses[-1], T1)
    for T in poses[::50]:
        np.testing.assert_allclose(T[:3, :3], T0[:3, :3], atol=1e-12)
        # on the straight segment
        d = T[:3, 3] - T0[:3, 3]
        assert np.linalg.norm(np.cross(d, T1[:3, 3] - T0[:3, 3])) < 1e-9
    # a rotation is slerped: half way in path, half way in angle
    T2 = make_T(T0[:3, :3] @ rot_x(0.2), [100, 0, 100])
    mid = list(linear_profile(T0, T2, 30, 100, TICK))
    half = min(mid, key=lambda T: abs(T[0, 3] - 50))
    angle = np.arccos((np.trace(T0[:3, :3].T @ half[:3, :3]) - 1) / 2)
    assert angle == pytest.approx(0.1, abs=0.002)


# -- contact physics ----------------------------------------------------------------------


def test_force_rises_monotonically_and_faster_than_linear():
    params = ArmParams()
    arm = SimArm(Slab(top_mm=100.0), params, 0, pose_at(0, 0, 120))
    depths = np.linspace(0.0, 12.0, 25)  # up to 120 N, below the 150 N protective stop
    forces = []
    for d in depths:
        arm.set_pose(pose_at(0, 0, 100.0 - d))
        arm.advance(TICK)
        forces.append(arm.contact_force_n())
        assert arm.penetration_mm() == pytest.approx(d, abs=1e-9)
    forces = np.array(forces)
    assert forces[0] == 0.0
    assert np.all(np.diff(forces) > 0)
    assert np.all(np.diff(forces, 2) > 0)  # stiffens with depth
    f_at = dict(zip(np.round(depths, 1), forces))
    assert f_at[4.0] == pytest.approx(20.0)  # 20 N at 4 mm, the US compression push at 20 N
    assert f_at[3.5] < 20.0 < f_at[4.5]
    assert tissue_force_n(4.0, params) == pytest.approx(f_at[4.0])
    # the raw sensor reads the force plus bias and noise, pressing down reads +z
    assert arm.wrench()[2] == pytest.approx(forces[-1] + arm._bias[2], abs=6 * params.force_noise_n + 0.1)


def test_table_is_stiff_and_only_contact_off_the_body():
    arm = SimArm(Slab(top_mm=100.0, half_mm=50.0), ArmParams(), 0, pose_at(200, 0, 5))
    arm.advance(TICK)
    assert arm.contact_force_n() == 0.0 and arm.penetration_mm() == pytest.approx(-5.0)
    arm.set_pose(pose_at(200, 0, -0.1))
    arm.advance(TICK)
    assert arm.contact_force_n() == pytest.approx(50.0)  # 0.1 mm into a 500 N/mm table


def test_calibration_error_moves_the_true_tip_not_the_reported_pose():
    err = make_T(translation=[1.5, -0.5, 2.0])
    arm = SimArm(Slab(top_mm=100.0), ArmParams(repeatability_mm=0.0), 0, pose_at(0, 0, 100), T_true_from_cmd=err)
    arm.advance(TICK)
    np.testing.assert_allclose(arm.pose()[:3, 3], [0, 0, 100])
    # true = cmd @ inv(T_true_from_cmd); the probe points down (tool z = -base z)
    np.testing.assert_allclose(arm.true_probe_pose()[:3, 3], [-1.5, -0.5, 102.0])
    np.testing.assert_allclose(arm.true_tip_mm(), arm.true_probe_pose()[:3, 3])
    assert arm.contact_force_n() == 0.0  # the true tip is 2 mm above the surface


def test_repeatability_is_drawn_per_move_end():
    arm = SimArm(Slab(), ArmParams(repeatability_mm=0.1), 3, pose_at(0, 0, 150))
    offsets = []
    for _ in range(400):
        arm.finish_move()
        offsets.append(arm.true_probe_pose()[:3, 3] - arm.pose()[:3, 3])
    offsets = np.array(offsets)
    assert offsets.std(axis=0) == pytest.approx([0.1, 0.1, 0.1], rel=0.15)


def test_sensor_drift_and_noise_statistics():
    params = ArmParams(force_noise_n=0.4, force_drift_n_per_sqrt_s=0.05, force_bias_n=3.0)
    stds, drifts = [], []
    for seed in range(6):
        arm = SimArm(Slab(top_mm=0.0, half_mm=1.0), params, seed, pose_at(500, 0, 300))
        w = []
        for _ in range(30000):  # 60 s
            arm.advance(TICK)
            w.append(arm.wrench()[2])
        w = np.array(w) - arm._bias[2]
        stds.append(np.diff(w[:2000]).std() / math.sqrt(2))
        drifts.append(w[-500:].mean() - w[:500].mean())
    assert np.mean(stds) == pytest.approx(0.4, rel=0.1)
    # a 60 s random walk of 0.05 N/sqrt(s): std ~0.39 N
    assert 0.1 < np.sqrt(np.mean(np.square(drifts))) < 0.9


def test_same_seed_same_readings_other_seed_differs():
    def readings(seed: int) -> np.ndarray:
        arm = SimArm(Slab(), ArmParams(), seed, pose_at(0, 0, 95))
        out = []
        for _ in range(50):
            arm.advance(TICK)
            out.append(arm.wrench())
        arm.finish_move()
        out.append(arm.true_probe_pose()[:3, 3])
        return np.concatenate(out)

    np.testing.assert_array_equal(readings(5), readings(5))
    assert np.abs(readings(5) - readings(6)).max() > 0.1


# -- SimRobot: timing -----------------------------------------------------------------------


def test_move_takes_trapezoid_time_on_the_virtual_clock_and_little_wall_time():
    robot, arm, clock, _, _ = make_robot(Slab(top_mm=0.0, half_mm=1.0), start=(400, 0, 300))
    goal = pose_at(500, 0, 300)
    t0 = time.perf_counter()
    robot.move_linear(goal, 30.0, 100.0)
    wall = time.perf_counter() - t0
    expected = 0.6 + 91 / 30  # 3.633 s
    assert clock.now() == pytest.approx(math.ceil(expected / TICK) * TICK, abs=1e-9)
    np.testing.assert_allclose(robot.tcp_pose(), goal)
    assert wall < 0.25  # benchmarks/sim_robot.py prints the median (~20 ms)
    # a short move is triangular
    robot.move_linear(pose_at(500, 2, 300), 30.0, 100.0)
    assert clock.now() - expected == pytest.approx(2 * math.sqrt(2 / 100), abs=2 * TICK)


def test_move_rejects_bad_requests():
    robot, *_ = make_robot(Slab())
    with pytest.raises(ValueError, match="speed"):
        robot.move_linear(pose_at(10, 0, 150), 0.0, 100.0)
    with pytest.raises(ValueError, match="speed"):
        robot.move_linear(pose_at(10, 0, 150), 5000.0, 100.0)
    with pytest.raises(ValueError, match="finite"):
        robot.move_linear(np.full((4, 4), np.nan), 10.0, 100.0)
    bad = pose_at(10, 0, 150)
    bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="orthonormal"):
        robot.move_linear(bad, 10.0, 100.0)


# -- SimRobot: stops ---------------------------------------------------------------------------


def test_force_limit_trip_stops_the_arm_within_one_tick():
    params = ArmParams(force_noise_n=0.0, force_drift_n_per_sqrt_s=0.0, force_bias_n=0.0)
    robot, arm, clock, scope, dogs = make_robot(Slab(top_mm=100.0), start=(0, 0, 105), params=params)
    limit = ForceLimit("force_limit", ForceLimitParams(max_force_n=10.0))
    rec = ArmRecorder(arm)
    dogs.monitors[:] = [rec, limit]
    with pytest.raises(Cancelled) as exc:
        robot.move_linear(pose_at(0, 0, 80), 20.0, 200.0)
    assert exc.value.reason.kind == "watchdog" and exc.value.reason.monitor == "force_limit"
    trip = dogs.trips[0]
    assert trip.value > 10.0
    # the arm stopped at the pose of the tick that tripped: no further tick, no further motion
    assert clock.now() == pytest.approx(trip.t_s)
    assert rec.t_s[-1] == pytest.approx(trip.t_s)
    assert robot.tcp_pose()[2, 3] == pytest.approx(rec.tcp_z[-1])
    # one tick of travel at 20 mm/s adds at most stiffness * 0.04 mm to the force
    dF = (params.tissue_k1_n_per_mm + 2 * params.tissue_k2_n_per_mm2 * 10) * 20.0 * TICK
    assert arm.contact_force_n() <= 10.0 + dF
    # and the stop holds: time passing does not move it
    robot.contact_force_n()
    assert robot.tcp_pose()[2, 3] == pytest.approx(rec.tcp_z[-1])


def test_timeout_stops_a_move_at_the_next_tick():
    robot, arm, clock, scope, _ = make_robot(Slab(top_mm=0.0, half_mm=1.0), start=(400, 0, 300))
    scope.enter(CancelToken(now=clock.now, deadline_s=1.0))
    with pytest.raises(Cancelled) as exc:
        robot.move_linear(pose_at(500, 0, 300), 30.0, 100.0)
    assert exc.value.reason.kind == "timeout"
    assert 1.0 < clock.now() <= 1.0 + TICK + 1e-9
    x_at_stop = robot.tcp_pose()[0, 3]
    # where the trapezoid is after the last tick before the deadline
    arc = trapezoid_arc_mm(100, 30, 100, TICK)
    assert x_at_stop == pytest.approx(400 + arc[round(clock.now() / TICK) - 1], abs=1e-9)
    # a cancelled state cannot start another move
    with pytest.raises(Cancelled):
        robot.move_linear(pose_at(400, 0, 300), 30.0, 100.0)
    np.testing.assert_allclose(robot.tcp_pose()[0, 3], x_at_stop)


def test_operator_cancel_from_outside_stops_at_the_next_tick():
    robot, arm, clock, scope, dogs = make_robot(Slab(top_mm=0.0, half_mm=1.0), start=(400, 0, 300))

    class CancelAt(ArmRecorder):
        def check(self, sample):
            if sample.t_s >= 0.5 and not scope.is_cancelled():
                scope.cancel(CancelReason(kind="operator", detail="test"))
            return super().check(sample)

    rec = CancelAt(arm)
    dogs.monitors[:] = [rec]
    with pytest.raises(Cancelled):
        robot.move_linear(pose_at(500, 0, 300), 30.0, 100.0)
    assert clock.now() == pytest.approx(0.5, abs=TICK)


def test_protective_stop_above_the_hard_limit_latches_and_unlocks():
    robot, arm, clock, scope, _ = make_robot(Slab(top_mm=100.0), start=(0, 0, 102))
    with pytest.raises(ProtectiveStop, match="150"):
        robot.move_linear(pose_at(0, 0, 50), 5.0, 100.0)
    status = robot.safety_status()
    assert status.protective_stop and not status.normal
    assert 150.0 < arm.contact_force_n() < 152.0  # frozen on the tick it crossed
    z_frozen = robot.tcp_pose()[2, 3]
    with pytest.raises(ProtectiveStop):
        robot.move_linear(pose_at(0, 0, 120), 10.0, 100.0)
    assert robot.tcp_pose()[2, 3] == z_frozen
    assert robot.unlock_protective_stop()
    assert robot.safety_status().normal
    robot.move_linear(pose_at(0, 0, 120), 10.0, 100.0)  # retract works after the unlock
    assert arm.contact_force_n() == 0.0 and robot.tcp_pose()[2, 3] == pytest.approx(120.0)


# -- SimRobot: contact and force hold ---------------------------------------------------------


def test_move_until_contact_finds_the_surface_within_a_millimetre():
    for seed in range(3):
        robot, arm, clock, _, _ = make_robot(Slab(top_mm=100.0), start=(0, 0, 150), seed=seed)
        robot.zero_force_sensor()
        assert np.linalg.norm(robot.contact_force_n()) < 2.0
        assert robot.move_until_contact(np.array([0, 0, -1.0]), 10.0, 1.0, 100.0)
        assert 0.0 < arm.penetration_mm() <= 1.2
        assert clock.now() == pytest.approx(5.0 + 0.1, abs=0.2)  # 50 mm at 10 mm/s plus the ramp
    # nothing there: travels the whole way and says so
    robot, arm, clock, _, _ = make_robot(Slab(top_mm=100.0), start=(0, 0, 150))
    robot.zero_force_sensor()
    assert not robot.move_until_contact(np.array([0, 0, -1.0]), 10.0, 1.0, 20.0)
    assert robot.tcp_pose()[2, 3] == pytest.approx(130.0)


def _contact_and_press(robot: SimRobot, hold: ForceHold) -> None:
    robot.zero_force_sensor()
    assert robot.move_until_contact(np.array([0, 0, -1.0]), 10.0, 1.0, 200.0)
    robot.move_linear(robot.tcp_pose(), 10.0, 100.0, hold_force=hold)  # press to the target where it stands


def test_hold_force_keeps_the_band_across_a_lateral_move_over_a_curved_surface():
    hold = ForceHold(target_n=20.0, tolerance_n=1.0)
    surface = EllipticCylinder(a_mm=130.0, b_mm=170.0)  # slope up to ~0.6 at y = 60 mm
    robot, arm, clock, _, dogs = make_robot(surface, start=(400, -30, 250))
    rec = ArmRecorder(arm)
    dogs.monitors[:] = [rec]
    _contact_and_press(robot, hold)
    assert abs(arm.contact_force_n() - 20.0) < 1.0
    n0 = len(rec.force_n)
    goal = robot.tcp_pose()
    goal[1, 3] += 60.0
    robot.move_linear(goal, 10.0, 100.0, hold_force=hold)
    f = np.array(rec.force_n[n0:])
    assert f.size > 2500  # ~6 s of ticks
    assert np.all(np.abs(f - 20.0) < 1.0), (f.min(), f.max())
    # the TCP followed the surface: over the crest (y = 0) it rose by what the body rises there
    z = np.array(rec.tcp_z[n0:])
    rise = surface.surface_z_mm(0.0, 0.0) - surface.surface_z_mm(0.0, -30.0)  # 4.6 mm
    assert z.max() - z[0] == pytest.approx(rise, abs=0.8)  # plus the slope's normal-depth change
    assert robot.tcp_pose()[1, 3] == pytest.approx(30.0)

    # the same move position-only (the authors' waypoints) drifts out of the band
    robot2, arm2, _, _, dogs2 = make_robot(surface, start=(400, -30, 250))
    rec2 = ArmRecorder(arm2)
    dogs2.monitors[:] = [rec2]
    _contact_and_press(robot2, hold)
    goal2 = robot2.tcp_pose()
    goal2[1, 3] = 30.0  # same depth at the far end: a straight line cuts into the crest
    n2 = len(rec2.force_n)
    robot2.move_linear(goal2, 10.0, 100.0)
    f2 = np.array(rec2.force_n[n2:])
    assert f2.max() > 30.0  # ~4.6 mm deeper over the crest


def test_zeroing_removes_the_bias_and_pressing_down_reads_positive_z():
    robot, arm, _, _, _ = make_robot(Slab(top_mm=100.0), start=(0, 0, 120))
    raw = robot.contact_force_n()
    assert np.linalg.norm(raw) > 0.5  # bias before zeroing (std 3 N per axis)
    robot.zero_force_sensor()
    robot.settle(0.02)
    assert np.linalg.norm(robot.contact_force_n()) < 2.0
    _contact_and_press(robot, ForceHold())
    f = robot.contact_force_n()
    assert f[2] == pytest.approx(20.0, abs=1.5) and abs(f[0]) < 1.5 and abs(f[1]) < 1.5
