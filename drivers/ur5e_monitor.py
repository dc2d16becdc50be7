"""The UR5e driver's monitor thread and the controller state it publishes.

The thread waits for each new controller state, runs the watchdogs on it (a trip stops the
arm from this thread at once), checks a contact search's threshold, kicks the
controller-side RTDE watchdog and finds a lost link; motions wait on its states with
:meth:`UR5eMonitor._poll`. Design notes: drivers/ur5e.py.
"""

from __future__ import annotations

import time

import numpy as np

from liverfsm.cancel import Cancelled
from liverfsm.drivers.base import ProtectiveStop, RobotTick, SafetyStatus
from liverfsm.drivers.ur5e_connection import ControllerState, Deadline, Link, ReactionRecord, RobotConnectionError, UR5eConnection
from liverfsm.drivers.ur_protocol import SAFETY_BIT_PROTECTIVE, SAFETY_BITS_EMERGENCY
from liverfsm.geometry import T_from_ur_pose


class UR5eMonitor(UR5eConnection):
    """:class:`UR5eConnection` plus the monitor thread, the safety status and waiting for states."""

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
                state = self._read_state(link, ts)
            except RuntimeError as e:
                self._mark_lost(f"reading the controller state failed: {e}")
                time.sleep(self._period)
                continue
            self._on_state(state)

    def _read_state(self, link: Link, ts: float) -> ControllerState:
        """The controller state ur_rtde received last (its timestamp ``ts``)."""
        return ControllerState(
            time.monotonic(),
            ts,
            T_from_ur_pose(link.receive.getActualTCPPose()),
            np.asarray(link.receive.getActualTCPForce()[:3], dtype=float),
            1000.0 * float(np.linalg.norm(link.receive.getActualTCPSpeed()[:3])),
            int(link.receive.getSafetyStatusBits()),
        )

    def _on_state(self, state: ControllerState) -> None:
        """A new controller state: run the watchdogs (a trip stops the arm from here), check a
        contact search's threshold, then publish the state to the waiting motion."""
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

    def _check_link(self) -> None:
        if self._lost is not None:
            raise RobotConnectionError(f"lost the connection to the UR controller at {self.settings.host}: {self._lost}")

    def _raise_if_unsafe(self) -> None:
        status = self.safety_status()
        if status.protective_stop:
            raise ProtectiveStop(status.detail)
        if status.emergency_stop:
            raise ProtectiveStop(status.detail)

    def _poll(self) -> ControllerState:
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

    def _deadline(self, seconds: float) -> Deadline:
        """A limit of ``seconds`` from the newest controller state (see :class:`Deadline`)."""
        state = self._state
        return Deadline(state.timestamp if state is not None else 0.0, time.monotonic(), seconds)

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

    def _poll_raw(self) -> None:
        self._state_event.clear()
        self._state_event.wait(4 * self._period)
