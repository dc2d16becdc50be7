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

The driver is split by concept: drivers/ur5e_connection.py reaches the controller and owns
the link (settings, :func:`probe_controller`, bounded calls, stops), drivers/ur5e_monitor.py
runs the monitor thread, and this module's :class:`UR5eRobot` adds the motions. The
protocol's ports and bits are drivers/ur_protocol.py's.
"""

from __future__ import annotations

import math
import time

import numpy as np

from liverfsm.cancel import CancelReason, Cancelled
from liverfsm.drivers.base import ForceHold
from liverfsm.drivers.bounded_call import BoundedCaller, CallTimeout
from liverfsm.drivers.safety import SAFETY_CAPS
from liverfsm.drivers.trajectory import linear_path_length_mm, linear_profile, trapezoid_duration_s
from liverfsm.drivers.ur5e_connection import (
    Link,
    ReactionRecord,
    ReconnectPolicy,
    RobotConnectionError,
    UR5eSettings,
    log,
    probe_controller,
)
from liverfsm.drivers.ur5e_monitor import UR5eMonitor
from liverfsm.geometry import T_from_ur_pose, checked_pose, rotvec_from_matrix, ur_pose_from_T

__all__ = ["ReactionRecord", "ReconnectPolicy", "RobotConnectionError", "UR5eRobot", "UR5eSettings", "probe_controller", "rotation_error_rad"]


class UR5eRobot(UR5eMonitor):
    """:class:`liverfsm.drivers.base.Robot` on ur_rtde (receive and control interfaces)."""

    # -- helpers for the motion calls -------------------------------------------------------------
    def _begin(self) -> Link:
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

    def _ensure_program(self, link: Link) -> None:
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

    def _check_program(self, link: Link, motion: str) -> None:
        """A program the controller stopped mid-motion (watchdog, dashboard) ends the motion now.

        Its output registers keep their last values, so the async-progress flag alone would
        report the move as running until the move's timeout.
        """
        if not link.control.isProgramRunning():
            self._mode = "idle"
            self._raise_if_unsafe()
            raise RobotConnectionError(f"UR controller at {self.settings.host} stopped the control script during {motion}")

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


def rotation_error_rad(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle between two poses' orientations."""
    return float(np.linalg.norm(rotvec_from_matrix(T_a[:3, :3].T @ T_b[:3, :3])))
