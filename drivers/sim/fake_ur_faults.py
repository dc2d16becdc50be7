"""The fake UR controller's injected faults: a dropped link, a silent link, a protective stop
and a force spike (:class:`~liverfsm.drivers.sim.faults.FaultSpec`), at their time after the
controller starts, armed until a servoL stream or a stop command, or at once from the
control port; and when each one ends.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from liverfsm.drivers.sim.faults import FaultSpec

if TYPE_CHECKING:
    from liverfsm.drivers.sim.fake_ur import FakeURController


class ControllerFaults:
    """Pending, armed and active faults of one controller."""

    def __init__(self, ctl: FakeURController, faults: list[FaultSpec]) -> None:
        self.ctl = ctl
        self.pending = sorted(faults, key=lambda f: f.at_s)
        self.armed: list[FaultSpec] = []  # waiting for their ``during`` condition
        self.spike_until = 0.0
        self.dropped_until: float | None = None
        self.silent_until: float | None = None  # "silence": nothing sent, nothing read, sockets open (a pulled cable)

    @property
    def silent(self) -> bool:
        return self.silent_until is not None

    def tick(self, now: float) -> None:
        """Fire what is due at ``now`` (time.monotonic) and end what has lasted its time."""
        ctl = self.ctl
        while self.pending and now - ctl.start_t >= self.pending[0].at_s:
            self.arm_or_inject(self.pending.pop(0))
        if ctl.script.mode == "servo":
            self.fire_armed("servo")
        if self.spike_until and now >= self.spike_until:
            self.spike_until = 0.0
            ctl.arm.set_external_force(np.zeros(3))
            ctl.log("force_spike_end")
        if self.silent_until is not None and now >= self.silent_until:
            self.silent_until = None
            ctl.log("silence_end")
        if self.dropped_until is not None and now >= self.dropped_until:
            self.dropped_until = None
            ctl.open_listeners()
            ctl.log("connection_restored")

    def arm_or_inject(self, fault: FaultSpec) -> None:
        """A fault with a ``during`` condition waits for it; any other fires now."""
        if fault.during is None:
            self.inject(fault)
        else:
            self.armed.append(fault)
            self.ctl.log("fault_armed", fault=fault.kind, during=fault.during)

    def fire_armed(self, during: str) -> bool:
        """Fire the faults armed for ``during``; True when one of them dropped the connections."""
        due = [f for f in self.armed if f.during == during]
        if not due:
            return False
        self.armed = [f for f in self.armed if f.during != during]
        for fault in due:
            self.inject(fault)
        return any(f.kind == "drop" for f in due)

    def inject(self, fault: FaultSpec) -> None:
        ctl = self.ctl
        ctl.log("fault", fault=fault.kind, duration_s=fault.duration_s, force_n=fault.spike_n(), during=fault.during, tick=ctl.ticks)
        if fault.kind == "drop":
            ctl.drop_connections()
            if fault.duration_s is not None:
                self.dropped_until = time.monotonic() + fault.duration_s
            else:
                self.dropped_until = float("inf")
        elif fault.kind == "silence":
            self.silent_until = time.monotonic() + fault.duration_s if fault.duration_s is not None else float("inf")
        elif fault.kind == "protective_stop":
            ctl.protective_stop("injected fault")
        elif fault.kind == "force_spike":
            # a true force on the probe (a collision, the patient moving), base +z
            ctl.arm.set_external_force(np.array([0.0, 0.0, fault.spike_n()]))
            self.spike_until = time.monotonic() + (fault.duration_s if fault.duration_s is not None else 0.05)
