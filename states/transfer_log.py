"""What the moves between points did, per state: summary.json's ``transfers`` section.

The peak force is the zeroed force sensor's norm on every robot tick (the norm the force
watchdog checks), read by a watchdog listener that never trips (:class:`ForcePeak`) between
a transfer's start and end. The twin's truth plays no part: on hardware the numbers are the
same kind.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any, Literal

from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.base import RobotTick


class TransferStats(BaseModel):
    """One state's transfers."""

    slides: int = Field(0, description="moves in contact with the force held")
    lifts: int = Field(0, description="moves through the air over the mapped body")
    air_touches: int = Field(0, description="touches during a move in the air (the body higher than mapped): rose and went on")
    early_contacts: int = Field(0, description="touch-downs above approach_mm over the mapped surface, found again by the slow approach")
    false_touches: int = Field(0, description="touches on the fast way down that the slow approach did not find again (sensor drift in the air)")
    missed_contacts: int = Field(0, description="no contact within search_below_mm below the mapped surface")
    peak_force_n: float = Field(0.0, description="highest zeroed force norm during any transfer")
    peak_slide_force_n: float = 0.0
    peak_lift_force_n: float = Field(0.0, description="lift-off, travel, touch-down and the press to the force")


class TransferSection(BaseModel):
    """summary.json's ``transfers``: per state, and the peak over all of them."""

    peak_force_n: float = 0.0
    states: dict[str, TransferStats] = Field(default_factory=dict)


class ForcePeak:
    """A watchdog listener (it never trips): the highest zeroed force norm of the robot's ticks since :meth:`reset`."""

    def __init__(self) -> None:
        self.peak_n = 0.0

    def reset(self) -> None:
        self.peak_n = 0.0

    def check(self, sample: Any) -> None:
        if type(sample) is RobotTick:
            f0, f1, f2 = sample.force_n.tolist()
            norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            if norm > self.peak_n:
                self.peak_n = norm


class TransferLog:
    """The run's transfer statistics and the peak-force monitor that feeds them."""

    def __init__(self, ctx: Context) -> None:
        self.section = TransferSection()
        self.recorder = ctx.recorder
        watchdogs = getattr(getattr(ctx.resources, "robot", None), "watchdogs", None)
        self.monitor: ForcePeak | None = None
        if watchdogs is not None:
            self.monitor = ForcePeak()
            watchdogs.listen(self.monitor.check)  # before the monitors: it sees the tick that trips
        if self.recorder is not None:
            self.recorder.on_close(self.write)

    @contextlib.contextmanager
    def measure(self, state: str, kind: Literal["slide", "lift"]) -> Iterator[TransferStats]:
        stats = self.section.states.setdefault(state, TransferStats())
        if self.monitor is not None:
            self.monitor.reset()
        try:
            yield stats
        finally:
            if kind == "slide":
                stats.slides += 1
            else:
                stats.lifts += 1
            if self.monitor is not None:
                peak = round(self.monitor.peak_n, 2)
                stats.peak_force_n = max(stats.peak_force_n, peak)
                if kind == "slide":
                    stats.peak_slide_force_n = max(stats.peak_slide_force_n, peak)
                else:
                    stats.peak_lift_force_n = max(stats.peak_lift_force_n, peak)
                self.section.peak_force_n = max(self.section.peak_force_n, peak)

    def write(self) -> None:
        if self.recorder is not None:
            self.recorder.set_section("transfers", self.section.model_dump())


def transfer_log(ctx: Context) -> TransferLog:
    """The run's transfer log: made on the first call, shared after (one per call without a recorder)."""
    if ctx.recorder is None:
        return TransferLog(ctx)
    return ctx.recorder.attachment("transfers", lambda: TransferLog(ctx))
