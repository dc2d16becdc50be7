"""The engine's own states: enough for demo missions and for padding real ones."""

from __future__ import annotations

from pydantic import Field

from liverfsm.context import Context
from liverfsm.plugin import State, StateParams


class WaitParams(StateParams):
    seconds: float = Field(1.0, ge=0, le=3600, description="mission-clock time to wait")
    outcome: str = Field("done", pattern=r"^(done|failed)$", description="what to report afterwards")


class Wait(State[WaitParams]):
    """Wait on the mission clock, in small steps that notice cancellation."""

    outcomes = ("done", "failed")
    description = "wait a while (mission clock), then report an outcome"

    def run(self, ctx: Context) -> str:
        p: WaitParams = self.params
        end = ctx.clock.now() + p.seconds
        while ctx.clock.now() < end:
            ctx.check()
            step = min(0.05, end - ctx.clock.now())
            ctx.clock.sleep(step)
        return p.outcome


class LogParams(StateParams):
    message: str = Field("", description="text for the run log")
    level: str = Field("INFO", pattern=r"^(DEBUG|INFO|WARN|ERROR)$")


class Log(State[LogParams]):
    """Write a line to the run's event log and recording."""

    outcomes = ("done",)
    description = "log a message"

    def run(self, ctx: Context) -> str:
        p: LogParams = self.params
        ctx.log(p.message, level=p.level)
        return "done"
