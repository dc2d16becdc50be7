"""SafeRetract: the mission's safe state — stop, clear a protective stop, lift off the body.

It runs after any abort (watchdog trip, timeout, exception, signal) and must work from
anywhere, mid-motion included: it stops first, then lifts straight up at a limited speed to
at least ``lift_mm`` above where it was and at least ``safe_z_mm`` above the base.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from liverfsm.context import Context
from liverfsm.drivers.safety import MAX_SPEED_IN_CONTACT_MM_S, WORKSPACE_MAX_MM
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import rig_of


class SafeRetractParams(StateParams):
    lift_mm: float = Field(80.0, gt=0, le=500, description="lift at least this far above the current position")
    safe_z_mm: float = Field(300.0, ge=0, le=WORKSPACE_MAX_MM[2], description="and at least to this height above the base")
    speed_mm_s: float = Field(20.0, gt=0, le=MAX_SPEED_IN_CONTACT_MM_S, description="lift speed (limited: the probe may still touch the body)")
    accel_mm_s2: float = Field(100.0, gt=0, le=1000)


class SafeRetract(State):
    """Stop, unlock a protective stop, lift the probe off the body."""

    Params = SafeRetractParams
    outcomes = ("done",)
    writes = ("retracted_to_mm",)
    description = "the safe state: stop and lift the probe off the body"

    def run(self, ctx: Context) -> str:
        p: SafeRetractParams = self.params  # type: ignore[assignment]
        rig = rig_of(ctx)
        robot = rig.robot
        robot.stop()
        status = robot.safety_status()
        if status.protective_stop and not robot.unlock_protective_stop():
            raise RuntimeError(f"protective stop could not be released: {status.detail}")
        T = robot.tcp_pose()
        T[2, 3] = max(T[2, 3] + p.lift_mm, p.safe_z_mm)
        robot.move_linear(T, p.speed_mm_s, p.accel_mm_s2)
        position = robot.tcp_pose()[:3, 3]
        ctx.set("retracted_to_mm", position)
        ctx.log(f"retracted to {np.round(position, 1).tolist()}")
        return "done"
