"""StateRunner on its own: one attempt's token, worker thread and grace period, with the toy
driver on the virtual and the wall clock, and the events it reports."""

from __future__ import annotations

import threading
import time

import pytest

from liverfsm.cancel import CancelReason, CancelScope
from liverfsm.clock import VirtualClock, WallClock
from liverfsm.context import Context
from liverfsm.events import Event
from liverfsm.mission import ResolvedState, StateSpec
from liverfsm.plugin import State
from liverfsm.runner import StateRunner
from liverfsm.watchdog import Watchdogs

from .toy import Boom, Busy, BusyParams, Count, CountParams, Liar, ToyResources, ToySettings


class Sleeper(State):
    """Ignores its cancel without burning a core: sleeps 3 s, then claims success."""

    def run(self, ctx: Context) -> str:
        time.sleep(3.0)
        return "done"


class LateTrip(State):
    """Finishes its work, but a watchdog trip lands before the runner looks."""

    def run(self, ctx: Context) -> str:
        ctx.scope.cancel(CancelReason(kind="watchdog", detail="toy trip", monitor="toy", value=2.0, limit=1.0))
        return "done"


class Events:
    def __init__(self) -> None:
        self.seen: list[Event] = []

    def emit(self, event: Event) -> None:
        self.seen.append(event)

    def kinds(self) -> list[str]:
        return [e.kind for e in self.seen]


def _setup(wall: bool = False, grace_s: float = 2.0) -> tuple[StateRunner, Context, Events, ToyResources]:
    scope = CancelScope()
    resources = ToyResources(ToySettings(clock="wall" if wall else "virtual"), scope, Watchdogs([], scope))
    events = Events()
    ctx = Context(resources.clock, scope, resources=resources, events=events)
    return StateRunner(scope, resources.clock, events, grace_s), ctx, events, resources


def _state(name: str, plugin: type[State], params: object | None = None) -> ResolvedState:
    return ResolvedState(name, StateSpec(plugin="x"), plugin, params if params is not None else plugin.Params())  # type: ignore[arg-type]


def _attempt(runner: StateRunner, ctx: Context, rs: ResolvedState, timeout_s: float | None = None, stop: CancelReason | None = None):  # type: ignore[no-untyped-def]
    token = runner.enter(timeout_s, stop)
    return runner.run(ctx, rs, 1, token, timeout_s)


def test_an_outcome_with_the_context_bound_to_the_state() -> None:
    runner, ctx, events, resources = _setup()
    result = _attempt(runner, ctx, _state("A", Count, CountParams(by=3)))
    assert (result.outcome, result.reason) == ("done", None)
    assert ctx.get("count") == 3 and resources.position == 1.0
    assert result.wall_s >= 0 and events.seen == []  # the engine reports the outcome, after the guard


def test_a_raising_plugin_is_an_error_with_its_message() -> None:
    runner, ctx, events, _ = _setup()
    result = _attempt(runner, ctx, _state("B", Boom))
    assert result.outcome is None and result.reason is not None
    assert (result.reason.kind, result.reason.detail) == ("error", "B: RuntimeError: toy failure inside a plugin")
    (event,) = events.seen
    assert (event.kind, event.level, event.text) == ("error", "ERROR", "B raised RuntimeError: toy failure inside a plugin")
    assert "Traceback" in event.fields["traceback"] and event.fields["attempt"] == 1


def test_an_undeclared_outcome_is_an_error() -> None:
    runner, ctx, events, _ = _setup()
    result = _attempt(runner, ctx, _state("L", Liar))
    assert result.outcome is None and result.reason is not None and "returned 'nonsense'" in result.reason.detail
    assert events.kinds() == ["error"]


def test_the_deadline_is_on_the_mission_clock() -> None:
    runner, ctx, events, resources = _setup()
    assert isinstance(resources.clock, VirtualClock)
    result = _attempt(runner, ctx, _state("B", Busy, BusyParams()), timeout_s=0.25)
    assert result.outcome is None and result.reason is not None and result.reason.kind == "timeout"
    assert resources.driver.calls == pytest.approx(250, abs=2)  # one toy tick is 1 ms of virtual time
    assert events.kinds() == ["cancelled"] and events.seen[0].fields["reason"].kind == "timeout"
    assert events.seen[0].t_s == pytest.approx(0.25, abs=0.002)


def test_a_stop_before_the_state_cancels_its_first_driver_call() -> None:
    runner, ctx, events, resources = _setup()
    result = _attempt(runner, ctx, _state("B", Busy, BusyParams()), stop=CancelReason(kind="signal", detail="signal 2"))
    assert result.reason is not None and (result.reason.kind, result.reason.detail) == ("signal", "signal 2")
    assert resources.driver.calls == 0


def test_a_trip_after_the_work_still_aborts() -> None:
    runner, ctx, events, _ = _setup()
    result = _attempt(runner, ctx, _state("T", LateTrip))
    assert result.outcome is None and result.reason is not None and (result.reason.kind, result.reason.monitor) == ("watchdog", "toy")
    assert events.seen == []


def test_a_state_that_ignores_its_cancel_is_abandoned_after_the_grace_period() -> None:
    runner, ctx, events, _ = _setup(wall=True, grace_s=0.2)
    assert isinstance(ctx.clock, WallClock)
    t0 = time.monotonic()
    result = _attempt(runner, ctx, _state("S", Sleeper), timeout_s=0.1)
    took = time.monotonic() - t0
    assert 0.3 <= took < 1.5, took  # timeout, then the grace period; not the 3 s the state sleeps
    assert result.outcome is None and result.reason is not None and result.reason.kind == "timeout"
    assert events.kinds() == ["abandoned"] and events.seen[0].fields["grace_s"] == 0.2
    assert any(t.name == "state-S" and t.is_alive() for t in threading.enumerate())  # left behind, its token cancelled
    assert runner.scope.token.is_cancelled()


def test_backoff_waits_on_the_mission_clock_and_stops_on_a_cancel() -> None:
    runner, ctx, _, resources = _setup()
    t0 = resources.clock.now()
    assert runner.backoff(1.5) is None
    assert resources.clock.now() - t0 == pytest.approx(1.5, abs=1e-9)
    stop = CancelReason(kind="signal", detail="signal 15")
    assert runner.backoff(10.0, stop) is stop and resources.clock.now() - t0 == pytest.approx(1.5, abs=1e-9)
    wall = _setup(wall=True)[0]
    timer = threading.Timer(0.05, lambda: wall.scope.cancel(CancelReason(kind="watchdog", detail="trip")))
    timer.start()
    reason = wall.backoff(5.0)
    assert reason is not None and reason.kind == "watchdog"
