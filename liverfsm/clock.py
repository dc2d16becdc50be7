"""Mission clocks: wall time on hardware, a virtual clock on the sim.

Recordings, timeouts and the reported procedure durations use the mission clock, so a sim
run that is much faster than real time still reports what a patient would wait.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds since the clock's start."""

    def sleep(self, seconds: float) -> None:
        """Let ``seconds`` of mission time pass."""

    def account(self, seconds: float) -> None:
        """Count ``seconds`` of computation the clock did not see (a virtual clock adds them).

        Called by the computing state's thread after the work (a registration, a surface fit),
        between driver calls; it may raise :class:`~liverfsm.cancel.Cancelled` (a watchdog trip
        inside that time on the twin, see :meth:`VirtualClock.run_during_computation`).
        """


class WallClock:
    """Monotonic wall time, for hardware."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def account(self, seconds: float) -> None:
        """Wall time already passed while the work ran: nothing to add."""


class VirtualClock:
    """Time that advances only when the simulator says so (thread-safe)."""

    def __init__(self, start_s: float = 0.0, count_computation: bool = True) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()
        self.count_computation = count_computation
        self._run_for: Callable[[float], None] | None = None

    def run_during_computation(self, run_for_s: Callable[[float], None]) -> None:
        """Let accounted computation time pass through ``run_for_s(seconds)`` instead of a jump.

        The twin installs its robot's control loop here (``SimRobot.hold``): a real controller
        keeps holding the probe, and the force monitors keep sampling, while the PC computes,
        so a fault inside a computation fires at its time and a trip lands where it would on
        the bench. ``run_for_s`` advances this clock by ``seconds``; it raises to stop the
        computing state (a trip: :class:`~liverfsm.cancel.Cancelled`).
        """
        self._run_for = run_for_s

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError("a clock cannot run backwards")
        with self._lock:
            self._t += seconds

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.advance(seconds)

    def account(self, seconds: float) -> None:
        """Computation (a registration) takes the patient's time too: advance by it, through
        :meth:`run_during_computation`'s control loop when one is installed.

        Off (``count_computation=False``) the simulated run no longer depends on how fast the
        machine computed: the force sensor drifts with mission time, so a clock advanced by
        wall time renders other frames on a loaded machine.
        """
        if seconds > 0 and self.count_computation:
            if self._run_for is None:
                self.advance(seconds)
            else:
                self._run_for(seconds)
