"""What a run reports as it goes, and the sinks that take it.

The engine, the state runner and a state's ``ctx.log`` say everything through one
:class:`EventSink`: an :class:`Event` has a kind and fields (one line of events.jsonl) and,
when a person should see it, a line of text (the recording's text log, the terminal). The
sinks here need nothing but the standard library and the recorder: :class:`JsonlSink`
(events.jsonl), :class:`StateLogging` (stdlib ``logging``, logger ``liverfsm.state.<name>``)
and :class:`ConsoleSink` (``liverfsm run``'s live lines); the recording's sink is
:class:`liverfsm.rerun_sink.RerunSink`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, Protocol

if TYPE_CHECKING:
    from liverfsm.record import RunRecorder

LOG = "log"  # the kind of a state's own message (ctx.log)
STATE_LOGGER = "liverfsm.state"
LOGGING_LEVELS = {"DEBUG": logging.DEBUG, "INFO": logging.INFO, "WARN": logging.WARNING, "ERROR": logging.ERROR}
# a library does not print its records unless the program configures logging (no lastResort lines)
logging.getLogger(STATE_LOGGER).addHandler(logging.NullHandler())


@dataclass(frozen=True)
class Event:
    """One thing that happened: ``kind`` and ``fields`` as events.jsonl stores them; ``text`` and
    ``level`` (DEBUG, INFO, WARN, ERROR) the line a person sees, None for bookkeeping events;
    ``t_s`` the mission time it happened at."""

    kind: str
    fields: dict[str, Any] = field(default_factory=dict)
    text: str | None = None
    level: str = "INFO"
    t_s: float = 0.0


class EventSink(Protocol):
    def emit(self, event: Event) -> None:
        """Take one event; never raise into the run (a sink that cannot write reports it its own way)."""


def log_event(state: str | None, attempt: int, level: str, text: str, t_s: float) -> Event:
    """A state's message (``ctx.log``): the ``log`` event, shown as ``[State] text``."""
    return Event(LOG, {"state": state, "attempt": attempt, "level": level, "text": text}, f"[{state}] {text}" if state else text, level, t_s)


class Sinks:
    """Several sinks as one, in order (events.jsonl first: a recording's step is the event's number)."""

    def __init__(self, sinks: Iterable[EventSink] = ()) -> None:
        self.sinks = list(sinks)

    def emit(self, event: Event) -> None:
        for sink in self.sinks:
            sink.emit(event)


class JsonlSink:
    """events.jsonl through the run's recorder. A ``log`` event does not advance the recording's
    ``step`` time line: what a state records between two engine events shares one step."""

    def __init__(self, recorder: "RunRecorder") -> None:
        self.recorder = recorder

    def emit(self, event: Event) -> None:
        self.recorder.event(event.kind, advance_step=event.kind != LOG, **event.fields)


class StateLogging:
    """A state's messages to stdlib logging, logger ``liverfsm.state.<state name>``."""

    def emit(self, event: Event) -> None:
        if event.kind != LOG:
            return
        state = event.fields.get("state")
        logger = logging.getLogger(f"{STATE_LOGGER}.{state}" if state else STATE_LOGGER)
        logger.log(LOGGING_LEVELS.get(event.level, logging.INFO), "%s", event.fields.get("text", ""))


class ConsoleSink:
    """One line per event that has text, with its mission time: transitions, retries, trips,
    errors and the states' messages (``DEBUG`` ones left out: they are per frame)."""

    def __init__(self, write: Callable[[str], None]) -> None:
        self.write = write
        self._lock = threading.Lock()
        self._broken = False

    def emit(self, event: Event) -> None:
        if event.text is None or event.level == "DEBUG" or self._broken:
            return
        mark = "" if event.level == "INFO" else f"{event.level} "
        with self._lock:
            try:
                self.write(f"{event.t_s:9.3f} s  {mark}{event.text}")
            except (OSError, ValueError):  # the terminal went away (EIO, a closed stream): the run goes on
                self._broken = True
