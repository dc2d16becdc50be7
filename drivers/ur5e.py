"""The UR5e through ur_rtde: :class:`liverfsm.drivers.base.Robot` on a real (or fake) controller.

Only the receive and control interfaces are used. ``RTDEIOInterface`` is left out on
purpose: it never reads its socket, so it cannot notice a dropped link, and its destructor
then writes an RTDE pause into the dead socket and ends the whole process (an exception
thrown from a C++ destructor); nothing here needs the digital outputs it offers.

Units convert only here: the rest of liverfsm speaks millimetres and 4x4 poses, ur_rtde
speaks metres and rotation vectors. The TCP is the probe tip (``set_tcp`` from the
calibration's ``T_flange_from_probe`` after every program start).

Safety comes first in the design:

* ur_rtde's constructors hold the GIL and hang forever on a peer that accepts and never
  answers, so :func:`probe_controller` checks within a timeout that the dashboard greets and
  the RTDE port answers a protocol request before any interface is built.
* A monitor thread runs at the RTDE rate: it hands a :class:`RobotTick` to the watchdogs on
  every new controller state and, on a trip, stops the arm from that thread at once (one
  command lock serialises it with the motion calls, so a stop never interleaves with a move
  on the socket). It also kicks the controller-side RTDE watchdog, so a lost link stops the
  arm on the controller even though the client can no longer say so.
* Motions never block inside ur_rtde: moves are asynchronous ``moveL`` polled at the RTDE
  rate, contact search is ``speedL`` plus a force threshold, force hold is a ``servoL``
  stream with an admittance correction. Each poll checks the cancel scope, the safety
  status and the connection, so a state's work stops within a control cycle.
* No call into the control interface can block a thread past its bound: each runs on the
  link's :class:`~liverfsm.drivers.bounded_call.BoundedCaller` (ur_rtde waits up to 300 s
  for a "done" that a dropped controller never sends, and reconnects inside a call). A
  lost link is seen by the monitor thread within a few control cycles (a closed socket,
  or no new state for ``state_timeout_s``); it wakes any call waiting on the link, so the
  state's work raises :class:`RobotConnectionError` and the mission goes to its safe
  state, which finds ``SafetyStatus.link_lost`` and reports that it has no arm to move.
  The receive interface's getters only read ur_rtde's last received state and are called
  directly.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.cancel import CancelReason, CancelScope, Cancelled
from liverfsm.clock import Clock, WallClock
from liverfsm.drivers.base import Calibration, ForceHold, ProtectiveStop, RobotTick, SafetyStatus
from liverfsm.drivers.bounded_call import BoundedCaller, CallTimeout
from liverfsm.drivers.safety import SAFETY_CAPS
from liverfsm.drivers.sim.trajectory import linear_path_length_mm, linear_profile, trapezoid_duration_s
from liverfsm.geometry import T_from_ur_pose, checked_pose, rotvec_from_matrix, ur_pose_from_T
from liverfsm.watchdog import Trip, Watchdogs

log = logging.getLogger(__name__)

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
SAFETY_BIT_PROTECTIVE = 2
SAFETY_BITS_EMERGENCY = (5, 6, 7)


class RobotConnectionError(RuntimeError):
    """The controller cannot be reached, stopped answering, or the link was lost."""


class ReconnectPolicy(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    attempts: int = Field(0, ge=0, description="reconnects tried at the next robot call after a lost link (0: none)")
    backoff_s: float = Field(1.0, ge=0, description="wait before each reconnect attempt")


class UR5eSettings(BaseModel):
    """How to reach and drive the arm; speeds are caps, a state asks for less."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    host: str = Field(..., description="controller address (from the mission's drivers.robot.host)")
    connect_timeout_s: float = Field(2.0, gt=0, description="each port must answer within this")
    rtde_frequency_hz: float = Field(500.0, gt=0, le=500, description="RTDE output rate (e-Series: 500 Hz)")
    max_speed_mm_s: float = Field(250.0, gt=0, description="fastest TCP speed a move may ask for")
    max_accel_mm_s2: float = Field(1500.0, gt=0, description="largest TCP acceleration a move may ask for")
    stop_decel_mm_s2: float = Field(3000.0, gt=0, description="deceleration of stop() and of a watchdog stop")
    contact_accel_mm_s2: float = Field(100.0, gt=0, description="acceleration of move_until_contact")
    move_timeout_margin_s: float = Field(3.0, gt=0, description="a move may overrun its planned duration by this")
    goal_tolerance_mm: float = Field(0.5, gt=0, description="a finished move must end this close to its goal")
    controller_watchdog_hz: float | None = Field(
        10.0, gt=0, description="controller stops the program when not kicked at this rate (None: off)"
    )
    monitor_poll_s: float = Field(
        0.0002, gt=0, le=0.002, description="how often the monitor thread looks for a new controller state"
    )
    force_filter_s: float = Field(0.01, gt=0, description="low-pass time constant of the contact detector")
    in_contact_n: float = Field(2.0, gt=0, description="force norm above which a tick counts as in contact")
    admittance_period_ticks: int = Field(5, ge=1, description="force hold: one admittance update per this many ticks")
    hold_settle_s: float = Field(1.0, ge=0, description="force hold: longest correction at the goal")
    command_timeout_s: float = Field(
        0.5, gt=0, description="a control command must return within this (real-time ones take microseconds); past it the link is lost"
    )
    script_start_timeout_s: float = Field(6.0, gt=0, description="re-uploading the control script must finish within this")
    state_timeout_s: float | None = Field(
        0.1, gt=0, description="no new controller state for this long: the link is lost (None: only a closed socket counts)"
    )
    disconnect_timeout_s: float = Field(2.0, gt=0, description="each interface's disconnect (about 0.5 s) must return within this")
    reconnect: ReconnectPolicy = Field(default_factory=ReconnectPolicy)


def probe_controller(host: str, timeout_s: float) -> None:
    """Check within ``timeout_s`` per port that a UR controller answers at ``host``.

    The dashboard must greet, the RTDE port must answer a protocol-version request and the
    script port must accept. Raises :class:`RobotConnectionError` with what failed; this is
    what keeps ur_rtde's constructors from hanging on a silent peer.
    """
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as s:
            s.settimeout(timeout_s)
            greeting = s.recv(256)
            if not greeting:
                raise RobotConnectionError(f"dashboard server at {host}:{DASHBOARD_PORT} closed without a greeting")
        with socket.create_connection((host, RTDE_PORT), timeout=timeout_s) as s:
            s.settimeout(timeout_s)
            s.sendall(struct.pack(">HBH", 5, ord("V"), 2))
            reply = b""
            while len(reply) < 4:
                chunk = s.recv(16)
                if not chunk:
                    raise RobotConnectionError(f"RTDE server at {host}:{RTDE_PORT} closed during the handshake")
                reply += chunk
            if reply[2] != ord("V") or reply[3] != 1:
                raise RobotConnectionError(f"RTDE server at {host}:{RTDE_PORT} refused protocol version 2")
        with socket.create_connection((host, SCRIPT_PORT), timeout=timeout_s):
            pass
    except RobotConnectionError:
        raise
    except socket.timeout:
        raise RobotConnectionError(f"UR controller at {host} did not answer within {timeout_s:g} s") from None
    except OSError as e:
        raise RobotConnectionError(f"UR controller at {host} is not reachable: {e.strerror or e}") from None


@dataclass(slots=True)
class _State:
    """The newest controller state the monitor thread saw (replaced whole, never mutated)."""

    t_mono: float
    timestamp: float
    T: np.ndarray
    force: np.ndarray  # (3,) N, base frame, zeroed on the controller
    speed_mm_s: float
    safety_bits: int


@dataclass
class ReactionRecord:
    """One watchdog stop: when the trip was seen and when the stop command went out (monotonic)."""

    trip: Trip
    trip_mono: float
    trip_timestamp: float = float("nan")  # the controller's timestamp of the state that tripped
    stop_sent_mono: float = float("nan")
    stop_done_mono: float = float("nan")


@dataclass
class _Deadline:
    """A time limit on the controller's clock (its RTDE timestamps), with a wall-clock backstop.

    On a real controller the two clocks run together. A simulated controller on a busy
    machine runs slower than the wall clock, and a move then takes longer in wall time
    without being late; the wall backstop (``wall_factor`` times the limit) still ends a
    wait on a controller whose clock stopped.
    """

    start_timestamp: float
    start_mono: float
    seconds: float
    wall_factor: float = 4.0

    def expired(self, state: _State) -> bool:
        return (
            state.timestamp - self.start_timestamp > self.seconds
            or time.monotonic() - self.start_mono > self.wall_factor * self.seconds
        )

    def elapsed_s(self, state: _State) -> float:
        """Controller seconds since the start."""
        return state.timestamp - self.start_timestamp


@dataclass
class _Link:
    receive: Any  # rtde_receive.RTDEReceiveInterface (ur_rtde ships no type information)
    control: Any  # rtde_control.RTDEControlInterface
    calls: BoundedCaller  # every control-interface call runs here, bounded


class UR5eRobot:
    """:class:`liverfsm.drivers.base.Robot` on ur_rtde (receive, control and IO interfaces)."""

    def __init__(
        self,
        settings: UR5eSettings,
        scope: CancelScope,
        watchdogs: Watchdogs | None = None,
        calibration: Calibration | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.settings = settings
        self.scope = scope
        self.watchdogs = watchdogs
        self.calibration = calibration or Calibration()
        self.clock: Clock = clock or WallClock()
        self.reactions: list[ReactionRecord] = []
        self._cmd_lock = threading.Lock()
        self._link: _Link | None = None
        self._lost: str | None = None
        self._halted = False
        self._mode = "idle"  # idle | move | servo | speed
        self._state: _State | None = None
        self._state_event = threading.Event()
        self._filtered = np.zeros(3)
        self._alpha = min(1.0, (1.0 / settings.rtde_frequency_hz) / settings.force_filter_s)
        self._tick_watchdogs = True
        self._contact_trigger: tuple[np.ndarray, float] | None = None  # move_until_contact: (direction, N)
        self._contact_hit = threading.Event()
        self._stop_thread = threading.Event()
        self._thread: threading.Thread | None = None
        self._period = 1.0 / settings.rtde_frequency_hz
        self._ticks = 0
        self._reconnects_left = settings.reconnect.attempts
        self.program_restarts: list[str] = []  # why the control script was started again before a motion
        self.max_monitor_gap_s = 0.0  # longest the monitor thread went between two of its cycles
        self.max_state_gap_s = 0.0  # longest between two new controller states the monitor saw
        self.lost_mono: float | None = None  # when the link was found lost (time.monotonic)

    # -- connection -----------------------------------------------------------------------
    def connect(self) -> None:
        """Open the receive and control interfaces (after :func:`probe_controller`) and start monitoring."""
        import rtde_control
        import rtde_receive

        host = self.settings.host
        probe_controller(host, self.settings.connect_timeout_s)
        hz = self.settings.rtde_frequency_hz
        try:
            receive = rtde_receive.RTDEReceiveInterface(
                host,
                hz,
                ["timestamp", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "safety_status_bits", "runtime_state"],
            )
            control = rtde_control.RTDEControlInterface(host, hz)
        except RuntimeError as e:
            raise RobotConnectionError(f"UR controller at {host}: {e}") from None
        self._link = _Link(receive, control, BoundedCaller(f"ur5e-{host}"))
        self._lost = None
        self.lost_mono = None
        self._halted = False
        self._mode = "idle"
        self._configure_program()
        self._state = None
        self._stop_thread.clear()
        self._thread = threading.Thread(target=self._monitor, name=f"ur5e-monitor-{host}", daemon=True)
        self._thread.start()
        if not self._state_event.wait(max(1.0, 20 * self._period)):
            raise RobotConnectionError(f"UR controller at {host} sends no state")

    def _configure_program(self) -> None:
        """After every program start: the probe tip as TCP, and the controller-side link watchdog."""
        T_fp = np.asarray(self.calibration.T_flange_from_probe, dtype=float)
        with self._cmd_lock:
            if not self._control("setTcp", ur_pose_from_T(T_fp)):
                raise RobotConnectionError("the controller refused set_tcp (is the control script running?)")
            if self.settings.controller_watchdog_hz is not None:
                self._control("setWatchdog", self.settings.controller_watchdog_hz)

    def close(self) -> None:
        """Stop the arm, the control script and the monitor, then disconnect (about 0.5 s per interface)."""
        self._stop_thread.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
            log.info(
                "UR5e monitor: longest gap between cycles %.0f ms, between controller states %.0f ms",
                1000 * self.max_monitor_gap_s,
                1000 * self.max_state_gap_s,
            )
        link, self._link = self._link, None
        if link is None:
            return
        try:
            if link.control.isConnected() and self._lost is None:
                with self._cmd_lock:
                    self._control("stopL", self.settings.stop_decel_mm_s2 / 1000.0, False, link=link, timeout_s=self._stop_timeout_s())
                    self._control("stopScript", link=link)
        except (RuntimeError, RobotConnectionError) as e:
            log.warning("stopping the UR control script failed: %s", e)
        # a separate caller: the link's own may be stuck inside a call that never returns
        closer = BoundedCaller(f"ur5e-{self.settings.host}-close")
        for part in (link.control, link.receive):
            if part is link.control and link.calls.stuck is not None:
                log.warning("UR control interface left connected: %s", link.calls.stuck)
                continue  # entering it again is not safe; the stuck call keeps it alive
            if self._lost is not None:
                # let the interface's own reader notice the dead socket first (<= its 2.5 s read
                # deadline): disconnecting a socket it still thinks is open writes a pause into
                # it, and the failure then recurs in the destructor, which aborts the process
                deadline = time.monotonic() + 3.0
                while part.isConnected() and time.monotonic() < deadline:
                    time.sleep(0.01)
            try:
                closer.call(self.settings.disconnect_timeout_s, part.disconnect)
            except CallTimeout as e:
                log.warning("disconnect did not return: %s", e)
                break  # the closer is stuck too
            except RuntimeError as e:
                log.warning("disconnect failed: %s", e)
        closer.close()
        link.calls.close()

    def _require_link(self) -> _Link:
        if self._link is None:
            raise RobotConnectionError(f"not connected to the UR controller at {self.settings.host}")
        return self._link

    def _ensure_connected(self) -> _Link:
        """A call after a lost link reconnects per the policy, or raises a clear error."""
        if self._lost is not None:
            reason = self._lost
            while self._reconnects_left > 0:
                self._reconnects_left -= 1
                time.sleep(self.settings.reconnect.backoff_s)
                try:
                    self.close()
                    self.connect()
                    log.warning("reconnected to the UR controller at %s after: %s", self.settings.host, reason)
                    return self._require_link()
                except RobotConnectionError as e:
                    reason = f"{reason}; reconnect failed: {e}"
            raise RobotConnectionError(f"lost the connection to the UR controller at {self.settings.host}: {reason}")
        return self._require_link()

    @property
    def connected(self) -> bool:
        return self._link is not None and self._lost is None

    # -- the monitor thread -----------------------------------------------------------------
    def _monitor(self) -> None:
        """Wait for each new controller state, run the watchdogs on it, then publish it.

        The state is polled every ``monitor_poll_s`` (a fraction of the RTDE period) rather
        than once per period, so a new state is seen within a fraction of a cycle; and the
        watchdogs run before the state is published, so a motion thread woken by it cannot
        hold the interpreter while a stop is due. Together these put a watchdog's stop into
        the controller's next control cycle (``benchmarks/ur5e_watchdog_reaction.py``).
        """
        last_ts = -1.0
        # kick the controller's watchdog by the clock, four times per its period: counting
        # states instead stretches the kicks past the period when the state rate drops (a
        # busy machine), and the controller then stops the program under a healthy client
        hz = self.settings.controller_watchdog_hz
        kick_period = 1.0 / (4.0 * hz) if hz else None
        last_kick = time.monotonic()
        last_cycle = time.monotonic()
        poll_s = self.settings.monitor_poll_s
        expected = time.monotonic()  # when the next controller state is due
        last_new = time.monotonic()  # when the newest state arrived
        state_timeout_s = self.settings.state_timeout_s
        while not self._stop_thread.is_set():
            now = time.monotonic()
            self.max_monitor_gap_s = max(self.max_monitor_gap_s, now - last_cycle)
            last_cycle = now
            link = self._link
            if link is None:
                time.sleep(self._period)
                continue
            try:
                if self._lost is not None or not (link.receive.isConnected() and link.control.isConnected()):
                    self._mark_lost("the controller closed the RTDE connection")
                    time.sleep(self._period)
                    continue
                if kick_period is not None and now - last_kick >= kick_period and self._kick(link):
                    last_kick = time.monotonic()
                ts = link.receive.getTimestamp()
                if ts == last_ts:
                    if state_timeout_s is not None and time.monotonic() - last_new > state_timeout_s:
                        self._mark_lost(f"no controller state for {1000 * (time.monotonic() - last_new):.0f} ms")
                        continue
                    # sleep through most of the period, then look often near the state's due time
                    time.sleep(max(poll_s, expected - 2.0 * poll_s - time.monotonic()))
                    continue
                last_ts = ts
                t_new = time.monotonic()
                self.max_state_gap_s = max(self.max_state_gap_s, t_new - last_new)
                last_new = t_new
                expected = t_new + self._period
                state = _State(
                    time.monotonic(),
                    ts,
                    T_from_ur_pose(link.receive.getActualTCPPose()),
                    np.asarray(link.receive.getActualTCPForce()[:3], dtype=float),
                    1000.0 * float(np.linalg.norm(link.receive.getActualTCPSpeed()[:3])),
                    int(link.receive.getSafetyStatusBits()),
                )
            except RuntimeError as e:
                self._mark_lost(f"reading the controller state failed: {e}")
                time.sleep(self._period)
                continue
            if self.watchdogs is not None and self._tick_watchdogs:
                f = state.force
                tick = RobotTick(
                    self.clock.now(), state.T[:3, 3].copy(), f, state.speed_mm_s, float(np.linalg.norm(f)) > self.settings.in_contact_n
                )
                trip = self.watchdogs.tick(tick)
                if trip is not None:
                    self._tick_watchdogs = False  # one trip per motion; the next motion re-arms
                    if self.watchdogs.armed:
                        record = ReactionRecord(trip, state.t_mono, state.timestamp)
                        self.reactions.append(record)
                        self._halt(record)
            self._filtered += self._alpha * (state.force - self._filtered)
            trigger = self._contact_trigger
            if trigger is not None and float(self._filtered @ -trigger[0]) >= trigger[1]:
                # contact found: stop from here, as the watchdogs do, not after the motion thread wakes
                self._contact_trigger = None
                self._contact_hit.set()
                self._halt()
            self._state = state
            self._state_event.set()
            self._ticks += 1

    def _kick(self, link: _Link) -> bool:
        """Kick the controller-side watchdog unless a command holds the link (it kicks too); True when sent."""
        if not self._cmd_lock.acquire(blocking=False):
            return False
        try:
            self._control("kickWatchdog", link=link)
        except (RuntimeError, RobotConnectionError):
            return False
        finally:
            self._cmd_lock.release()
        return True

    def _mark_lost(self, reason: str) -> None:
        """The link is gone: remember why, wake every poll and every call waiting on the controller."""
        if self._lost is None:
            self._lost = reason
            self.lost_mono = time.monotonic()
            log.error("UR controller at %s: %s", self.settings.host, reason)
        link = self._link
        if link is not None:
            link.calls.abandon(f"link lost: {self._lost}")
        self._state_event.set()

    def _control(self, name: str, *args: object, link: _Link | None = None, timeout_s: float | None = None) -> object:
        """One control-interface call on the link's bounded caller; a call past its bound or failing loses the link.

        ur_rtde raises RuntimeError from a call only when its link broke (it reconnects
        inside the call and that failed), so both count as a lost link.
        """
        link = link or self._require_link()
        try:
            return link.calls.call(timeout_s or self.settings.command_timeout_s, getattr(link.control, name), *args)
        except (CallTimeout, RuntimeError) as e:
            self._mark_lost(f"{name}: {e}")
            raise RobotConnectionError(f"lost the connection to the UR controller at {self.settings.host}: {self._lost}") from None

    def _stop_timeout_s(self) -> float:
        """A blocking stop returns once the arm stands: the command's bound plus braking from the top speed."""
        return self.settings.command_timeout_s + self.settings.max_speed_mm_s / self.settings.stop_decel_mm_s2

    def _stop_quietly(self, name: str) -> None:
        """End a motion's stream in its ``finally``; a lost link is already what the motion raises."""
        with self._cmd_lock:
            if self._link is not None and self._lost is None:
                try:
                    self._control(name, self.settings.stop_decel_mm_s2 / 1000.0, timeout_s=self._stop_timeout_s())
                except RobotConnectionError:
                    pass
            self._mode = "idle"

    def _halt(self, record: ReactionRecord | None = None) -> None:
        """Stop whatever moves, from any thread; later sends of the running motion are refused."""
        link = self._link
        with self._cmd_lock:
            self._halted = True
            if record is not None:
                record.stop_sent_mono = time.monotonic()
            if link is None or self._lost is not None:
                return
            a = self.settings.stop_decel_mm_s2 / 1000.0
            try:
                if self._mode == "servo":
                    self._control("servoStop", a, link=link, timeout_s=self._stop_timeout_s())
                elif self._mode == "speed":
                    self._control("speedStop", a, link=link, timeout_s=self._stop_timeout_s())
                else:
                    self._control("stopL", a, False, link=link, timeout_s=self._stop_timeout_s())
            except RobotConnectionError:
                pass  # the link is marked lost; the controller's RTDE watchdog stops the arm
            self._mode = "idle"
            if record is not None:
                record.stop_done_mono = time.monotonic()

    # -- helpers for the motion calls -------------------------------------------------------------
    def _begin(self) -> _Link:
        link = self._ensure_connected()
        self.scope.check()
        self._raise_if_unsafe()
        self._ensure_program(link)
        self._halted = False
        self._tick_watchdogs = True
        return link

    def _send(self, mode: str, fn_name: str, *args: object) -> None:
        """One control command under the lock, unless a stop came in first."""
        link = self._require_link()
        with self._cmd_lock:
            if self._halted:
                self.scope.check()
                raise Cancelled(CancelReason(kind="operator", detail="robot stopped"))
            self._mode = mode
            ok = self._control(fn_name, *args, link=link)
        if not ok:
            self._raise_if_unsafe()
            self._poll_raw()  # a refusal from a controller that just went: let the monitor see it first
            self._check_link()
            raise RobotConnectionError(f"the controller refused {fn_name} (control script not running?)")

    def _ensure_program(self, link: _Link) -> None:
        """Start the control script again if the controller stopped it while the arm stood still.

        The controller's RTDE watchdog stops the program when the client misses its kicks:
        this process's monitor thread can starve for a moment while a state computes (a
        registration on two busy cores). The arm was already still, so the next motion
        uploads the script again (and restores the TCP) instead of failing; a stop during a
        motion still fails that motion, and a protective stop is never cleared here.
        """
        if link.control.isProgramRunning():
            return
        reason = "the control script was not running before a motion (the controller's RTDE watchdog?)"
        log.warning("UR controller at %s: %s; starting it again", self.settings.host, reason)
        with self._cmd_lock:
            self._control("reuploadScript", link=link, timeout_s=self.settings.script_start_timeout_s)
        deadline = time.monotonic() + 5.0
        while not link.control.isProgramRunning():
            if time.monotonic() > deadline:
                raise RobotConnectionError(f"UR controller at {self.settings.host}: the control script does not start again")
            time.sleep(self._period)
        self._configure_program()
        self.program_restarts.append(reason)

    def _check_program(self, link: _Link, motion: str) -> None:
        """A program the controller stopped mid-motion (watchdog, dashboard) ends the motion now.

        Its output registers keep their last values, so the async-progress flag alone would
        report the move as running until the move's timeout.
        """
        if not link.control.isProgramRunning():
            self._mode = "idle"
            self._raise_if_unsafe()
            raise RobotConnectionError(f"UR controller at {self.settings.host} stopped the control script during {motion}")

    def _check_link(self) -> None:
        if self._lost is not None:
            raise RobotConnectionError(f"lost the connection to the UR controller at {self.settings.host}: {self._lost}")

    def _raise_if_unsafe(self) -> None:
        status = self.safety_status()
        if status.protective_stop:
            raise ProtectiveStop(status.detail)
        if status.emergency_stop:
            raise ProtectiveStop(status.detail)

    def _poll(self) -> _State:
        """Wait for the next controller state; raise on cancel, protective stop or a lost link."""
        self._state_event.clear()
        self._state_event.wait(4 * self._period)
        try:
            self.scope.check()
        except Cancelled:
            if not self._halted:
                self._halt()
            raise
        self._check_link()
        state = self._state
        if state is None:
            raise RobotConnectionError(f"UR controller at {self.settings.host} sends no state")
        if state.safety_bits & (1 << SAFETY_BIT_PROTECTIVE) or any(state.safety_bits & (1 << b) for b in SAFETY_BITS_EMERGENCY):
            self._mode = "idle"
            raise ProtectiveStop(self.safety_status().detail)
        return state

    def _deadline(self, seconds: float) -> _Deadline:
        """A limit of ``seconds`` from the newest controller state (see :class:`_Deadline`)."""
        state = self._state
        return _Deadline(state.timestamp if state is not None else 0.0, time.monotonic(), seconds)

    def _check_motion(self, speed_mm_s: float, accel_mm_s2: float) -> None:
        s = self.settings
        top = min(s.max_speed_mm_s, SAFETY_CAPS.max_free_speed_mm_s)
        if not (0 < speed_mm_s <= top):
            raise ValueError(f"speed {speed_mm_s} mm/s outside (0, {top:g}]")
        if not (0 < accel_mm_s2 <= s.max_accel_mm_s2):
            raise ValueError(f"acceleration {accel_mm_s2} mm/s^2 outside (0, {s.max_accel_mm_s2}]")

    # -- Robot protocol -------------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """T_base_from_tcp (probe tip) as the controller measures it now."""
        link = self._ensure_connected()
        return T_from_ur_pose(link.receive.getActualTCPPose())

    def move_linear(
        self,
        T_base_from_tcp: np.ndarray,
        speed_mm_s: float,
        accel_mm_s2: float,
        hold_force: ForceHold | None = None,
    ) -> None:
        """moveL to the pose (asynchronous, polled at the RTDE rate); with ``hold_force`` a servoL stream."""
        T_goal = checked_pose(T_base_from_tcp)
        self._check_motion(speed_mm_s, accel_mm_s2)
        self._begin()
        if hold_force is not None:
            self._move_holding_force(T_goal, speed_mm_s, accel_mm_s2, hold_force)
            return
        T_start = self.tcp_pose()
        duration = trapezoid_duration_s(linear_path_length_mm(T_start, T_goal), speed_mm_s, accel_mm_s2)
        deadline = self._deadline(duration + self.settings.move_timeout_margin_s)
        self._send("move", "moveL", ur_pose_from_T(T_goal), speed_mm_s / 1000.0, accel_mm_s2 / 1000.0, True)
        link = self._require_link()
        while True:
            state = self._poll()
            self._check_program(link, "moveL")
            running = link.control.getAsyncOperationProgressEx().isAsyncOperationRunning()
            if not running:
                break
            if deadline.expired(state):
                self._halt()
                raise TimeoutError(f"moveL did not finish within {duration + self.settings.move_timeout_margin_s:.1f} s")
        self._mode = "idle"
        # the controller's state lags the async flag by up to one package: settle on the goal
        for _ in range(5):
            err = float(np.linalg.norm(state.T[:3, 3] - T_goal[:3, 3]))
            if err <= self.settings.goal_tolerance_mm:
                return
            state = self._poll()
        raise RuntimeError(f"moveL ended {err:.2f} mm from its goal (stopped by the controller?)")

    def _move_holding_force(self, T_goal: np.ndarray, speed: float, accel: float, hold: ForceHold) -> None:
        """Stream servoL along the trapezoid, correcting base z by the admittance law on the force norm.

        The law is the twin's (SimRobot): every ``admittance_period_ticks`` the window's mean
        force is compared with the target; outside a quarter of the band, ``gain_mm_per_n``
        times the error is spread over the next window, capped at ``max_correction_mm``.
        """
        dt = self._period
        T_start = self.tcp_pose()
        path = list(linear_profile(T_start, T_goal, speed, accel, dt))
        n_win = self.settings.admittance_period_ticks
        z_corr, rate, acc, n = 0.0, 0.0, 0.0, 0
        calm = 0  # consecutive windows inside half the band (the force lags the command)
        settle = round(self.settings.hold_settle_s / dt)
        clock = self._deadline(float("inf"))
        k = 0
        try:
            while k < len(path) + settle:
                state = self._poll()
                acc += float(np.linalg.norm(state.force))
                n += 1
                err = None
                if n >= n_win:
                    err = hold.target_n - acc / n
                    acc, n = 0.0, 0
                    step = -hold.gain_mm_per_n * err if abs(err) > 0.25 * hold.tolerance_n else 0.0
                    rate = step / n_win
                z_corr = min(hold.max_correction_mm, max(-hold.max_correction_mm, z_corr + rate))
                # keep to the controller's clock: skip samples of the path a late tick missed
                k = max(k + 1, int(clock.elapsed_s(state) / dt))
                T = (path[min(k, len(path) - 1)] if path else T_goal).copy()
                T[2, 3] += z_corr
                self._send("servo", "servoL", ur_pose_from_T(T), 0.5, 0.5, dt, 0.1, 300.0)
                if err is not None:
                    calm = calm + 1 if abs(err) < 0.5 * hold.tolerance_n else 0
                if k >= len(path) and calm >= 3:
                    break
        finally:
            if self._mode == "servo" and not self._halted:
                self._stop_quietly("servoStop")
        self._check_link()  # the stream ended, but a stop that never arrived is no clean end

    def move_until_contact(
        self, direction: np.ndarray, speed_mm_s: float, force_threshold_n: float, max_travel_mm: float
    ) -> bool:
        """speedL along ``direction`` until the low-passed force against it reaches the threshold.

        The monitor thread checks the threshold on every controller state and stops the arm
        itself, so the overshoot is one state's latency, not that plus the motion thread's wake-up.
        """
        d = np.asarray(direction, dtype=float).reshape(3)
        norm = float(np.linalg.norm(d))
        if not (norm > 0 and math.isfinite(norm)):
            raise ValueError(f"direction must be a non-zero finite vector, got {direction}")
        if not (force_threshold_n > 0 and max_travel_mm > 0):
            raise ValueError("force_threshold_n and max_travel_mm must be positive")
        d = d / norm
        self._check_motion(speed_mm_s, self.settings.contact_accel_mm_s2)
        self._begin()
        p0 = self.tcp_pose()[:3, 3]
        self._filtered = np.asarray(self._require_link().receive.getActualTCPForce()[:3], dtype=float)
        xd = [*(d * speed_mm_s / 1000.0).tolist(), 0.0, 0.0, 0.0]
        self._contact_hit.clear()
        self._contact_trigger = (d, force_threshold_n)
        deadline = self._deadline(trapezoid_duration_s(max_travel_mm, speed_mm_s, self.settings.contact_accel_mm_s2) + self.settings.move_timeout_margin_s)
        self._send("speed", "speedL", xd, self.settings.contact_accel_mm_s2 / 1000.0, 0.0)
        found = False
        try:
            while True:
                if self._contact_hit.is_set():
                    found = True
                    break
                state = self._poll()
                self._check_program(self._require_link(), "move_until_contact")
                if float((state.T[:3, 3] - p0) @ d) >= max_travel_mm:
                    break
                if deadline.expired(state):
                    raise TimeoutError("move_until_contact did not reach its travel in time")
        finally:
            self._contact_trigger = None
            if self._mode == "speed" and not self._halted:
                self._stop_quietly("speedStop")
        self._check_link()
        return found

    def contact_force_n(self) -> np.ndarray:
        """(3,) force on the probe in the base frame, zeroed on the controller (N)."""
        link = self._ensure_connected()
        return np.asarray(link.receive.getActualTCPForce()[:3], dtype=float)

    def zero_force_sensor(self) -> None:
        """zero_ftsensor() on the controller; wait for the zeroed readings to arrive."""
        self._begin()
        self._send("idle", "zeroFtSensor")
        for _ in range(3):
            self._poll()

    def stop(self) -> None:
        """Decelerate and hold position now (any thread)."""
        self._halt()

    def settle(self, seconds: float) -> None:
        """Hold still for ``seconds`` (controller time) while the cancel scope, safety and link stay checked."""
        self._begin()
        deadline = self._deadline(seconds)
        while not deadline.expired(self._poll()):
            pass

    sleep = settle

    def safety_status(self) -> SafetyStatus:
        """The controller's safety bits (as last received) and the link: ``link_lost`` once no reconnect is left."""
        link = self._link
        gone = self._lost is not None and self._reconnects_left == 0
        if link is None:
            detail = f"not connected to {self.settings.host}" + (f"; link lost: {self._lost}" if self._lost else "")
            return SafetyStatus(normal=False, link_lost=gone, detail=detail)
        bits = int(link.receive.getSafetyStatusBits())
        pstop = bool(bits & (1 << SAFETY_BIT_PROTECTIVE))
        estop = any(bits & (1 << b) for b in SAFETY_BITS_EMERGENCY)
        detail = ""
        if pstop:
            detail = "protective stop latched on the UR controller"
        if estop:
            detail = "emergency stop on the UR controller"
        if self._lost is not None:
            detail = (detail + "; " if detail else "") + f"link lost: {self._lost}"
        return SafetyStatus(
            normal=not (pstop or estop) and self._lost is None,
            protective_stop=pstop,
            emergency_stop=estop,
            link_lost=gone,
            detail=detail,
        )

    def unlock_protective_stop(self) -> bool:
        """Unlock through the dashboard, restart the control script and restore the TCP; True when normal."""
        import dashboard_client

        link = self._ensure_connected()
        if not self.safety_status().protective_stop:
            return True
        db = dashboard_client.DashboardClient(self.settings.host)
        calls = BoundedCaller(f"ur5e-{self.settings.host}-dashboard")
        bound = self.settings.connect_timeout_s
        try:
            calls.call(bound, db.connect, int(bound * 1000))
            calls.call(bound, db.unlockProtectiveStop)
            calls.call(bound, db.closeSafetyPopup)
        except (RuntimeError, CallTimeout) as e:  # includes logic_error ("cannot unlock yet")
            log.warning("unlocking the protective stop failed: %s", e)
            return False
        finally:
            if calls.stuck is None:
                calls.call(bound, db.disconnect)
            calls.close()
        for _ in range(50):
            self._poll_raw()
            if not self.safety_status().protective_stop:
                break
        with self._cmd_lock:
            self._control("reuploadScript", link=link, timeout_s=self.settings.script_start_timeout_s)
        deadline = time.monotonic() + 5.0
        while not link.control.isProgramRunning():
            if time.monotonic() > deadline:
                return False
            time.sleep(self._period)
        self._configure_program()
        return self.safety_status().normal

    def _poll_raw(self) -> None:
        self._state_event.clear()
        self._state_event.wait(4 * self._period)


def rotation_error_rad(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle between two poses' orientations."""
    return float(np.linalg.norm(rotvec_from_matrix(T_a[:3, :3].T @ T_b[:3, :3])))
