"""Watchdogs: monitors that run beside every motion and stop the work when a limit is crossed.

Drivers call :meth:`Watchdogs.tick` on every control tick (the sim's 500 Hz loop, or a
hardware thread at the RTDE rate) with a sample of their own type. Each monitor looks at the
samples it understands and returns a :class:`Trip` when its limit is crossed; the first trip
cancels the running state's token so the driver's next check raises, and the mission routes
to its safe state. The engine knows no sample types: force, frame-stall and workspace monitors
come with the drivers.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from typing import Any, Callable, ClassVar, Generic, TypeVar

from pydantic import BaseModel, ConfigDict

from liverfsm.cancel import CancelReason, CancelScope
from liverfsm.plugin import bind_params_model


class Trip(BaseModel):
    """A crossed limit, as recorded in events.jsonl and the recording."""

    monitor: str
    value: float
    limit: float
    detail: str = ""
    t_s: float = 0.0


class MonitorParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


P = TypeVar("P", bound=BaseModel)


class Monitor(ABC, Generic[P]):
    """One limit, generic in its params model ``P`` (``class ForceLimit(Monitor[ForceLimitParams])``
    sets ``Params``). Subclasses implement :meth:`check` (kept cheap: per tick)."""

    Params: ClassVar[type[BaseModel]] = MonitorParams
    description: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        bind_params_model(cls, Monitor)

    def __init__(self, name: str, params: P) -> None:
        self.name = name
        self.params: P = params

    @abstractmethod
    def check(self, sample: Any) -> Trip | None:
        """Return a Trip if ``sample`` crosses the limit; ignore samples of other kinds."""


class Watchdogs:
    """The set of monitors of a run, bound to the cancel scope of whatever state runs.

    ``armed`` is False while the safe state runs: trips are still recorded, but they do not
    cancel the retract that makes the robot safe.
    """

    def __init__(
        self,
        monitors: list[Monitor[Any]],
        scope: CancelScope,
        on_trip: Callable[[Trip], None] | None = None,
    ) -> None:
        self.monitors = list(monitors)
        self.scope = scope
        self.armed = True
        self.trips: list[Trip] = []
        self._on_trip = on_trip
        self._lock = threading.Lock()

    def tick(self, sample: Any) -> Trip | None:
        """Evaluate every monitor on one sample; return the first trip (after cancelling)."""
        for monitor in self.monitors:
            trip = monitor.check(sample)
            if trip is None:
                continue
            with self._lock:
                self.trips.append(trip)
            if self._on_trip is not None:
                self._on_trip(trip)
            if self.armed:
                self.scope.cancel(
                    CancelReason(
                        kind="watchdog",
                        detail=trip.detail or f"{trip.monitor}: {trip.value:g} > {trip.limit:g}",
                        monitor=trip.monitor,
                        value=trip.value,
                        limit=trip.limit,
                    )
                )
            return trip
        return None
