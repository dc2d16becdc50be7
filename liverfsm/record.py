"""The run directory: events.jsonl, summary.json, the rerun recording, mission.yaml, checkpoints.

Everything is written as it happens (events line-buffered, the summary after every state),
so a run that stops early still leaves a record a person can read and a tool can parse.

A write that fails (disk full, an I/O error) never raises into the run: the recorder keeps
every file parseable (a partly written events line is cut back, summary.json is replaced
atomically), frees the space it reserved at the start (:data:`RESERVE_BYTES`) so the final
summary and events (and, at close, run.rrd's footer) still fit, and reports the failure once through ``on_write_error`` (the
engine treats it as a fault: the safe state runs, exit 1). Closing is bounded
(:data:`CLOSE_TIMEOUT_S`) and checks run.rrd with ``rerun rrd verify``: :meth:`close` returns
what could not be finished, and a run with an invalid recording is never a success.

The recording has three time lines: ``mission_time`` (the mission clock, virtual on the sim),
``step`` (the events.jsonl sequence number of the last engine event; a state's own ``log``
messages do not advance it) and ``frame`` (a sequence a domain logger advances
per sensor frame with :meth:`RunRecorder.next_frame`). Domain code adds its own loggers with
:meth:`RunRecorder.attachment` and flushes them at the end through :meth:`RunRecorder.on_close`.
"""

from __future__ import annotations

import datetime as dt
import errno
import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, TypeVar

import rerun as rr
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.blueprint import default_blueprint

A = TypeVar("A")
M = TypeVar("M", bound=BaseModel)
Outcome = Literal["success", "failure", "aborted", "running"]
RESERVE_BYTES = 1 << 20  # freed on the first failed write, for the final summary and events
RESERVE_FILE = ".reserve"
CLOSE_TIMEOUT_S = 30.0  # flushing and disconnecting the recording; then it is given up as invalid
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
    """summary.json: the run as the engine sees it, and the domain's sections.

    The core declares no domain field. A section is a model owned by the module that writes it
    (``ctx.report("registration", RegistrationReport(...))``; the run's observers may extend
    it), stored under its key after the core's fields, in the order the states reported them;
    a reader gets it back as a model with :meth:`section` or :meth:`section_list`.
    """

    model_config = ConfigDict(extra="allow")

    mission: str
    outcome: Outcome = "running"
    final_state: str | None = None
    reason: str | None = None
    exit_code: int | None = None
    backend: str = ""
    backend_options: dict[str, Any] = Field(
        default_factory=dict, description="the backend's command-line options, with the values it resolved (the sim: seed, profile, faults)"
    )
    started: str = Field(default_factory=utc_now)
    ended: str | None = None
    wall_s: float | None = None
    mission_time_s: float | None = None
    resumed_from: str | None = None
    states: list[StateRecord] = Field(default_factory=list)
    trips: list[dict[str, Any]] = Field(default_factory=list)
    recording_problem: str | None = Field(None, description="why a run file could not be finished (run.rrd, events)")

    def sections(self) -> dict[str, Any]:
        """The domain sections as stored (JSON values), in the order they were reported."""
        return dict(self.model_extra or {})

    def section(self, key: str, model: type[M]) -> M | None:
        """Section ``key`` read back as ``model`` (its writer's model, or one extending it); None if not reported.

        ValueError (pydantic's, naming the fields) if the stored section is not one.
        """
        doc = self.sections().get(key)
        return None if doc is None else model.model_validate(doc)

    def section_list(self, key: str, model: type[M]) -> list[M]:
        """A section that is a list of models (``targets``), each read back as ``model``; [] if not reported."""
        docs = self.sections().get(key)
        if docs is None:
            return []
        if not isinstance(docs, list):
            raise ValueError(f"summary section {key!r} is a {type(docs).__name__}, not a list")
        return [model.model_validate(doc) for doc in docs]


LOCK_FILE = ".lock"


class RunDirError(Exception):
    """The run directory cannot be used: not a directory, not writable, not empty, or in use."""


class RunDirLock:
    """An exclusive ``flock`` on RUN_DIR/.lock, held while a run writes there (released on exit)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def lock_run_dir(run_dir: Path) -> RunDirLock:
    """Create (or take) an empty run directory and lock it; RunDirError names why not.

    Two runs racing into one ``--out`` would interleave their events and corrupt run.rrd:
    the second finds the lock taken (or the directory no longer empty) and is refused.
    """
    import fcntl

    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: the output path exists and is not a directory")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise RunDirError(f"{run_dir}: cannot create the run directory: {exc.strerror or exc}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RunDirError(f"{run_dir}: another run is writing to this directory") from None
    if any(p.name != LOCK_FILE for p in run_dir.iterdir()):
        os.close(fd)
        raise RunDirError(f"{run_dir}: output directory is not empty")
    return RunDirLock(fd)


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
        self._events_fd = os.open(self.run_dir / "events.jsonl", os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._reserve()
        self.write_error: str | None = None  # the first failed write
        self._rrd_problem: str | None = None  # why run.rrd is not valid, found at close
        self.on_write_error: Callable[[str], None] | None = None
        self._seq = 0  # events.jsonl's last sequence number
        self._step = 0  # the recording's step: the seq of the last event that advanced it
        self._frame = 0
        self._closed = False
        self._recording_done = False  # run.rrd closed (finish_recording)
        self._attachments: dict[str, Any] = {}
        self._closers: list[Callable[[], None]] = []
        self.rec: rr.RecordingStream | None = None
        self._rrd_path = self.run_dir / "run.rrd" if record else None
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
    def event(self, kind: str, advance_step: bool = True, **fields: Any) -> dict[str, Any]:
        """Append one event to events.jsonl; the recording's ``step`` becomes its ``seq`` unless
        ``advance_step`` is False (a state's log message: the state's records keep one step)."""
        with self._lock:
            self._seq += 1
            if advance_step:
                self._step = self._seq
            record = {"seq": self._seq, "t_s": round(self._now(), 6), "utc": utc_now(), "kind": kind}
            record.update({k: _jsonable(v) for k, v in fields.items()})
            if not self._closed:
                self._append_line(json.dumps(record) + "\n")
            return record

    def _append_line(self, line: str) -> None:
        """One whole events line or nothing: a short write is cut back so every line parses."""
        data = line.encode("utf-8")
        try:
            start = os.fstat(self._events_fd).st_size
        except OSError as exc:
            self._failed(f"events.jsonl: {exc}")
            return
        written = 0
        try:
            while written < len(data):
                n = os.write(self._events_fd, data[written:])
                if n <= 0:
                    raise OSError(errno.EIO, "short write")
                written += n
        except OSError as exc:
            try:
                os.ftruncate(self._events_fd, start)
            except OSError:
                pass
            self._failed(f"events.jsonl: {exc.strerror or exc}")
            if self._release_reserve():  # try once more in the freed space: the event is kept
                try:
                    os.write(self._events_fd, data)
                except OSError:
                    os.ftruncate(self._events_fd, start)

    def _reserve(self) -> None:
        try:
            with open(self.run_dir / RESERVE_FILE, "wb") as fh:
                os.posix_fallocate(fh.fileno(), 0, RESERVE_BYTES)
        except OSError:  # no room even for the reserve: the first write will say so
            pass

    def _release_reserve(self) -> bool:
        try:
            (self.run_dir / RESERVE_FILE).unlink()
            return True
        except OSError:
            return False

    def _failed(self, detail: str) -> None:
        """Note a failed write once and tell the engine (which routes the run to its safe state)."""
        if self.write_error is not None:
            return
        self.write_error = detail
        self._release_reserve()
        if self.on_write_error is not None:
            self.on_write_error(detail)

    def time(self, t_s: float | None = None) -> None:
        """Set the recording's time lines to now (or ``t_s``): mission clock, event and frame sequences."""
        if self.rec is not None:
            self.rec.set_time("mission_time", duration=self._now() if t_s is None else t_s)
            self.rec.set_time("step", sequence=self._step)
            self.rec.set_time("frame", sequence=self._frame)

    @property
    def recording(self) -> bool:
        """True while a rerun stream is open (False with ``--no-record`` and after close)."""
        return self.rec is not None and not self._recording_done

    def next_frame(self) -> int:
        """Advance the ``frame`` time line (one per sensor frame a domain logger records)."""
        with self._lock:
            self._frame += 1
            return self._frame

    def log(self, entity: str, archetype: Any, static: bool = False, t_s: float | None = None) -> None:
        """Log to the recording at the current mission time, or at ``t_s`` (no-op without recording)."""
        if self.rec is None or self._recording_done:
            return
        with self._lock:
            try:
                self.time(t_s)
                self.rec.log(entity, archetype, static=static)
            except Exception as exc:  # a recording error must not take the run down
                self._failed(f"run.rrd: {type(exc).__name__}: {exc}")

    def send_columns(self, entity: str, times_s: Iterable[float], columns: Iterable[Any]) -> None:
        """Log many rows at once (telemetry): one per mission time, at the current step and frame."""
        if self.rec is None or self._recording_done:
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
        if self.rec is not None and not self._recording_done:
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
        """Add (or replace) a domain section (``targets``, ``registration``, ...) in summary.json.

        ``key`` must not be one of the core's fields (ValueError): a section never overwrites
        what the engine records."""
        if key in Summary.model_fields:
            raise ValueError(f"{key!r} is a field of the run's summary, not a section name")
        with self._lock:
            setattr(self.summary, key, _jsonable(value))
            self.write_summary()

    def write_summary(self) -> None:
        """Replace summary.json atomically; a failure is reported, never raised (the old file stays)."""
        with self._lock:
            tmp = self.run_dir / "summary.json.tmp"
            text = self.summary.model_dump_json(indent=2)
            for _ in range(2):
                try:
                    tmp.write_text(text)
                    tmp.replace(self.run_dir / "summary.json")
                    return
                except OSError as exc:
                    try:
                        tmp.unlink()
                    except OSError:
                        pass
                    self._failed(f"summary.json: {exc.strerror or exc}")
                    if not self._release_reserve():
                        return

    def finish_recording(self) -> str | None:
        """Flush the domain loggers, close run.rrd and verify it; what is wrong with the run's files
        (None: all valid). Safe to call twice; the engine calls it before its last event, so
        ``run_finished`` and summary.json carry the final exit status. Later logs are dropped."""
        with self._lock:
            if self._recording_done:
                return self._problem()
            for fn in self._closers:
                try:
                    fn()
                except Exception as exc:  # a logger's bug must not lose the files
                    self.event("error", where="recording", error=f"{type(exc).__name__}: {exc}")
            self._recording_done = True
            self._release_reserve()  # room for the recording's last chunks and footer on a nearly full disk
            if self.rec is not None:
                self._rrd_problem = self._close_recording()
                if self._rrd_problem is not None:
                    self.event("error", where="recording", error=self._rrd_problem)
            problem = self._problem()
            if problem is not None:
                self.summary.recording_problem = problem
            return problem

    def close(self) -> str | None:
        """Finish every file; safe to call twice. Returns what could not be finished (None: all valid)."""
        with self._lock:
            if self._closed:
                return self._problem()
            problem = self.finish_recording()
            self.write_summary()
            self._closed = True
            try:
                os.close(self._events_fd)
            except OSError:
                pass
            self._release_reserve()
            return problem

    def _problem(self) -> str | None:
        if self._rrd_problem is not None:
            return self._rrd_problem
        return f"a run file could not be written ({self.write_error})" if self.write_error else None

    def _close_recording(self) -> str | None:
        """Flush and disconnect within CLOSE_TIMEOUT_S, then check run.rrd; why it is invalid, or None."""
        assert self.rec is not None
        rec = self.rec
        box: dict[str, BaseException] = {}

        def finish() -> None:
            try:
                rec.flush(timeout_sec=CLOSE_TIMEOUT_S)
            except BaseException as exc:  # a file sink that failed, an unreachable live viewer
                box["flush"] = exc
            try:
                rec.disconnect()
            except BaseException as exc:
                box["disconnect"] = exc

        worker = threading.Thread(target=finish, name="recorder-close", daemon=True)
        worker.start()
        worker.join(CLOSE_TIMEOUT_S + 5.0)
        if worker.is_alive():
            return f"run.rrd: the recording did not close within {CLOSE_TIMEOUT_S:g} s; it is invalid"
        if "flush" in box:
            self.event("error", where="recording", error=f"flush: {box['flush']}")
        return verify_recording(self._rrd_path) if self._rrd_path is not None else None


def verify_recording(path: Path, timeout_s: float | None = None) -> str | None:
    """``rerun rrd verify PATH`` (the CLI installed with rerun-sdk): None if valid, else why not.

    It reads the whole file (about 20 MB/s on a loaded 2-core machine): the default timeout
    is CLOSE_TIMEOUT_S plus a second per 10 MB.
    """
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.exists():
        return None  # no verifier installed beside this interpreter: nothing more to check
    if not path.is_file():
        return f"{path.name}: missing"
    if timeout_s is None:
        timeout_s = CLOSE_TIMEOUT_S + path.stat().st_size / 10e6
    try:
        proc = subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{path.name}: could not be verified ({type(exc).__name__})"
    if proc.returncode != 0:
        lines = [ln.strip() for ln in (proc.stderr + proc.stdout).splitlines() if ln.strip()]
        why = next((ln for ln in lines if "rrd" in ln.lower() or "error" in ln.lower()), lines[0] if lines else "invalid")
        return f"{path.name} is invalid: {why[:200]}"
    return None
