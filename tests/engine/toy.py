"""Toy states, driver, monitor and backend for the engine's tests (no liver, no robot)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from liverfsm.backend import Backend, Resources, RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock, WallClock
from liverfsm.context import Context
from liverfsm.plugin import State, StateParams
from liverfsm.watchdog import Monitor, MonitorParams, Trip, Watchdogs


@dataclass(slots=True)
class ToySample:
    t_s: float
    value: float


class ToyDriver:
    """A driver in the engine's sense: every call checks the scope and ticks the watchdogs."""

    def __init__(self, clock: Any, scope: CancelScope, watchdogs: Watchdogs, tick_s: float, wall: bool) -> None:
        self.clock, self.scope, self.watchdogs, self.tick_s, self.wall = clock, scope, watchdogs, tick_s, wall
        self.calls = 0
        self.stopped_at: float | None = None

    def step(self, value: float = 0.0) -> None:
        self.scope.check()
        self.calls += 1
        if self.watchdogs.tick(ToySample(self.clock.now(), value)) is not None:
            self.stopped_at = self.clock.now()
            self.scope.check()
        self.clock.sleep(self.tick_s)


class ToySettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    clock: Literal["virtual", "wall"] = "virtual"
    tick_s: float = Field(0.001, gt=0)


class ToyResources(Resources):
    def __init__(self, settings: ToySettings, scope: CancelScope, watchdogs: Watchdogs) -> None:
        self.clock = VirtualClock() if settings.clock == "virtual" else WallClock()
        self.driver = ToyDriver(self.clock, scope, watchdogs, settings.tick_s, settings.clock == "wall")
        self.entered: list[str] = []
        self.position = 0.0

    def on_state(self, name: str) -> None:
        self.entered.append(name)

    def snapshot(self) -> dict[str, Any]:
        return {"position": self.position}

    def restore(self, snapshot: dict[str, Any]) -> None:
        self.position = float(snapshot.get("position", 0.0))


class ToyBackend(Backend):
    Settings = ToySettings

    @classmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        assert isinstance(settings, ToySettings)
        return ToyResources(settings, scope, watchdogs)


class ToyLimitParams(MonitorParams):
    limit: float = Field(gt=0)


class ToyLimit(Monitor):
    Params = ToyLimitParams

    def check(self, sample: Any) -> Trip | None:
        if isinstance(sample, ToySample) and sample.value > self.params.limit:  # type: ignore[attr-defined]
            return Trip(monitor=self.name, value=sample.value, limit=self.params.limit, t_s=sample.t_s)  # type: ignore[attr-defined]
        return None


class CountParams(StateParams):
    by: int = Field(1, ge=1, le=100, description="increment")


class Count(State):
    """Adds to ctx.count."""

    Params = CountParams
    outcomes = ("done",)
    writes = ("count",)

    def run(self, ctx: Context) -> str:
        ctx.set("count", ctx.get("count", 0) + self.params.by)  # type: ignore[attr-defined]
        ctx.resources.position += 1.0
        return "done"


class ReadCount(State):
    outcomes = ("done",)
    reads = ("count",)

    def run(self, ctx: Context) -> str:
        ctx.get("count")
        return "done"


class FlakyParams(StateParams):
    fail_times: int = Field(0, ge=0)


class Flaky(State):
    """Fails its first ``fail_times`` attempts (counted in ctx.flaky_attempts)."""

    Params = FlakyParams
    outcomes = ("done", "failed")
    writes = ("flaky_attempts",)

    def run(self, ctx: Context) -> str:
        n = ctx.get("flaky_attempts", 0) + 1
        ctx.set("flaky_attempts", n)
        ctx.resources.driver.step()
        return "failed" if n <= self.params.fail_times else "done"  # type: ignore[attr-defined]


class BusyParams(StateParams):
    max_steps: int = Field(10**9, ge=1)
    value: float = 0.0
    ramp: float = 0.0


class Busy(State):
    """Calls the driver in a loop (value ramps up each step): stops only when cancelled."""

    Params = BusyParams
    outcomes = ("done",)
    writes = ("busy_steps",)

    def run(self, ctx: Context) -> str:
        p: BusyParams = self.params  # type: ignore[assignment]
        for i in range(p.max_steps):
            ctx.resources.driver.step(p.value + p.ramp * i)
        ctx.set("busy_steps", p.max_steps)
        return "done"


class Spin(State):
    """Ignores cancellation entirely (pure computation): the engine must abandon it."""

    outcomes = ("done",)

    def run(self, ctx: Context) -> str:
        end = time.monotonic() + 30
        while time.monotonic() < end:
            pass
        return "done"


class Boom(State):
    outcomes = ("done",)

    def run(self, ctx: Context) -> str:
        raise RuntimeError("toy failure inside a plugin")


class EmitParams(StateParams):
    outcome: Literal["a", "b"] = "a"


class Emit(State):
    Params = EmitParams
    outcomes = ("a", "b")

    def run(self, ctx: Context) -> str:
        return self.params.outcome  # type: ignore[attr-defined]


class Liar(State):
    outcomes = ("done",)

    def run(self, ctx: Context) -> str:
        return "nonsense"


class Sneaky(State):
    outcomes = ("done",)

    def run(self, ctx: Context) -> str:
        ctx.set("undeclared", 1)
        return "done"


class Retract(State):
    """The toy safe state: records that it ran."""

    outcomes = ("done",)
    writes = ("retracted",)

    def run(self, ctx: Context) -> str:
        ctx.resources.driver.step()
        ctx.set("retracted", True)
        return "done"


class GateParams(StateParams):
    ok: bool = False


class Gate(State):
    """``done`` when params.ok, else raises: lets a resumed run succeed after a fix."""

    Params = GateParams
    outcomes = ("done",)

    def run(self, ctx: Context) -> str:
        if not self.params.ok:  # type: ignore[attr-defined]
            raise RuntimeError("gate closed")
        return "done"
