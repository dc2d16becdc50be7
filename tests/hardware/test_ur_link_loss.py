"""F16: a lost UR link during a force-held move, on the real ur_rtde client against the fake controller.

The mission-level test (every liver state, ten times each) is test_hil_link_loss.py (slow);
these are the same class of fault at the driver, fast enough for every CI run: a drop in the
middle of a servoL stream, a drop as the stream's servoStop goes out (the 300 s hang of
F16: ur_rtde waited for the "done" of a controller that was gone), and a link that goes
silent with its sockets open (a pulled cable). Each must raise within a few control cycles
(the silent one within the no-state limit), and the safe state must then report that it
has no arm instead of waiting on it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from liverfsm.cancel import CancelScope
from liverfsm.clock import WallClock
from liverfsm.context import Context
from liverfsm.drivers.base import Calibration, ForceHold, Rig
from liverfsm.drivers.ur5e import RobotConnectionError, UR5eRobot, UR5eSettings
from liverfsm.geometry import probe_down_pose
from liverfsm.record import RunRecorder, Summary
from liverfsm.states.safe_retract import ArmUnreachable, SafeRetract, SafeRetractParams
from liverfsm.watchdog import Watchdogs

from .conftest import FakeUR, start_fake, stop_fake

HARD_TIMEOUT_S = 120.0  # read by conftest's hard_timeout
START = (500.0, 0.0, 124.0)  # 4 mm above the body top: contact within a quarter second
HOLD = ForceHold(target_n=20.0, tolerance_n=1.0)
DT = 0.002  # the fake's control cycle (500 Hz)
STATE_TIMEOUT_S = 0.25  # the client's no-state limit here: the fake (a Python process) stalls on a loaded box
DROP_S = 0.6  # each drop lasts this long, then the fake serves the next round


@pytest.fixture(scope="module")
def fake(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FakeUR]:
    fake = start_fake(
        tmp_path_factory.mktemp("ur"),
        "--profile", "ideal", "--surface", "plane", "--surface-z-mm", "120", "--surface-slope", "0.1", "--start-mm", *map(str, START),
    )
    try:
        yield fake
    finally:
        stop_fake(fake)


def pressed_robot(fake: FakeUR) -> UR5eRobot:
    """A fresh client on the fake, the probe pressed to 20 N on the body (as a state holds it)."""
    deadline = time.monotonic() + 10.0
    while "rtde" in fake.status()["connections"]:  # the last round's client is gone
        assert time.monotonic() < deadline
        time.sleep(0.05)
    fake.request(op="set_pose", T_base_from_probe=probe_down_pose(np.array(START)).tolist())
    scope = CancelScope()
    settings = UR5eSettings(host=fake.host, controller_watchdog_hz=2.0, state_timeout_s=STATE_TIMEOUT_S)
    while True:  # the fake reopens its ports DROP_S after the last round's drop
        try:
            robot = UR5eRobot(settings, scope, Watchdogs([], scope))
            robot.connect()
            break
        except RobotConnectionError:
            assert time.monotonic() < deadline
            time.sleep(0.1)
    robot.zero_force_sensor()
    assert robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 20.0, 3.0, 100.0)
    robot.move_linear(robot.tcp_pose(), 10.0, 100.0, hold_force=HOLD)
    return robot


def fault_time(fake: FakeUR, since: float) -> float:
    faults = [e for e in fake.events(since) if e["kind"] == "fault"]
    assert len(faults) == 1, faults
    return faults[0]["t"]


def safe_state_on(robot: UR5eRobot, run_dir: Path) -> tuple[float, dict, list[dict]]:
    """Run the real SafeRetract on the robot: (seconds it took, summary.json, events.jsonl)."""
    recorder = RunRecorder(run_dir, Summary(mission="f16"), record=False)
    rig = Rig(robot=robot, camera=None, probe=None, clock=WallClock(), calibration=Calibration())  # type: ignore[arg-type]
    ctx = Context(WallClock(), robot.scope, recorder, rig)
    ctx.bind("SafeRetract", SafeRetract.writes)
    t0 = time.monotonic()
    with pytest.raises(ArmUnreachable, match="no arm to retract"):
        SafeRetract("SafeRetract", SafeRetractParams()).run(ctx)
    took = time.monotonic() - t0
    recorder.close()
    summary = json.loads((run_dir / "summary.json").read_text())
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    return took, summary, events


@pytest.mark.parametrize("during", ["servo", "stop"])
def test_a_drop_in_a_force_held_move_raises_within_a_few_cycles_and_the_safe_state_reports_no_arm(
    fake: FakeUR, tmp_path: Path, during: str
) -> None:
    """``servo``: mid-stream; ``stop``: the servoStop that ends the move gets no answer (F16's hang)."""
    raised, detected = [], []
    for k in range(3):
        robot = pressed_robot(fake)
        try:
            goal = robot.tcp_pose()
            goal[0, 3] += 4.0
            t_arm = time.monotonic()
            fake.request(op="fault", kind="drop", during=during, duration_s=DROP_S)
            with pytest.raises(RobotConnectionError, match="lost the connection"):
                robot.move_linear(goal, 20.0, 200.0, hold_force=HOLD)
            t_raised = time.monotonic()
            t_drop = fault_time(fake, t_arm)  # asking the fake takes a while on a busy box: after t_raised
            raised.append(t_raised - t_drop)
            detected.append(robot.lost_mono - t_drop)
            print(f"round {k}: lost ({robot.safety_status().detail}) {detected[-1] * 1e3:.1f} ms, raised {raised[-1] * 1e3:.1f} ms "
                  f"after the drop; longest monitor gap {robot.max_monitor_gap_s * 1e3:.0f} ms")
            status = robot.safety_status()
            assert status.link_lost and not status.normal
            took, summary, events = safe_state_on(robot, tmp_path / f"run{k}")
            assert took < 0.1  # it knows at once: no call waits on the arm
            assert summary["retract"] == {
                "arm_reachable": False, "retracted": False, "safety_normal": False, "detail": status.detail,
            }
            assert [e for e in events if e["kind"] == "arm_unreachable"][0]["detail"].startswith("link lost")
        finally:
            t_close = time.monotonic()
            robot.close()
            assert time.monotonic() - t_close < 5.0
    print(f"drop during {during}: detected {[round(d * 1e3, 1) for d in detected]} ms, move raised "
          f"{[round(r * 1e3, 1) for r in raised]} ms after it")
    assert max(detected) < 10 * DT or sorted(detected)[1] < 5 * DT  # a few cycles (one late round on a busy box)
    assert max(raised) < 0.25


def test_a_silent_link_is_lost_after_the_no_state_limit_and_the_controller_stops_the_arm(fake: FakeUR) -> None:
    """Nothing arrives and nothing is read, the sockets stay open: only the missing states tell."""
    robot = pressed_robot(fake)
    try:
        goal = robot.tcp_pose()
        goal[0, 3] += 8.0
        t_arm = time.monotonic()
        fake.request(op="fault", kind="silence", during="servo", duration_s=2.0)
        with pytest.raises(RobotConnectionError, match="no controller state"):
            robot.move_linear(goal, 20.0, 200.0, hold_force=HOLD)
        t_raised = time.monotonic()
        t_fault = fault_time(fake, t_arm)
        late = t_raised - t_fault
        print(f"silent link: the move raised {late * 1e3:.0f} ms after the link went quiet (limit {STATE_TIMEOUT_S * 1e3:.0f} ms)")
        assert STATE_TIMEOUT_S - 2 * DT <= late < STATE_TIMEOUT_S + 0.25  # the last state left a cycle before the fault
        assert robot.safety_status().link_lost
        time.sleep(0.6)
        # the controller-side RTDE watchdog (2 Hz here) saw no kicks and stopped the program and the arm
        assert any(e["kind"] == "rtde_watchdog" for e in fake.events(t_fault))
        assert np.linalg.norm(fake.status()["velocity_mm_s"]) < 1e-6
    finally:
        robot.close()


def test_the_sim_ur_fault_grammar_arms_a_fault_for_a_servo_stream_or_a_stop() -> None:
    import argparse

    from liverfsm.drivers.sim.fake_ur_cli import parse_fault

    assert parse_fault("drop@12.5/servo").model_dump() == {
        "kind": "drop", "state": None, "at_s": 12.5, "duration_s": None, "force_n": None, "slip_mm": None, "during": "servo"
    }
    assert parse_fault("force_spike@1:0.2").spike_n() == 80.0 and parse_fault("force_spike@1:0.2:60").spike_n() == 60.0
    assert parse_fault("drop@0:1.5/stop").model_dump()["duration_s"] == 1.5
    assert parse_fault("silence@5:2").model_dump()["during"] is None
    for bad in ("drop@3/walk", "drop@x", "cut@1", "no_body@1"):  # no_body: the twin's, not the controller's
        with pytest.raises(argparse.ArgumentTypeError, match="DURING in servo, stop"):
            parse_fault(bad)
