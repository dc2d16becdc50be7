"""Watchdogs: monitors that run beside every motion and stop the work when a limit is crossed.

Drivers call :meth:`Watchdogs.tick` on every control tick (the sim's 500 Hz loop, or a
hardware thread at the RTDE rate) with a sample of their own type. Each monitor looks at the
samples it understands and returns a :class:`Trip` when its limit is crossed; the first trip
cancels the running state's token so the driver's next check raises, and the mission routes
to its safe state. The engine knows no sample types: force, frame-stall and workspace monitors
come with the drivers.

Listeners (:meth:`Watchdogs.listen`: the recording's force telemetry, the transfers' peak
force) hear every sample before any monitor, so they see the tick that trips; they return
nothing and can never trip. They read the limits from the monitors (:meth:`Watchdogs.limit`)
instead of keeping their own.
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

    def limits(self) -> dict[str, float]:
        """The upper limits this monitor enforces, by quantity (``{"force_n": 35.0}``); none by default."""
        return {}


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
        self._listeners: list[Callable[[Any], None]] = []

    def listen(self, listener: Callable[[Any], None]) -> None:
        """Hand every sample to ``listener`` before the monitors see it (its return value is ignored)."""
        self._listeners.append(listener)

    def limit(self, quantity: str) -> float | None:
        """The lowest limit any monitor sets on ``quantity`` (the one that stops a motion), or None."""
        found = [m.limits()[quantity] for m in self.monitors if quantity in m.limits()]
        return min(found) if found else None

    def tick(self, sample: Any) -> Trip | None:
        """Hand one sample to the listeners, then evaluate every monitor; return the first trip (after cancelling).

        A listener that raises cannot keep the monitors from this tick: they run first, a trip wins,
        and the listener's error is raised after them otherwise.
        """
        failed: Exception | None = None
        for listener in self._listeners:
            try:
                listener(sample)
            except Exception as exc:  # noqa: BLE001 - re-raised below, after the monitors
                failed = failed or exc
        trip = self._check_monitors(sample)
        if trip is None and failed is not None:
            raise failed
        return trip

    def _check_monitors(self, sample: Any) -> Trip | None:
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
