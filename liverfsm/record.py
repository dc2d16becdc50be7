"""The run directory: events.jsonl, summary.json, the rerun recording, mission.yaml, checkpoints.

Everything is written as it happens (events line-buffered, the summary after every state),
so a run that stops early still leaves a record a person can read and a tool can parse.

The recording has three time lines: ``mission_time`` (the mission clock, virtual on the sim),
``step`` (the events.jsonl sequence number) and ``frame`` (a sequence a domain logger advances
per sensor frame with :meth:`RunRecorder.next_frame`). Domain code adds its own loggers with
:meth:`RunRecorder.attachment` and flushes them at the end through :meth:`RunRecorder.on_close`.
"""

from __future__ import annotations

import datetime as dt
import json
import threading
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, TypeVar

import rerun as rr
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.blueprint import default_blueprint

A = TypeVar("A")
Outcome = Literal["success", "failure", "aborted", "running"]
LEVELS = {"DEBUG": rr.TextLogLevel.DEBUG, "INFO": rr.TextLogLevel.INFO, "WARN": rr.TextLogLevel.WARN, "ERROR": rr.TextLogLevel.ERROR}


def utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")


class StateRecord(BaseModel):
    """One visit of a state (its retries counted in ``attempts``)."""

    name: str
    outcome: str | None = None
    attempts: int = 0
    started: str = ""
    ended: str | None = None
    started_s: float = 0.0
    ended_s: float | None = None
    duration_s: float | None = Field(None, description="mission-clock time spent in the state")
    wall_s: float | None = None
    reason: str | None = None


class Summary(BaseModel):
    """summary.json. Domain sections (targets, registration, ...) are added by states as extra keys."""

    model_config = ConfigDict(extra="allow")

    mission: str
    outcome: Outcome = "running"
    final_state: str | None = None
    reason: str | None = None
    exit_code: int | None = None
    backend: str = ""
    seed: int | None = None
    profile: str | None = None
    started: str = Field(default_factory=utc_now)
    ended: str | None = None
    wall_s: float | None = None
    mission_time_s: float | None = None
    resumed_from: str | None = None
    states: list[StateRecord] = Field(default_factory=list)
    trips: list[dict[str, Any]] = Field(default_factory=list)
    targets: list[dict[str, Any]] = Field(default_factory=list)
    registration: dict[str, Any] | None = None


def _jsonable(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return value


class RunRecorder:
    """Writes one run directory. ``rec`` is the rerun stream (None with ``--no-record``)."""

    def __init__(
        self,
        run_dir: Path,
        summary: Summary,
        record: bool = True,
        viewer: str | None = None,
        now: Callable[[], float] | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.summary = summary
        self._now = now or (lambda: 0.0)
        self._lock = threading.RLock()
        self._events = open(self.run_dir / "events.jsonl", "a", buffering=1, encoding="utf-8")
        self._step = 0
        self._frame = 0
        self._closed = False
        self._attachments: dict[str, Any] = {}
        self._closers: list[Callable[[], None]] = []
        self.rec: rr.RecordingStream | None = None
        if record:
            self.rec = rr.RecordingStream("liverfsm", recording_id=self.run_dir.name)
            self.rec.set_sinks(*self._sinks(viewer))
            self.rec.send_blueprint(default_blueprint())
        self.write_summary()

    def _sinks(self, viewer: str | None) -> list[Any]:
        """run.rrd always; a live viewer as well (one sink each: ``save`` + ``connect`` would replace the file)."""
        sinks: list[Any] = [rr.FileSink(str(self.run_dir / "run.rrd"))]
        if viewer == "spawn":
            port = 9876
            rr.spawn(port=port, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
        elif viewer:
            sinks.append(rr.GrpcSink(viewer))
        return sinks

    def set_clock(self, now: Callable[[], float]) -> None:
        self._now = now

    def now(self) -> float:
        """The mission clock's reading (0 before a backend supplies the clock)."""
        return self._now()

    # -- events -----------------------------------------------------------------------------
    def event(self, kind: str, **fields: Any) -> dict[str, Any]:
        """Append one event to events.jsonl (and a text line to the recording)."""
        with self._lock:
            self._step += 1
            record = {"seq": self._step, "t_s": round(self._now(), 6), "utc": utc_now(), "kind": kind}
            record.update({k: _jsonable(v) for k, v in fields.items()})
            if not self._closed:
                self._events.write(json.dumps(record) + "\n")
            return record

    def time(self, t_s: float | None = None) -> None:
        """Set the recording's time lines to now (or ``t_s``): mission clock, event and frame sequences."""
        if self.rec is not None:
            self.rec.set_time("mission_time", duration=self._now() if t_s is None else t_s)
            self.rec.set_time("step", sequence=self._step)
            self.rec.set_time("frame", sequence=self._frame)

    @property
    def recording(self) -> bool:
        """True while a rerun stream is open (False with ``--no-record`` and after close)."""
        return self.rec is not None and not self._closed

    def next_frame(self) -> int:
        """Advance the ``frame`` time line (one per sensor frame a domain logger records)."""
        with self._lock:
            self._frame += 1
            return self._frame

    def log(self, entity: str, archetype: Any, static: bool = False, t_s: float | None = None) -> None:
        """Log to the recording at the current mission time, or at ``t_s`` (no-op without recording)."""
        if self.rec is None or self._closed:
            return
        with self._lock:
            self.time(t_s)
            self.rec.log(entity, archetype, static=static)

    def send_columns(self, entity: str, times_s: Iterable[float], columns: Iterable[Any]) -> None:
        """Log many rows at once (telemetry): one per mission time, at the current step and frame."""
        if self.rec is None or self._closed:
            return
        times = list(times_s)
        if not times:
            return
        with self._lock:
            indexes = [
                rr.TimeColumn("mission_time", duration=times),
                rr.TimeColumn("step", sequence=[self._step] * len(times)),
                rr.TimeColumn("frame", sequence=[self._frame] * len(times)),
            ]
            self.rec.send_columns(entity, indexes, columns)

    def send_blueprint(self, blueprint: Any) -> None:
        """Replace the generic layout with a domain's (saved in run.rrd, shown on opening it)."""
        if self.rec is not None and not self._closed:
            self.rec.send_blueprint(blueprint)

    def attachment(self, key: str, factory: Callable[[], A]) -> A:
        """The run's one object under ``key`` (a domain logger), made by ``factory`` on first use."""
        with self._lock:
            if key not in self._attachments:
                self._attachments[key] = factory()
            return self._attachments[key]

    def on_close(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` before the recording is closed (flush buffered telemetry)."""
        with self._lock:
            self._closers.append(fn)

    def log_text(self, text: str, level: str = "INFO", state: str | None = None, entity: str = "mission/log") -> None:
        self.log(entity, rr.TextLog(f"[{state}] {text}" if state else text, level=LEVELS.get(level, rr.TextLogLevel.INFO)))

    # -- summary ----------------------------------------------------------------------------
    def set_section(self, key: str, value: Any) -> None:
        """Add a domain section (``targets``, ``registration``, ...) to summary.json."""
        with self._lock:
            setattr(self.summary, key, _jsonable(value))
            self.write_summary()

    def write_summary(self) -> None:
        with self._lock:
            tmp = self.run_dir / "summary.json.tmp"
            tmp.write_text(self.summary.model_dump_json(indent=2))
            tmp.replace(self.run_dir / "summary.json")

    def close(self) -> None:
        """Finish every file; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self.write_summary()
            for fn in self._closers:
                try:
                    fn()
                except Exception as exc:  # a logger's bug must not lose the files
                    self.event("error", where="recording", error=f"{type(exc).__name__}: {exc}")
            if self.rec is not None:
                try:
                    self.rec.flush()
                except RuntimeError as exc:  # an unreachable live viewer; run.rrd is still complete
                    self.event("error", where="recording", error=str(exc))
                self.rec.disconnect()
            self._closed = True
            self._events.close()
