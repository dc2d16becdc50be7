"""SafeRetract: the mission's safe state — stop, clear a protective stop, lift off the body.

It runs after any abort (watchdog trip, timeout, exception, signal) and must work from
anywhere, mid-motion included: it stops first, then lifts straight up at a limited speed to
at least ``lift_mm`` above where it was, at least ``safe_z_mm`` above the base and, where the
body's surface is mapped (``body_surface``, ``ct_skin``), at least ``clearance_mm`` above the
body under the probe's footprint. Straight up never meets the body on the way.

With the link to the arm lost (``SafetyStatus.link_lost``: no reconnect left, or the link
went during the retract) there is no arm to move: it
says so in the summary's ``retract`` section and an ``arm_unreachable`` event, then fails
with :class:`ArmUnreachable` at once (the run ends aborted) instead of waiting on a robot
that cannot answer. The controller's own link watchdog has stopped the arm where it was,
possibly still pressing on the body: the operator must free it.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.safety import MAX_SPEED_IN_CONTACT_MM_S, WORKSPACE_MAX_MM, full_retract_s
from liverfsm.plugin import State, StateParams
from liverfsm.drivers.base import Rig
from liverfsm.states.motion import known_surface, rig_of


class SafeRetractParams(StateParams):
    lift_mm: float = Field(80.0, gt=0, le=500, description="lift at least this far above the current position")
    safe_z_mm: float = Field(300.0, ge=0, le=WORKSPACE_MAX_MM[2], description="and at least to this height above the base")
    clearance_mm: float = Field(40.0, ge=0, le=500, description="and at least this far above the mapped body under the probe")
    footprint_mm: float = Field(15.0, ge=0, le=60, description="radius around the probe tip that clearance_mm holds over")
    speed_mm_s: float = Field(20.0, gt=0, le=MAX_SPEED_IN_CONTACT_MM_S, description="lift speed (limited: the probe may still touch the body)")
    accel_mm_s2: float = Field(100.0, gt=0, le=1000)


class ArmUnreachable(RuntimeError):
    """The safe state cannot reach the arm (lost link): nothing was retracted."""


class SafeRetract(State):
    """Stop, unlock a protective stop, lift the probe off the body."""

    Params = SafeRetractParams
    outcomes = ("done",)
    writes = ("retracted_to_mm",)
    description = "the safe state: stop and lift the probe off the body"

    @classmethod
    def min_timeout_s(cls, params: BaseModel) -> float:
        """A full retract from the lowest capped height at the configured speed (drivers/safety.py)."""
        p: SafeRetractParams = params  # type: ignore[assignment]
        return full_retract_s(p.lift_mm, p.safe_z_mm, p.speed_mm_s, p.accel_mm_s2)

    def run(self, ctx: Context) -> str:
        p: SafeRetractParams = self.params  # type: ignore[assignment]
        rig = rig_of(ctx)
        robot = rig.robot
        robot.stop()
        status = robot.safety_status()
        if status.link_lost:
            report_unreachable(ctx, status.detail)
        try:  # a link with reconnects left reconnects at the first call below
            if status.protective_stop and not robot.unlock_protective_stop():
                raise RuntimeError(f"protective stop could not be released: {status.detail}")
            T = robot.tcp_pose()
            surface = known_surface(ctx)
            under = surface.footprint_heights_mm(T[:2, 3], p.footprint_mm)[0] if surface is not None else np.nan
            T[2, 3] = max(T[2, 3] + p.lift_mm, p.safe_z_mm, under + p.clearance_mm if np.isfinite(under) else -np.inf)
            robot.move_linear(T, p.speed_mm_s, p.accel_mm_s2)
        except Exception:
            lost = robot.safety_status()
            if lost.link_lost:  # lost during the retract, or every reconnect failed
                report_unreachable(ctx, lost.detail)
            raise
        position = robot.tcp_pose()[:3, 3]
        ctx.set("retracted_to_mm", position)
        ctx.log(f"retracted to {np.round(position, 1).tolist()}")
        ctx.report("retract", retract_report(rig, status.protective_stop))  # where the arm ended: a run's safety is checkable after it
        return "done"


def report_unreachable(ctx: Context, detail: str) -> None:
    """No arm to move: record it (summary ``retract``, an event, the log) and raise :class:`ArmUnreachable`."""
    message = f"no arm to retract ({detail}): the controller stopped it where it was, the probe may still press on the body"
    ctx.report("retract", RetractReport(arm_reachable=False, retracted=False, safety_normal=False, detail=detail))
    if ctx.recorder is not None:
        ctx.recorder.event("arm_unreachable", state=ctx.state_name, detail=detail)
    ctx.log(message, level="ERROR")
    raise ArmUnreachable(message)


class RetractReport(BaseModel):
    """summary.json's ``retract``: where the arm ended (on the twin the observer adds the true tip's clearance)."""

    tcp_mm: list[float] | None = Field(None, description="the final probe tip, base frame, as the robot reports it")
    cleared_protective_stop: bool | None = None
    safety_normal: bool
    arm_reachable: bool
    retracted: bool
    detail: str | None = Field(None, description="why the arm could not be reached")


def retract_report(rig: Rig, cleared_protective_stop: bool) -> RetractReport:
    """The final pose and the controller's safety status."""
    return RetractReport(
        tcp_mm=[round(float(v), 3) for v in rig.robot.tcp_pose()[:3, 3]],
        cleared_protective_stop=bool(cleared_protective_stop),
        safety_normal=bool(rig.robot.safety_status().normal),
        arm_reachable=True,
        retracted=True,
    )
