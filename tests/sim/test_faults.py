"""Fault specs, the CLI's KIND@STATE form, the schedule, and each fault's effect on the rig."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from liverfsm.drivers.sim.faults import FaultSchedule, FaultSpec, parse_fault


@pytest.mark.parametrize(
    ("text", "kind", "state", "at_s", "magnitude"),
    [
        ("force_spike@Contact", "force_spike", "Contact", 0.0, None),
        ("frame_freeze@Acquire+2.5", "frame_freeze", "Acquire", 2.5, None),
        ("force_spike@Image=60", "force_spike", "Image", 0.0, 60.0),
        ("frame_dropout@HVSearch+1=0.5", "frame_dropout", "HVSearch", 1.0, 0.5),
        ("protective_stop", "protective_stop", None, 0.0, None),
        ("no_body@*", "no_body", None, 0.0, None),
        ("  no_body@Locate  ", "no_body", "Locate", 0.0, None),
    ],
)
def test_parse_fault_accepts_the_cli_forms(text, kind, state, at_s, magnitude):
    f = parse_fault(text)
    assert (f.kind, f.state, f.at_s, f.magnitude) == (kind, state, at_s, magnitude)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "expected KIND"),
        ("force_spike@", "expected KIND"),
        ("spike@Contact", "unknown kind 'spike'"),
        ("force_spike@Contact+x", "expected KIND"),
        ("force_spike@Contact=-5", "expected KIND"),
        ("force_spike@Contact=0", "greater than 0"),
        ("protective_stop@Contact=3", "takes no magnitude"),
        ("force_spike@@Contact", "expected KIND"),
    ],
)
def test_parse_fault_rejects_bad_input_with_one_line(text, message):
    with pytest.raises(ValueError, match=message) as exc:
        parse_fault(text)
    assert "\n" not in str(exc.value)


def test_fault_spec_is_strict():
    with pytest.raises(ValidationError):
        FaultSpec(kind="earthquake")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        FaultSpec(kind="force_spike", when="now")  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        FaultSpec(kind="force_spike", at_s=-1.0)
    assert FaultSpec(kind="force_spike").spike_n() == 80.0


def test_schedule_fires_in_its_state_after_the_delay():
    s = FaultSchedule(
        [
            FaultSpec(kind="force_spike", state="Contact", at_s=1.0),
            FaultSpec(kind="frame_freeze", state="Acquire", magnitude=2.0),
            FaultSpec(kind="no_body"),
            FaultSpec(kind="protective_stop", state="Contact"),
        ]
    )
    assert s.robot_faults
    assert s.active("force_spike", 5.0) is None  # no state entered yet
    s.enter("Contact", 10.0)
    assert s.active("force_spike", 10.5) is None
    assert s.active("force_spike", 11.0) is not None
    assert s.active("frame_freeze", 11.0) is None
    assert s.active("no_body", 0.0) is not None  # whole-run faults need no state
    assert s.fire_once("protective_stop", 10.0) is not None
    assert s.fire_once("protective_stop", 10.1) is None  # a latch fires once per entry
    s.enter("Acquire", 20.0)
    assert s.active("force_spike", 21.0) is None  # left its state
    assert s.active("frame_freeze", 21.9) is not None
    assert s.active("frame_freeze", 22.0) is None  # lasted its magnitude (2 s)
    s.enter("Contact", 30.0)
    assert s.fire_once("protective_stop", 30.0) is not None  # a new entry fires again
    assert not FaultSchedule([FaultSpec(kind="no_body")]).robot_faults


# -- each fault on the rig ------------------------------------------------------------------

from liverfsm.cancel import Cancelled, CancelScope, CancelToken  # noqa: E402
from liverfsm.drivers.base import ForceHold, ProtectiveStop  # noqa: E402
from liverfsm.drivers.monitors import (  # noqa: E402
    BlackFrames,
    BlackFramesParams,
    ForceLimit,
    ForceLimitParams,
    FrameStall,
    FrameStallParams,
)
from liverfsm.drivers.sim.backend import SimRig, SimSettings, make_sim_rig  # noqa: E402
from liverfsm.drivers.sim.phantom import PhantomSpec  # noqa: E402
from liverfsm.geometry import apply, probe_down_pose  # noqa: E402
from liverfsm.watchdog import Watchdogs  # noqa: E402

COARSE = PhantomSpec(ct_spacing_mm=2.0)


def rig_with(faults: list[str], monitors=None, **settings) -> tuple[SimRig, Watchdogs]:
    scope = CancelScope()
    dogs = Watchdogs(monitors if monitors is not None else [], scope)
    rig = make_sim_rig(SimSettings(seed=0, phantom=COARSE, faults=faults, **settings), scope, dogs)
    return rig, dogs


def in_contact(rig: SimRig) -> None:
    """Probe pressed on the body over the liver, then a few frames."""
    c = apply(rig.world.T_base_from_phantom, rig.world.phantom.confluence_mm)
    rig.robot.move_linear(probe_down_pose(np.array([c[0], c[1], 260.0])), 50.0, 200.0)
    rig.robot.zero_force_sensor()
    assert rig.robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 10.0, 1.0, 200.0)
    T = rig.robot.tcp_pose()
    T[2, 3] -= 8.0  # press in ~15 N
    rig.robot.move_linear(T, 5.0, 100.0)


def test_force_spike_trips_the_force_limit_only_in_its_state():
    limit = ForceLimit("force_limit", ForceLimitParams(max_force_n=45.0))
    rig, dogs = rig_with(["force_spike@Contact+0.5"], monitors=[limit])
    robot = rig.robot
    rig.set_active_state("Approach")
    robot.zero_force_sensor()
    robot.move_linear(probe_down_pose(robot.tcp_pose()[:3, 3] + [20.0, 0, 0]), 20.0, 100.0)
    assert not dogs.trips
    rig.set_active_state("Contact")
    t_enter = rig.clock.now()
    with pytest.raises(Cancelled) as exc:
        robot.move_linear(probe_down_pose(robot.tcp_pose()[:3, 3] + [40.0, 0, 0]), 20.0, 100.0)
    assert exc.value.reason.monitor == "force_limit"
    trip = dogs.trips[0]
    assert trip.value == pytest.approx(80.0, abs=3.0)  # the spike as the sensor reads it
    assert t_enter + 0.5 <= trip.t_s <= t_enter + 0.5 + 0.0021  # on the first tick it fires
    assert robot.arm.contact_force_n() == 0.0  # in the air: the body never pushed
    # leaving the state removes it
    rig.set_active_state("Retract")
    rig.robot.scope.enter(CancelToken())  # the engine's fresh token for the next state
    robot.move_linear(probe_down_pose(robot.tcp_pose()[:3, 3] + [0, 0, 10.0]), 20.0, 100.0)
    assert np.linalg.norm(robot.contact_force_n()) < 5.0


TICK_S = 0.002  # the twin's control period (ArmParams.tick_s)


def test_a_force_spike_during_a_computation_trips_within_a_control_period_of_its_onset():
    """The controller runs while a state computes (``clock.account``: a registration, a surface fit):
    the arm holds the probe pressed on the body, the watchdogs sample every tick, and a spike
    0.5 s into a 2 s computation trips the force limit within one control period of its onset.
    The clock stops at the trip: the rest of the computation's time never passes."""
    limit = ForceLimit("force_limit", ForceLimitParams(max_force_n=35.0))  # the liver mission's
    rig, dogs = rig_with(["force_spike@Register+0.5"], monitors=[limit])
    c = apply(rig.world.T_base_from_phantom, rig.world.phantom.confluence_mm)
    rig.robot.move_linear(probe_down_pose(np.array([c[0], c[1], 260.0])), 50.0, 200.0)
    rig.robot.zero_force_sensor()
    assert rig.robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 10.0, 1.0, 200.0)
    rig.robot.move_linear(rig.robot.tcp_pose(), 10.0, 100.0, hold_force=ForceHold(target_n=20.0))
    samples: list[tuple[float, float]] = []
    dogs.listen(lambda s: samples.append((s.t_s, float(np.linalg.norm(s.force_n)))))
    held = rig.robot.tcp_pose()
    rig.set_active_state("Register")
    onset_s = rig.clock.now() + 0.5
    with pytest.raises(Cancelled) as exc:
        rig.clock.account(2.0)
    assert exc.value.reason.monitor == "force_limit"
    trip = dogs.trips[0]
    assert 0.0 <= trip.t_s - onset_s <= TICK_S + 1e-9, (trip.t_s, onset_s)
    assert trip.value > 80.0  # the spike on top of the probe's own press
    assert rig.clock.now() == pytest.approx(trip.t_s, abs=1e-9)
    with pytest.raises(Cancelled):  # the cancelled state's next computation passes no time, ticks nothing
        rig.clock.account(1.0)
    assert rig.clock.now() == pytest.approx(trip.t_s, abs=1e-9) and len(dogs.trips) == 1
    # before the spike: a sample of the pressed body on every tick, at the pose the arm holds
    before = [f for t, f in samples if t < onset_s]
    assert abs(len(before) - 0.5 / TICK_S) <= 1
    assert min(before) > 15.0 and max(before) < 25.0  # the 20 N press held
    np.testing.assert_allclose(rig.robot.tcp_pose(), held)


def test_a_protective_stop_during_a_computation_stops_the_computing_state():
    rig, _ = rig_with(["protective_stop@Register+0.3"])
    rig.set_active_state("Register")
    t0 = rig.clock.now()
    with pytest.raises(ProtectiveStop, match="injected"):
        rig.clock.account(1.0)
    assert 0.3 <= rig.clock.now() - t0 <= 0.3 + TICK_S + 1e-9


def test_force_spike_magnitude_is_configurable():
    rig, dogs = rig_with(["force_spike@Contact=30"], monitors=[ForceLimit("force_limit", ForceLimitParams())])
    rig.robot.zero_force_sensor()
    rig.set_active_state("Contact")
    rig.robot.settle(0.1)
    assert not dogs.trips  # 30 N < the 45 N limit
    assert rig.robot.contact_force_n()[2] == pytest.approx(30.0, abs=2.0)


def test_protective_stop_fault_stops_motion_until_unlocked():
    rig, _ = rig_with(["protective_stop@Scan+0.2"])
    robot = rig.robot
    rig.set_active_state("Scan")
    start = robot.tcp_pose()
    with pytest.raises(ProtectiveStop, match="injected"):
        robot.move_linear(probe_down_pose(start[:3, 3] + [50.0, 0, 0]), 20.0, 100.0)
    assert robot.safety_status().protective_stop
    moved = robot.tcp_pose()[0, 3] - start[0, 3]
    assert moved == pytest.approx(20.0 * 0.2 - 0.5 * 20.0**2 / 100.0, abs=0.1)  # 0.2 s into the move
    with pytest.raises(ProtectiveStop):
        robot.move_linear(start, 20.0, 100.0)
    assert robot.unlock_protective_stop() and robot.safety_status().normal
    robot.move_linear(start, 20.0, 100.0)  # once per entry: the same state does not fire again
    np.testing.assert_allclose(robot.tcp_pose(), start)


def test_frame_freeze_trips_the_stall_monitor_or_times_out():
    stall = FrameStall("frame_stall", FrameStallParams(max_age_s=0.5))
    rig, dogs = rig_with(["frame_freeze@Acquire+1"], monitors=[stall])
    in_contact(rig)
    rig.set_active_state("Acquire")
    t = None
    for _ in range(15):  # 0.75 s of frames at 20 Hz: still live
        t = rig.probe.frame(newer_than_s=t).t_s
    with pytest.raises(Cancelled) as exc:
        for _ in range(100):
            t = rig.probe.frame(newer_than_s=t).t_s
    assert exc.value.reason.monitor == "frame_stall"
    assert dogs.trips[0].value == pytest.approx(0.55, abs=0.06)
    # without a stall monitor, a read gives up after the probe's max wait
    rig2, _ = rig_with(["frame_freeze@Acquire"], probe_max_wait_s=2.0)
    rig2.set_active_state("Acquire")
    t0 = rig2.clock.now()
    with pytest.raises(TimeoutError, match="frozen"):
        rig2.probe.frame()
    assert rig2.clock.now() - t0 == pytest.approx(2.0, abs=0.06)


def test_frame_freeze_with_a_duration_recovers():
    rig, _ = rig_with(["frame_freeze@Acquire=0.5"])
    in_contact(rig)
    first = rig.probe.frame()
    rig.set_active_state("Acquire")
    again = rig.probe.frame()  # frozen: the stale frame
    assert again.t_s == first.t_s
    fresh = rig.probe.frame(newer_than_s=first.t_s)  # waits out the freeze
    assert fresh.t_s >= first.t_s + 0.5 and fresh.image.mean() > 20.0


def test_frame_dropout_delivers_black_frames_and_trips_black_frames():
    black = BlackFrames("black_frames", BlackFramesParams(min_mean_intensity=3.0, frames=5))
    rig, dogs = rig_with(["frame_dropout@Acquire"], monitors=[black])
    in_contact(rig)
    good = rig.probe.frame()
    assert good.image.mean() > 20.0
    rig.set_active_state("Acquire")
    t = good.t_s
    frames = []
    with pytest.raises(Cancelled) as exc:
        for _ in range(20):
            f = rig.probe.frame(newer_than_s=t)
            frames.append(f)
            t = f.t_s
    assert exc.value.reason.monitor == "black_frames"
    assert len(frames) == 4 and all(f.image.max() == 0 for f in frames)  # the 5th tripped


def test_no_body_shows_an_empty_table():
    rig, _ = rig_with(["no_body@Locate"])
    robot = rig.robot
    c = rig.world.T_base_from_phantom[:3, 3]
    robot.move_linear(probe_down_pose(np.array([c[0], c[1], 330.0])), 50.0, 200.0)

    def body_fraction(rgb: np.ndarray) -> float:
        r, g, b = (rgb[..., k].astype(int) for k in range(3))
        return float(np.mean((r > g + 15) & (g > b + 5)))  # orange-brown, not grey

    rig.set_active_state("Approach")
    with_body = rig.camera.capture()
    rig.set_active_state("Locate")
    empty = rig.camera.capture()
    assert body_fraction(with_body.rgb) > 0.15 and body_fraction(empty.rgb) < 0.01
    # the nearest surface is the table (330 + 111 mm below the camera), not the body's top (170 mm up)
    d_body = np.percentile(with_body.depth_mm[with_body.depth_mm > 0], 5)
    d_empty = np.percentile(empty.depth_mm[empty.depth_mm > 0], 5)
    assert d_empty == pytest.approx(441.0, abs=15.0) and d_empty - d_body > 120.0


def test_one_fault_model_serves_the_twin_and_the_fake_controller():
    from liverfsm.drivers.sim.backend import SimSettings
    from liverfsm.drivers.sim.fake_ur import FakeURParams

    spike = FaultSpec.model_validate({"kind": "force_spike", "state": "Contact", "magnitude": 60})
    assert (spike.force_n, spike.magnitude, spike.spike_n()) == (60, 60, 60)
    freeze = parse_fault("frame_freeze@Acquire=2")
    assert (freeze.duration_s, freeze.magnitude) == (2.0, 2.0)
    with pytest.raises(ValidationError, match="the fake UR controller's"):
        SimSettings(faults=[{"kind": "drop", "at_s": 1.0}])
    with pytest.raises(ValidationError, match="'during' is the fake UR controller's"):
        SimSettings(faults=[{"kind": "force_spike", "during": "servo"}])
    with pytest.raises(ValidationError, match="knows no mission states"):
        FakeURParams(host="127.0.0.9", faults=[{"kind": "force_spike", "state": "Contact"}])
    with pytest.raises(ValidationError, match="the twin's"):
        FakeURParams(host="127.0.0.9", faults=[{"kind": "no_body"}])
    assert FakeURParams(host="127.0.0.9", faults=[{"kind": "drop", "duration_s": 0.5}]).faults[0].duration_s == 0.5
