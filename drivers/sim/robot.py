"""The digital twin's Robot driver on the arm's contact physics (:class:`SimArm`, drivers/sim/arm.py).

:class:`SimRobot` implements :class:`liverfsm.drivers.base.Robot`: every move is sampled at
the 500 Hz control tick (one ``set_pose`` + ``advance`` + clock step per tick), the cancel
scope is checked and the watchdogs see a :class:`RobotTick` on every tick, so a trip stops
the arm within that tick. The ticks go on, at the commanded pose, through the mission time a
state's computation takes (:meth:`SimRobot.hold`), as a UR5e's controller does. The per-tick
work is plain float arithmetic (no pydantic objects, few NumPy calls) so a 3.6 s move
simulates in a few tens of milliseconds and a held second of computation in a few
milliseconds of CPU (benchmarks/sim_robot.py).

Force convention (everywhere in this module): forces are those the environment exerts ON the
probe, in the base frame. Pressing down on the body therefore reads a positive z force.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np

from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.drivers.base import ForceHold, ProtectiveStop, RobotTick, SafetyStatus
from liverfsm.drivers.safety import SAFETY_CAPS, SafetyCaps
from liverfsm.drivers.sim.arm import ArmParams, SimArm, SurfaceModel, tissue_force_n
from liverfsm.drivers.trajectory import linear_path_length_mm, trapezoid_arc_mm
from liverfsm.geometry import checked_pose, matrix_from_rotvec, rotvec_from_matrix
from liverfsm.watchdog import Watchdogs

__all__ = ["ArmParams", "HOLD_SETTLE_S", "SimArm", "SimRobot", "SurfaceModel", "tissue_force_n"]


HOLD_SETTLE_S = 1.0  # longest a force-held move keeps correcting at its goal


class SimRobot:
    """:class:`liverfsm.drivers.base.Robot` on a :class:`SimArm` and a virtual clock.

    Every motion runs tick by tick: command the arm, let one tick pass on the arm and the
    clock, hand the watchdogs a :class:`RobotTick`, check the cancel scope. A trip (or a
    timeout, or a signal) therefore stops the arm where it is within that tick and raises
    :class:`liverfsm.cancel.Cancelled`; a protective stop raises :class:`ProtectiveStop`.
    ``fault_hook`` (the rig's fault schedule) is called with each tick's time before the arm
    advances to it, so a fault that starts at ``t`` is in the first sample at or after ``t``.
    A state's computation time (:meth:`hold`) ticks too: the controller does not stop while the
    PC computes.

    The safety caps (:mod:`liverfsm.drivers.safety`) hold here whatever the caller asks: a
    move faster than the free-space cap is refused, a move that starts in contact (or holds
    a force, or seeks contact) faster than the in-contact cap is refused, and touching
    anything at a tick speed above the in-contact cap latches a protective stop, as a UR
    controller's safety limits do.
    """

    def __init__(
        self,
        arm: SimArm,
        clock: VirtualClock,
        scope: CancelScope,
        watchdogs: Watchdogs | None = None,
        caps: SafetyCaps = SAFETY_CAPS,
    ) -> None:
        self.arm = arm
        self.caps = caps
        self._contact_cap = caps.max_speed_in_contact_mm_s
        self.clock = clock
        self.scope = scope
        self.watchdogs = watchdogs
        self.fault_hook: Callable[[float], None] | None = None  # set by the rig's fault schedule
        self._dt = arm.params.tick_s
        self._zero = np.zeros(6)
        self._zero3 = self._zero[:3]
        self._filtered = [0.0, 0.0, 0.0]
        self._force_norm = 0.0
        self._in_contact_n = arm.params.in_contact_n
        self._alpha = min(1.0, self._dt / arm.params.force_filter_s)
        self._last_t = clock.now()
        self._stop_event = threading.Event()
        self._hold_sum = 0.0
        self._hold_n = 0

    # -- Robot protocol -------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """T_base_from_tcp as measured (the calibrated probe tip)."""
        return self.arm.pose()

    def move_linear(
        self,
        T_base_from_tcp: np.ndarray,
        speed_mm_s: float,
        accel_mm_s2: float,
        hold_force: ForceHold | None = None,
    ) -> None:
        """Trapezoidal straight-line move; blocks (on the virtual clock) until reached or stopped.

        With ``hold_force`` the TCP's base z is corrected by an admittance law on the zeroed
        force norm: every ``admittance_period_ticks`` ticks the mean force of the last window
        is compared with the target, and ``gain_mm_per_n`` times the error (ignored inside a
        quarter of the band, capped at ``max_correction_mm`` from the commanded path) is
        spread over the next window. At the goal it keeps correcting (at most
        ``HOLD_SETTLE_S``) until a window's mean force lies within half the band, so a move to
        the pose the TCP already has presses to the target force where it stands. The
        corrections stay applied after the move (``tcp_pose`` reports them).
        """
        T_goal = checked_pose(T_base_from_tcp)
        self._check_motion(speed_mm_s, accel_mm_s2, in_contact=hold_force is not None or self._touching())
        self._begin()
        T_start = self.arm.pose()
        length = linear_path_length_mm(T_start, T_goal)
        arc = trapezoid_arc_mm(length, speed_mm_s, accel_mm_s2, self._dt)
        if arc.size == 0 and hold_force is None:
            return
        frac = arc / length if length > 0 else arc
        p0 = T_start[:3, 3]
        positions = p0 + frac[:, None] * (T_goal[:3, 3] - p0)
        if arc.size:
            positions[-1] = T_goal[:3, 3]
        rv = rotvec_from_matrix(T_start[:3, :3].T @ T_goal[:3, :3])
        rotates = float(np.linalg.norm(rv)) > 1e-12
        speeds = np.diff(arc, prepend=0.0) / self._dt
        R0 = T_start[:3, :3]
        z_corr = 0.0
        rate = 0.0
        n_win = self.arm.params.admittance_period_ticks
        self._hold_sum, self._hold_n = 0.0, 0
        T = np.eye(4)
        T[:3, :3] = R0
        for k in range(arc.size):
            if self._stop_event.is_set():
                break
            if rotates:
                T[:3, :3] = R0 @ matrix_from_rotvec(frac[k] * rv) if k < arc.size - 1 else T_goal[:3, :3]
            if hold_force is not None:
                z_corr, rate, _ = self._admittance(hold_force, z_corr, rate, n_win)
            T[:3, 3] = positions[k]
            T[2, 3] += z_corr
            self._tick(T, float(speeds[k]))
        if hold_force is not None and not self._stop_event.is_set():
            self._settle_holding(hold_force, T, T_goal, z_corr, rate, n_win)
        self.arm.finish_move()

    def _settle_holding(self, hold: ForceHold, T: np.ndarray, T_goal: np.ndarray, z_corr: float, rate: float, n_win: int) -> None:
        """As a force-mode move ends: keep correcting at the goal until a whole window's mean
        force lies within half the band (at most HOLD_SETTLE_S)."""
        z_goal = float(T_goal[2, 3])
        T[:3, :] = T_goal[:3, :]
        for _ in range(round(HOLD_SETTLE_S / self._dt)):
            z_corr, rate, err = self._admittance(hold, z_corr, rate, n_win)
            T[2, 3] = z_goal + z_corr
            self._tick(T, abs(rate) / self._dt)
            if err is not None and abs(err) < 0.5 * hold.tolerance_n:
                break

    def move_until_contact(
        self, direction: np.ndarray, speed_mm_s: float, force_threshold_n: float, max_travel_mm: float
    ) -> bool:
        """Move along ``direction`` until the force against the motion exceeds the threshold.

        The contact detector low-passes the zeroed force (``force_filter_s``) so sensor noise
        does not stop the arm in the air. Stops where the contact was detected (True), or at
        ``max_travel_mm`` without contact (False).
        """
        d = np.asarray(direction, dtype=float).reshape(3)
        norm = float(np.linalg.norm(d))
        if not (norm > 0 and math.isfinite(norm)):
            raise ValueError(f"direction must be a non-zero finite vector, got {direction}")
        if not (force_threshold_n > 0 and max_travel_mm > 0):
            raise ValueError("force_threshold_n and max_travel_mm must be positive")
        d = d / norm
        self._check_motion(speed_mm_s, self.arm.params.contact_accel_mm_s2, in_contact=True)
        self._begin()
        T = self.arm.pose()
        p0 = T[:3, 3].copy()
        arc = trapezoid_arc_mm(max_travel_mm, speed_mm_s, self.arm.params.contact_accel_mm_s2, self._dt)
        speeds = np.diff(arc, prepend=0.0) / self._dt
        against = -d
        found = False
        for k in range(arc.size):
            if self._stop_event.is_set():
                break
            T[:3, 3] = p0 + arc[k] * d
            self._tick(T, float(speeds[k]))
            f = self._filtered
            if f[0] * against[0] + f[1] * against[1] + f[2] * against[2] >= force_threshold_n:
                found = True
                break
        self.arm.finish_move()
        return found

    def contact_force_n(self) -> np.ndarray:
        """(3,) zeroed force on the probe, base frame (N); pressing down on the body reads +z."""
        self._catch_up()
        return self.arm._wrench[:3] - self._zero3

    def zero_force_sensor(self) -> None:
        """Take the mean raw reading over 20 ms (holding still) as the offset; do it off the body."""
        self._begin()
        n = 10
        acc = np.zeros(6)
        for _ in range(n):
            self._tick(self.arm.pose(), 0.0)
            acc += self.arm._wrench
        self._zero = acc / n
        self._zero3 = self._zero[:3]
        self._filtered = (self.arm._wrench[:3] - self._zero3).tolist()

    def force_sensor_state(self) -> dict[str, list[float]]:
        """The sensor's zero (the offset zero_force_sensor took) and its drift now, as a checkpoint keeps them.

        Both are (fx, fy, fz N; tx, ty, tz Nmm). A controller keeps its zero across a restarted
        program and the sensor's drift goes on, so a resumed run reads the zeroed force the run
        it resumes read.
        """
        self._catch_up()
        return {"zero": self._zero.tolist(), "drift": self.arm.sensor_drift().tolist()}

    def restore_force_sensor(self, state: dict[str, list[float]]) -> None:
        """Set the sensor's zero and drift from :meth:`force_sensor_state` (after the clock was put forward)."""
        self._catch_up()
        self.arm.set_sensor_drift(np.asarray(state["drift"], dtype=float))
        self._zero = np.asarray(state["zero"], dtype=float).reshape(6).copy()
        self._zero3 = self._zero[:3]
        self._filtered = (self.arm._wrench[:3] - self._zero3).tolist()

    def stop(self) -> None:
        """Hold position now: a move in flight (on another thread) ends at its next tick."""
        self._stop_event.set()
        self.arm.set_pose(self.arm.pose())

    def safety_status(self) -> SafetyStatus:
        ps = self.arm.protective_stop
        return SafetyStatus(normal=not ps, protective_stop=ps, detail=self.arm.protective_stop_detail)

    def unlock_protective_stop(self) -> bool:
        """Release a protective stop (the controller needs about half a second); True if the arm is normal."""
        if self.arm.protective_stop:
            self._idle(0.5)
            self.arm.unlock()
        return not self.arm.protective_stop

    def settle(self, seconds: float) -> None:
        """Hold still for ``seconds`` of mission time, ticking (watchdogs and cancel stay live)."""
        self._begin()
        T = self.arm.pose()
        for _ in range(max(0, round(seconds / self._dt))):
            self._tick(T, 0.0)

    sleep = settle

    def hold(self, seconds: float) -> None:
        """Let ``seconds`` of a state's computation pass with the controller running (its clock's
        :meth:`~liverfsm.clock.VirtualClock.account`, a registration or a surface fit, comes here).

        A UR5e holds its commanded pose and our monitors keep sampling while the PC computes:
        the arm ticks at the commanded pose, so the contact model keeps producing forces (drift,
        noise, a scheduled fault at its time) and the watchdogs see every tick. A trip raises
        :class:`~liverfsm.cancel.Cancelled` at its tick (the clock stands there) and a protective
        stop :class:`ProtectiveStop`, as in any motion; the computing state then ends on its
        thread and the mission routes to its safe state, as the cancelled token does on the bench.
        The part of ``seconds`` short of a whole tick passes without a sample. A cancelled
        state (an abandoned worker too) passes no time: it raises before the first tick.
        """
        self.scope.check()
        end_s = self.clock.now() + seconds
        self._catch_up()
        T = self.arm.pose()
        for _ in range(int(seconds / self._dt + 1e-9)):
            self._tick(T, 0.0)
        self._idle(max(0.0, end_s - self.clock.now()))

    def close(self) -> None:
        self.stop()

    # -- the tick ---------------------------------------------------------------------------
    def _tick(self, T: np.ndarray, speed_mm_s: float) -> None:
        arm = self.arm
        arm.set_pose(T)
        if self.fault_hook is not None:  # the faults of this tick's time act on its sample
            self.fault_hook(self.clock.now() + self._dt)
        arm.advance(self._dt)
        self.clock.advance(self._dt)
        now = self.clock.now()
        self._last_t = now
        if speed_mm_s > self._contact_cap and arm._normal_n > self._in_contact_n and not arm.protective_stop:
            arm.trigger_protective_stop(
                f"protective stop: touched at {speed_mm_s:.0f} mm/s > safety cap {self._contact_cap:g} mm/s in contact"
            )
        f = arm._wrench[:3] - self._zero3
        f0, f1, f2 = f.tolist()
        a = self._alpha
        g = self._filtered
        g[0] += a * (f0 - g[0])
        g[1] += a * (f1 - g[1])
        g[2] += a * (f2 - g[2])
        self._force_norm = fn = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if self.watchdogs is not None:
            self.watchdogs.tick(RobotTick(now, arm._cmd[:3, 3].copy(), f, speed_mm_s, fn > self._in_contact_n))
        self.scope.check()
        if arm.protective_stop:
            raise ProtectiveStop(arm.protective_stop_detail)

    def _admittance(self, hold: ForceHold, z_corr: float, rate: float, n_win: int) -> tuple[float, float, float | None]:
        """One tick of the force hold: the new z correction, its per-tick rate, and the window's
        mean force error when a window just closed (else None)."""
        self._hold_sum += self._force_norm
        self._hold_n += 1
        err = None
        if self._hold_n >= n_win:
            err = hold.target_n - self._hold_sum / self._hold_n
            self._hold_sum, self._hold_n = 0.0, 0
            step = -hold.gain_mm_per_n * err if abs(err) > 0.25 * hold.tolerance_n else 0.0
            # the correction is a motion in contact: never faster than the safety cap
            cap = self._contact_cap * self._dt
            rate = min(cap, max(-cap, step / n_win))
        z_corr = min(hold.max_correction_mm, max(-hold.max_correction_mm, z_corr + rate))
        return z_corr, rate, err

    def _begin(self) -> None:
        """Start of a motion: fail fast on cancellation or a standing protective stop."""
        self._catch_up()
        self._stop_event.clear()
        self.scope.check()
        if self.arm.protective_stop:
            raise ProtectiveStop(self.arm.protective_stop_detail)

    def _catch_up(self) -> None:
        """Let the arm's sensor drift over mission time that passed outside robot calls."""
        now = self.clock.now()
        gap = now - self._last_t
        if gap > 0:
            self.arm.advance(gap)
            self._last_t = now

    def _idle(self, seconds: float) -> None:
        """Time passing with the arm stopped (no watchdog ticks: nothing moves)."""
        self.clock.advance(seconds)
        self._catch_up()

    def _touching(self) -> bool:
        """The probe touches the body or the table now (the twin's true contact force)."""
        return self.arm.contact_force_n() > self._in_contact_n

    def _check_motion(self, speed_mm_s: float, accel_mm_s2: float, in_contact: bool = False) -> None:
        p = self.arm.params
        top = min(p.max_speed_mm_s, self.caps.max_free_speed_mm_s)
        if not (0 < speed_mm_s <= top):
            raise ValueError(f"speed {speed_mm_s} mm/s outside (0, {top:g}]")
        if in_contact and speed_mm_s > self._contact_cap:
            raise ValueError(f"speed {speed_mm_s} mm/s in contact exceeds the safety cap {self._contact_cap:g} mm/s")
        if not (0 < accel_mm_s2 <= p.max_accel_mm_s2):
            raise ValueError(f"acceleration {accel_mm_s2} mm/s^2 outside (0, {p.max_accel_mm_s2}]")


