"""Reaching a UR controller through ur_rtde: settings, the connection check, the link and its life.

:func:`probe_controller` checks that a controller answers before ur_rtde's constructors are
trusted with it (they hold the GIL and hang on a silent peer); :class:`UR5eConnection`
opens the receive and control interfaces, runs every control call bounded on the link's
:class:`~liverfsm.drivers.bounded_call.BoundedCaller`, marks the link lost, reconnects per
the policy and stops the arm from any thread. The monitor thread (drivers/ur5e_monitor.py)
and the motions (drivers/ur5e.py) build on it. Design notes: drivers/ur5e.py.
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock, WallClock
from liverfsm.drivers.base import Calibration
from liverfsm.drivers.bounded_call import BoundedCaller, CallTimeout
from liverfsm.drivers.ur_protocol import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT
from liverfsm.geometry import ur_pose_from_T
from liverfsm.watchdog import Trip, Watchdogs

log = logging.getLogger("liverfsm.drivers.ur5e")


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
class ControllerState:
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
class Deadline:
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

    def expired(self, state: ControllerState) -> bool:
        return (
            state.timestamp - self.start_timestamp > self.seconds
            or time.monotonic() - self.start_mono > self.wall_factor * self.seconds
        )

    def elapsed_s(self, state: ControllerState) -> float:
        """Controller seconds since the start."""
        return state.timestamp - self.start_timestamp


@dataclass
class Link:
    receive: object
    control: object
    calls: BoundedCaller  # every control-interface call runs here, bounded


class UR5eConnection(ABC):
    """The link to one UR controller: connect, bounded control calls, lost-link handling, stops."""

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
        self._link: Link | None = None
        self._lost: str | None = None
        self._halted = False
        self._mode = "idle"  # idle | move | servo | speed
        self._state: ControllerState | None = None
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
        self._link = Link(receive, control, BoundedCaller(f"ur5e-{host}"))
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

    def _require_link(self) -> Link:
        if self._link is None:
            raise RobotConnectionError(f"not connected to the UR controller at {self.settings.host}")
        return self._link

    def _ensure_connected(self) -> Link:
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

    @abstractmethod
    def _monitor(self) -> None:
        """The monitor thread's loop (drivers/ur5e_monitor.py), started by :meth:`connect`."""

    def _kick(self, link: Link) -> bool:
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

    def _control(self, name: str, *args: object, link: Link | None = None, timeout_s: float | None = None) -> object:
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
