"""What a plugin author imports: the one module to build states, monitors, inputs and backends.

``from liverfsm.api import State, StateParams, Context, Rig`` is all a state needs
(docs/writing-a-state.md has a whole one). Everything here is re-exported from the module that
owns it; this module adds nothing of its own, and nothing in the package imports it. It is
the one module of ``liverfsm/`` that reaches into the driver interfaces (``liverfsm.drivers.base``:
the rig and its protocols), because a state author needs both.
"""

from __future__ import annotations

from liverfsm.backend import Backend, Resources, RunOptions
from liverfsm.cancel import Cancelled, CancelReason, CancelScope
from liverfsm.clock import Clock
from liverfsm.context import Context, ContextError
from liverfsm.drivers.base import (
    Calibration,
    Camera,
    ForceHold,
    Probe,
    ProbeTick,
    ProtectiveStop,
    RgbdFrame,
    Rig,
    Robot,
    RobotTick,
    SafetyStatus,
    UsFrame,
)
from liverfsm.plugin import Input, State, StateParams
from liverfsm.watchdog import Monitor, MonitorParams, Trip, Watchdogs

__all__ = [
    "Backend",
    "Calibration",
    "Camera",
    "CancelReason",
    "CancelScope",
    "Cancelled",
    "Clock",
    "Context",
    "ContextError",
    "ForceHold",
    "Input",
    "Monitor",
    "MonitorParams",
    "Probe",
    "ProbeTick",
    "ProtectiveStop",
    "Resources",
    "RgbdFrame",
    "Rig",
    "Robot",
    "RobotTick",
    "RunOptions",
    "SafetyStatus",
    "State",
    "StateParams",
    "Trip",
    "UsFrame",
    "Watchdogs",
]
