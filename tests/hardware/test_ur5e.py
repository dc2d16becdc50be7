"""The real ur_rtde client, through UR5eRobot, against the fake UR controller process."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from liverfsm.cancel import CancelReason, CancelScope, CancelToken, Cancelled
from liverfsm.drivers.base import ForceHold, ProtectiveStop, RobotTick
from liverfsm.drivers.monitors import ForceLimit, ForceLimitParams
from liverfsm.drivers.sim.robot import ArmParams, tissue_force_n
from liverfsm.drivers.ur5e import ReconnectPolicy, RobotConnectionError, UR5eRobot, UR5eSettings
from liverfsm.geometry import probe_down_pose
from liverfsm.watchdog import Monitor, MonitorParams, Trip, Watchdogs

from .conftest import FakeUR, start_fake, stop_fake

SURFACE_Z = 120.0
START = (500.0, 0.0, 160.0)
DT = 0.002


class ForceRecorder(Monitor):
    """Keeps the force norm of every RobotTick (a consumer of the samples, never trips)."""

    def __init__(self) -> None:
        super().__init__("recorder", MonitorParams())
        self.samples: list[tuple[float, float, float]] = []  # (t, x, |f|)

    def check(self, sample: Any) -> Trip | None:
        if isinstance(sample, RobotTick):
            self.samples.append((sample.t_s, float(sample.tcp_mm[0]), float(np.linalg.norm(sample.force_n))))
        return None


def connect(fake: FakeUR, scope: CancelScope, monitors: list[Monitor], **settings: Any) -> UR5eRobot:
    # a loaded 2-core test machine can starve the client's kicks for more than the 100 ms of the
    # production default (10 Hz): give the controller-side watchdog 0.5 s here; the fake itself
    # (a Python process) can stall as long, so the client's no-state limit gets the same 0.5 s
    settings.setdefault("controller_watchdog_hz", 2.0)
    settings.setdefault("state_timeout_s", 0.5)
    # ... and a blocking stop (speedStop) waits on that fake: over its 0.58 s bound (0.5 s plus the
    # braking) the link counts as lost, and this module's one connection with it, so every test
    # after one stall failed in its setup (2026-12-15 and 12-25, full suite): 1.5 s here; the
    # bound itself is tests/hardware/test_ur_link_loss.py's
    settings.setdefault("command_timeout_s", 1.5)
    robot = UR5eRobot(UR5eSettings(host=fake.host, **settings), scope, Watchdogs(monitors, scope))
    robot.connect()
    return robot


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[FakeUR, UR5eRobot, CancelScope]]:
    """One fake controller (ideal sensor, a body top tilted 0.1 along x) and a connected robot."""
    fake = start_fake(
        tmp_path_factory.mktemp("ur"),
        "--profile", "ideal", "--surface", "plane", "--surface-z-mm", str(SURFACE_Z), "--surface-slope", "0.1", "--start-mm", *map(str, START),
    )
    scope = CancelScope()
    robot = None
    try:
        robot = connect(fake, scope, [])
        yield fake, robot, scope
    finally:
        if robot is not None:
            robot.close()
        stop_fake(fake)


@pytest.fixture
def fresh(bench: tuple[FakeUR, UR5eRobot, CancelScope]) -> tuple[FakeUR, UR5eRobot, CancelScope]:
    """The bench with a new cancel token, no monitors, and the probe back in the air at START."""
    fake, robot, scope = bench
    scope.enter(CancelToken())
    robot.watchdogs.monitors = []
    robot.move_linear(probe_down_pose(np.array(START)), 40.0, 1000.0)  # may start in contact: under the 50 mm/s cap
    robot.zero_force_sensor()
    return fake, robot, scope


def test_connect_sets_the_probe_tip_as_tcp_and_move_linear_reaches_the_pose(fresh) -> None:
    fake, robot, _ = fresh
    # the controller reports the probe tip: the fake's arm pose equals what the client sees
    assert np.allclose(robot.tcp_pose(), np.asarray(fake.status()["probe_pose_mm"]), atol=1e-6)
    goal = probe_down_pose(np.array([460.0, 25.0, 180.0]), yaw_rad=0.2)
    t0 = time.monotonic()
    robot.move_linear(goal, 100.0, 500.0)
    elapsed = time.monotonic() - t0
    T = robot.tcp_pose()
    # the move returns once the controller's async flag clears and the pose is within the goal
    # tolerance; the pose the client reads may still be a package old (a loaded machine): the
    # controller itself stands at the goal within a few packages
    assert np.linalg.norm(T[:3, 3] - goal[:3, 3]) <= robot.settings.goal_tolerance_mm
    deadline = time.monotonic() + 0.2
    while np.linalg.norm(T[:3, 3] - goal[:3, 3]) >= 0.01 and time.monotonic() < deadline:
        time.sleep(0.002)
        T = robot.tcp_pose()
    assert np.linalg.norm(T[:3, 3] - goal[:3, 3]) < 0.01
    assert np.allclose(T[:3, :3], goal[:3, :3], atol=1e-6)
    # 47 mm at 100 mm/s with 500 mm/s^2 ramps takes 0.67 s on the controller's clock
    assert 0.6 < elapsed < 1.5
    with pytest.raises(ValueError):
        robot.move_linear(goal, 1000.0, 500.0)  # above the speed cap


def test_cancelled_move_stops_the_arm_short_of_the_goal(fresh) -> None:
    fake, robot, scope = fresh
    goal = probe_down_pose(np.array([600.0, 0.0, 160.0]))
    timer = threading.Timer(0.3, lambda: scope.cancel(CancelReason(kind="operator", detail="test")))
    timer.start()
    t_cancel = time.monotonic()
    with pytest.raises(Cancelled):
        robot.move_linear(goal, 50.0, 500.0)
    timer.join()
    time.sleep(0.1)
    status = fake.status()
    x = status["tcp_pose_mm"][0][3]
    assert 510.0 < x < 530.0  # 0.3 s at 50 mm/s, not the goal at 600
    assert np.linalg.norm(status["velocity_mm_s"]) < 1e-6
    stops = [e for e in fake.events(t_cancel) if e["kind"] == "stop_received"]
    assert stops, "the controller never saw a stop command"


def test_move_until_contact_stops_on_the_twins_surface(fresh) -> None:
    _, robot, _ = fresh
    assert not robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 20.0, 5.0, 20.0)  # air only
    found = robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 20.0, 5.0, 100.0)
    assert found
    z = robot.tcp_pose()[2, 3]
    depth = SURFACE_Z - z
    # the twin's tissue law gives 5 N at 3.82 mm; detection lag and braking add a little
    assert tissue_force_n(depth - 0.5, ArmParams()) < 5.0 < tissue_force_n(depth + 0.1, ArmParams()) + 2.0
    assert 4.5 < float(robot.contact_force_n()[2]) < 8.0


def _contact(robot: UR5eRobot, target_n: float) -> None:
    assert robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 20.0, 3.0, 100.0)
    hold = ForceHold(target_n=target_n, tolerance_n=1.0)
    robot.move_linear(robot.tcp_pose(), 10.0, 100.0, hold_force=hold)  # settle on the target force


def test_force_hold_keeps_the_force_in_band_over_a_tilted_body(fresh) -> None:
    _, robot, _ = fresh
    recorder = ForceRecorder()
    robot.watchdogs.monitors = [recorder]
    _contact(robot, 20.0)
    f0 = float(np.linalg.norm(robot.contact_force_n()))
    assert abs(f0 - 20.0) < 1.0
    T = robot.tcp_pose()
    goal = T.copy()
    goal[0, 3] += 40.0  # the body top rises 4 mm over this path
    recorder.samples.clear()
    robot.move_linear(goal, 20.0, 200.0, hold_force=ForceHold(target_n=20.0, tolerance_n=1.0))
    forces = np.array([s[2] for s in recorder.samples])
    assert len(forces) > 500  # the monitor ticked at the RTDE rate through the 2 s move
    assert np.percentile(np.abs(forces - 20.0), 95) < 2.0
    assert abs(float(np.linalg.norm(robot.contact_force_n())) - 20.0) < 1.0
    # the same path without the hold: the force leaves the band (what the hold corrects)
    robot.move_linear(T, 20.0, 200.0, hold_force=ForceHold(target_n=20.0, tolerance_n=1.0))
    robot.move_linear(goal, 20.0, 200.0)
    assert float(np.linalg.norm(robot.contact_force_n())) > 25.0


def test_force_watchdog_stops_the_arm_within_a_control_cycle(fresh) -> None:
    fake, robot, scope = fresh
    robot.watchdogs.monitors = [ForceLimit("force_limit", ForceLimitParams(max_force_n=45.0))]
    reactions, cycles = [], []
    for k in range(3):
        scope.enter(CancelToken())
        start = probe_down_pose(np.array([START[0], 0.0, START[2]]))
        robot.move_linear(start, 100.0, 1000.0)
        goal = probe_down_pose(np.array([START[0] + 100.0, 0.0, START[2]]))
        threading.Timer(0.25, lambda: fake.request(op="fault", kind="force_spike", duration_s=0.2, force_n=80.0)).start()
        with pytest.raises(Cancelled) as err:
            robot.move_linear(goal, 50.0, 500.0)
        assert err.value.reason.kind == "watchdog"
        assert err.value.reason.monitor == "force_limit"
        record = robot.reactions[-1]
        time.sleep(0.05)  # the main thread raises on the cancel while the monitor thread still sends the stop
        stops = [e for e in fake.events(record.trip_mono - 1.0) if e["kind"] == "stop_received" and e["t"] >= record.trip_mono]
        assert stops, f"the controller never saw the watchdog's stop: {record}"
        # cycles from the one whose state tripped the watchdog to the one that processed the stop
        tripping_cycle = round(record.trip_timestamp / DT) - 1
        cycles.append(stops[0]["detail"]["tick"] - tripping_cycle)
        reactions.append(stops[0]["t"] - record.trip_mono)
        time.sleep(0.05)
        status = fake.status()
        time.sleep(0.2)  # let the spike end before the next round
        assert np.linalg.norm(status["velocity_mm_s"]) < 1e-6
        assert status["tcp_pose_mm"][0][3] < START[0] + 30.0
    print(f"watchdog: tripping cycle -> stop processed in {cycles} cycles; client saw the trip -> stop processed "
          f"{[round(r * 1e3, 2) for r in reactions]} ms")
    # the design: the stop lands in the next control cycle (2 ms at 500 Hz); the benchmark
    # (benchmarks/ur5e_watchdog_reaction.py) measures 20 trials on a quiet machine, this test
    # on a shared CI box allows a late cycle in one of the three
    assert sorted(cycles)[1] == 1
    assert max(cycles) <= 3


def test_protective_stop_is_reported_and_unlocked(fake_factory) -> None:
    fake = fake_factory("--profile", "ideal", "--surface", "plane", "--start-mm", *map(str, START))
    scope = CancelScope()
    robot = connect(fake, scope, [])
    try:
        threading.Timer(0.2, lambda: fake.request(op="fault", kind="protective_stop")).start()
        with pytest.raises(ProtectiveStop):
            robot.move_linear(probe_down_pose(np.array([600.0, 0.0, 160.0])), 50.0, 500.0)
        status = robot.safety_status()
        assert status.protective_stop and not status.normal
        assert "protective" in status.detail
        with pytest.raises(ProtectiveStop):  # motion is refused while latched
            robot.move_linear(probe_down_pose(np.array(START)), 50.0, 500.0)
        assert robot.unlock_protective_stop()
        assert robot.safety_status().normal
        robot.move_linear(probe_down_pose(np.array(START)), 100.0, 500.0)
        assert np.linalg.norm(robot.tcp_pose()[:3, 3] - np.array(START)) < 0.01
    finally:
        robot.close()


def test_dropped_connection_ends_in_a_clean_error_and_the_controller_stops(fake_factory) -> None:
    fake = fake_factory("--profile", "ideal", "--surface", "plane", "--start-mm", *map(str, START))
    scope = CancelScope()
    robot = connect(fake, scope, [], controller_watchdog_hz=10.0)  # this test is about that watchdog
    try:
        threading.Timer(0.3, lambda: fake.request(op="fault", kind="drop")).start()
        t0 = time.monotonic()
        with pytest.raises(RobotConnectionError, match="lost the connection"):
            robot.move_linear(probe_down_pose(np.array([650.0, 0.0, 160.0])), 50.0, 500.0)
        assert time.monotonic() - t0 < 2.0
        assert not robot.safety_status().normal
        with pytest.raises(RobotConnectionError):  # no reconnect policy: later calls fail too
            robot.tcp_pose()
        time.sleep(0.3)
        # the controller-side RTDE watchdog (10 Hz) stopped the program and the arm
        kinds = [e["kind"] for e in fake.events()]
        assert "rtde_watchdog" in kinds
        status = fake.status()
        assert np.linalg.norm(status["velocity_mm_s"]) < 1e-6
        assert status["tcp_pose_mm"][0][3] < 560.0
    finally:
        robot.close()


def test_reconnect_policy_recovers_from_a_short_drop(fake_factory) -> None:
    fake = fake_factory("--profile", "ideal", "--surface", "plane", "--start-mm", *map(str, START))
    scope = CancelScope()
    robot = connect(fake, scope, [], reconnect=ReconnectPolicy(attempts=2, backoff_s=0.5))
    try:
        fake.request(op="fault", kind="drop", duration_s=0.5)
        time.sleep(0.2)
        goal = probe_down_pose(np.array([520.0, 0.0, 170.0]))
        robot.move_linear(goal, 100.0, 500.0)  # the call reconnects first
        assert np.linalg.norm(robot.tcp_pose()[:3, 3] - goal[:3, 3]) < 0.01
    finally:
        robot.close()


@pytest.mark.slow
def test_the_fake_serves_the_twins_phantom(fake_factory) -> None:
    """``--surface twin``: contact happens on the sim backend's placed phantom for the same seed."""
    from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig

    fake = fake_factory("--profile", "ideal", "--seed", "3")
    sim = make_sim_rig(SimSettings(profile="ideal", seed=3), CancelScope(), None)
    sim.robot.zero_force_sensor()
    assert sim.robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 30.0, 5.0, 450.0)
    z_sim = sim.robot.tcp_pose()[2, 3]  # where the sim backend's own robot touches
    scope = CancelScope()
    robot = connect(fake, scope, [])
    try:
        T = robot.tcp_pose()
        assert np.allclose(T[:3, 3], SimSettings().start_position_mm, atol=1e-6)
        robot.zero_force_sensor()
        assert robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 30.0, 5.0, 450.0)
        p = robot.tcp_pose()[:3, 3]
        assert float(sim.truth.surface_z_mm(p[0], p[1])) - p[2] > 0.5  # on the phantom, pressed in
        # the same contact over RTDE, give or take the client's detection lag and braking
        assert abs(p[2] - z_sim) < 0.6
    finally:
        robot.close()
