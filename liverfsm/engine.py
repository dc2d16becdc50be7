"""The engine: a checked mission run as a ``transitions`` state machine.

Each state runs in a worker thread bound to its own cancel token. Timeouts (on the mission
clock and on the wall clock), watchdog trips and signals cancel that token, so the state's
next driver call raises; a state that does not stop within the grace period is abandoned
(its token stays cancelled, so it cannot drive anything) and the mission routes to its safe
state. Outcomes pick transitions; listed outcomes retry with backoff; an exception or an
undeclared outcome is recorded and aborts to the safe state, which runs with the watchdogs
disarmed (trips are still recorded) under a timeout of its own.
"""

from __future__ import annotations

import hashlib
import json
import signal
import threading
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from transitions import Machine

from liverfsm.backend import Resources, RunOptions
from liverfsm.cancel import CancelReason, CancelScope, CancelToken, Cancelled
from liverfsm.context import CheckpointError, Context, load_values, save_values
from liverfsm.files import FileProblem, read_regular_text
from liverfsm.graph import graph_edges, graph_nodes
from liverfsm.guard import GuardError
from liverfsm.mission import GUARD_FAILED, TIMEOUT, LoadedMission
from liverfsm.observe import Observers, StateVisit
from liverfsm.operator import AutoApprove, Operator
from liverfsm.record import RunRecorder, StateRecord, Summary, utc_now
from liverfsm.watchdog import Trip, Watchdogs

EXIT_SUCCESS, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
# SIGHUP (a dropped SSH session) is handled like SIGTERM: the safe state runs, then exit 128 + 1
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}
CHECKPOINT_DIR = "checkpoint"


class Checkpoint(BaseModel):
    """checkpoint/state.json: where a resumed run continues, and the mission it belongs to."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mission: str = Field(max_length=200)
    mission_version: str = Field(max_length=200)
    mission_hash: str = Field(pattern=r"^[0-9a-f]{64}$", description="mission_identity() of the run that wrote it")
    completed: str = Field(max_length=200)
    outcome: str = Field(max_length=200)
    next_state: str = Field(max_length=200)
    t_s: float = Field(ge=0, le=1e7, description="mission clock (s); a run is hours, not centuries")
    snapshot: dict[str, Any] = {}


def mission_identity(mission: LoadedMission) -> str:
    """What binds a checkpoint to its mission: name, version, drivers and inputs (sha256).

    States, routes and params are left out on purpose: a resume may fix a param or stop
    elsewhere (``--set``), and the evaluation resumes one prefix with several variants; it
    may not swap the mission, the rig or the patient's data under a checkpoint.
    """
    m = mission.model
    doc = {"name": m.mission.name, "version": str(m.mission.version), "drivers": m.drivers.model_dump(mode="json"), "inputs": m.inputs}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


class RunResult(BaseModel):
    outcome: str
    final_state: str | None
    exit_code: int
    run_dir: str
    reason: str | None = None


@dataclass
class Attempt:
    outcome: str | None  # None when cancelled or failed
    reason: CancelReason | None = None


class _Model:
    """The object whose ``state`` transitions manages."""

    state: str


class Engine:
    """Runs one LoadedMission into one run directory."""

    def __init__(
        self,
        mission: LoadedMission,
        run_dir: Path,
        options: RunOptions | None = None,
        operator: Operator | None = None,
        record: bool = True,
        viewer: str | None = None,
        cancel_grace_s: float = 2.0,
        resume_from: Path | None = None,
        resume_at: str | None = None,
    ) -> None:
        """``resume_at`` (with ``resume_from``) starts the resumed run at that state instead of the
        checkpoint's ``next_state``: a run stopped early (say ``Acquire.on.done=Done``) can then be
        continued at ``Register``, and several resumes can share one prefix (the evaluation does)."""
        if resume_at is not None and resume_from is None:
            raise ValueError("resume_at needs resume_from")
        if resume_at is not None and resume_at not in mission.states:
            raise ValueError(f"resume_at: no state {resume_at!r} in mission {mission.name!r}")
        self.mission = mission
        self.run_dir = Path(run_dir)
        self.options = options or RunOptions(run_dir=self.run_dir)
        self.operator = operator or AutoApprove()
        self.cancel_grace_s = cancel_grace_s
        self.resume_from = resume_from
        self.resume_at = resume_at
        self.scope = CancelScope()
        self.summary = Summary(
            mission=mission.name,
            backend=mission.model.drivers.backend,
            backend_options=self.options.backend,
            resumed_from=str(resume_from) if resume_from else None,
        )
        self.recorder = RunRecorder(self.run_dir, self.summary, record=record, viewer=viewer)
        self.watchdogs = Watchdogs(
            [cls(label, params) for label, cls, params in mission.monitors], self.scope, on_trip=self._on_trip
        )
        self._signal: int | None = None
        self._in_safe_state = False
        self._safe_ran = False
        self._awaiting_operator = False
        self._abort: CancelReason | None = None
        self._routed_to_safe: str | None = None  # "State: outcome" that sent a run to its safe state
        self._input_keys: set[str] = set()
        self._model = _Model()
        self.machine = Machine(
            model=self._model,
            states=list(mission.states),
            transitions=[{"trigger": f"on_{t}", "source": s, "dest": d} for s, t, d in mission.transitions()],
            initial=mission.model.initial,
            queued=True,
            auto_transitions=False,
            ignore_invalid_triggers=False,
        )

    # -- public -----------------------------------------------------------------------------
    def run(self) -> RunResult:
        wall0 = time.monotonic()
        previous = self._install_signals()
        resources: Resources | None = None
        result: RunResult | None = None
        try:
            self.recorder.on_write_error = self._on_write_error
            self.recorder.event("run_started", mission=self.mission.name, run_dir=str(self.run_dir))
            self.recorder.log("mission/graph", graph_edges(self.mission), static=True)
            self.recorder.log("mission/graph", graph_nodes(self.mission))
            try:
                resources = self.mission.backend.open(
                    self.mission.backend_settings, self.options, self.scope, self.watchdogs
                )
            except (ValueError, FileNotFoundError) as exc:  # bad settings or options: one line, exit 2
                result = self._finish("aborted", None, f"backend: {one_line(exc)}", EXIT_BAD_INPUT, wall0)
                return result
            self.recorder.set_clock(resources.clock.now)
            observers = Observers.attach(resources)
            ctx = Context(resources.clock, self.scope, self.recorder, resources, observers=observers)
            observers.bind(ctx, resources)
            try:
                start = self._prepare(ctx, resources)
            except BadInput as exc:
                self.recorder.event("bad_input", error=str(exc))
                result = self._finish("aborted", None, str(exc), EXIT_BAD_INPUT, wall0)
                return result
            result = self._loop(ctx, resources, start, wall0)
            return result
        except BaseException as exc:  # never leave files unfinished
            self.recorder.event("error", where="engine", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            result = self._finish("aborted", getattr(self._model, "state", None), f"engine error: {exc}", EXIT_FAILURE, wall0)
            return result
        finally:
            if resources is not None:
                try:
                    resources.close()
                except Exception as exc:  # a failing close must not hide the run's result
                    self.recorder.event("error", where="close", error=str(exc))
            self._restore_signals(previous)
            self.recorder.close()

    # -- setup ------------------------------------------------------------------------------
    def _prepare(self, ctx: Context, resources: Resources) -> str:
        defaults = resources.default_inputs()
        loaded: dict[str, Any] = {}
        self._input_keys = set(self.mission.inputs) | set(defaults)
        for key in self._input_order():
            cls, spec = self.mission.inputs[key]
            try:
                loaded[key] = cls.load(spec, self.mission.base_dir, resources, loaded)
            except (ValueError, OSError, RuntimeError, RecursionError) as exc:
                raise BadInput(self.mission.document.problem(("inputs", key), one_line(exc)[:300]).format()) from None
            ctx.set(key, loaded[key])
        for key, value in defaults.items():
            if key not in ctx:
                ctx.set(key, value)
        start = self.mission.model.initial
        if self.resume_from is not None:
            point, values = self._read_checkpoint(self.resume_from / CHECKPOINT_DIR)
            for key, value in values.items():
                ctx.set(key, value)
            try:
                resources.restore(point.snapshot)
            except (ValueError, TypeError, KeyError) as exc:
                raise BadInput(f"{self.resume_from / CHECKPOINT_DIR / 'state.json'}:1: snapshot: {one_line(exc)[:200]}") from None
            start = point.next_state if self.resume_at is None else self.resume_at
            self.machine.set_state(start)
            self.recorder.event("resumed", from_run=str(self.resume_from), after=point.completed, outcome=point.outcome, at=start)
        return start

    def _input_order(self) -> list[str]:
        """Inputs in mission order, except that one loads after those it names in ``after``
        (targets after the CT and label map), so cross-checks never depend on key order."""
        order: list[str] = []
        pending = list(self.mission.inputs)

        def visit(key: str, trail: tuple[str, ...]) -> None:
            if key in order or key in trail:
                return
            cls = self.mission.inputs[key][0]
            for dep in getattr(cls, "after", ()):
                if dep in self.mission.inputs:
                    visit(dep, (*trail, key))
            order.append(key)

        for key in pending:
            visit(key, ())
        return order

    def _read_checkpoint(self, folder: Path) -> tuple[Checkpoint, dict[str, Any]]:
        """The checkpoint, refused (BadInput, exit 2) unless it is this mission's and holds only
        what this mission's states write, every model validated."""
        where = folder / "state.json"
        try:
            point = Checkpoint.model_validate_json(read_regular_text(where))
        except FileProblem as exc:
            raise BadInput(str(exc)) from None
        except ValidationError as exc:
            raise BadInput(f"{where}:1: {one_line(exc)[:300]}") from None
        m = self.mission.model
        mine = (m.mission.name, str(m.mission.version), mission_identity(self.mission))
        theirs = (point.mission, point.mission_version, point.mission_hash)
        if theirs != mine:
            what = "mission" if theirs[:2] != mine[:2] else "drivers or inputs"
            raise BadInput(
                f"{where}:1: checkpoint of mission {point.mission!r} version {point.mission_version!r} does not match "
                f"{m.mission.name!r} version {m.mission.version!r} (the {what} differ)"
            )
        for name in (point.next_state,) if self.resume_at is None else ():
            if name not in self.mission.states:
                raise BadInput(f"{where}:1: state {name[:60]!r} is not in mission {m.mission.name!r}")
        writes = {k for rs in self.mission.states.values() if rs.plugin for k in rs.plugin.writes} - self._input_keys
        ignored: list[str] = []
        try:
            values = load_values(folder, allowed=writes, refused=self._input_keys, ignored=ignored)
        except (CheckpointError, FileProblem, ValidationError, ValueError, OSError, RuntimeError) as exc:
            text = one_line(exc)
            raise BadInput(text[:300] if text.startswith(str(folder)) else f"{folder / 'context.json'}:1: {text[:300]}") from None
        if ignored:  # written by a state this mission does not have (a variant's plugin): not restored
            self.recorder.event("checkpoint_keys_ignored", keys=[k[:80] for k in ignored[:20]], count=len(ignored))
        return point, values

    # -- the loop ---------------------------------------------------------------------------
    def _loop(self, ctx: Context, resources: Resources, start: str, wall0: float) -> RunResult:
        """Run states until a terminal. Whatever raises here (a checkpoint or summary write, a
        transition, a driver hook) still routes the run through its safe state, once."""
        current = start
        while True:
            try:
                step = self._step(ctx, resources, current, wall0)
            except Exception as exc:
                detail = f"engine error in {current}: {type(exc).__name__}: {one_line(exc)[:300]}"
                self.recorder.event("error", where="engine", state=current, error=detail, traceback=traceback.format_exc())
                if self._safe_ran or current == self.mission.model.safe_state:
                    return self._finish("aborted", current, detail, EXIT_FAILURE, wall0)
                self._abort = self._abort or CancelReason(kind="error", detail=detail)
                current = self._goto_safe(current, "error")
                continue
            if isinstance(step, RunResult):
                return step
            current = step

    def _goto_safe(self, current: str, why: str) -> str:
        safe = self.mission.model.safe_state
        self.machine.set_state(safe)
        self.recorder.event("transition", source=current, trigger=why, dest=safe)
        self.recorder.log("mission/graph", graph_nodes(self.mission, safe))
        return safe

    def _step(self, ctx: Context, resources: Resources, current: str, wall0: float) -> "str | RunResult":
        """Run state ``current``; the next state's name, or the run's result at a terminal."""
        m = self.mission.model
        rs = self.mission.states[current]
        spec = rs.spec
        if spec.terminal is not None:
            outcome = "aborted" if self._abort is not None else spec.terminal
            code = EXIT_SUCCESS if outcome == "success" else EXIT_FAILURE
            self.recorder.event("terminal", state=current, terminal=spec.terminal)
            # a failure names why: the abort, else the outcome that routed the run to its safe state
            reason = self._abort.detail if self._abort else self._routed_to_safe if spec.terminal == "failure" else None
            return self._finish(outcome, current, reason, code, wall0)
        is_safe = current == m.safe_state
        if self._safe_ran and not is_safe:  # validation forbids it; never move again after the safe state
            return self._finish("aborted", current, f"the safe state routed to {current}, which is not a terminal", EXIT_FAILURE, wall0)
        if (self._abort is not None or self._signal is not None) and not is_safe:
            # a fault or signal between states (a write failure, a signal during a transition)
            self._abort = self._abort or CancelReason(kind="signal", detail=f"{_signal_name(self._signal)} received")
            return self._goto_safe(current, "abort")
        if spec.approve and not is_safe and not self._approved(current, spec.description or (spec.plugin or "")):
            self._abort = CancelReason(kind="operator", detail=f"operator declined {current}")
            self.recorder.event("operator_declined", state=current)
            return self._fire("abort", current)
        record = StateRecord(name=current, started=utc_now(), started_s=resources.clock.now())
        wall_entered = time.monotonic()
        self.summary.states.append(record)
        if is_safe:
            self._safe_ran = True
        visit = StateVisit(current, rs.plugin, started_s=record.started_s)
        if ctx.observers is not None:
            ctx.observers.state_entered(ctx, visit)
        trigger, reason = self._run_state(ctx, resources, current, record, is_safe)
        record.ended, record.ended_s = utc_now(), resources.clock.now()
        record.duration_s = record.ended_s - record.started_s
        record.wall_s = time.monotonic() - wall_entered
        record.outcome = trigger if reason is None or trigger != "abort" else f"abort ({reason.kind})"
        record.reason = reason.detail if reason else None
        if ctx.observers is not None:  # the observers score the visit (liverfsm/observe.py)
            ctx.observers.state_exited(ctx, replace(visit, outcome=record.outcome, ended_s=record.ended_s))
        self.recorder.event("state_left", state=current, outcome=record.outcome, attempts=record.attempts, duration_s=record.duration_s)
        self.recorder.write_summary()
        if is_safe and trigger == "abort":  # the safe state itself failed: stop here
            return self._finish("aborted", current, reason.detail if reason else "safe state failed", EXIT_FAILURE, wall0)
        if trigger == "abort" and self._abort is None:
            self._abort = reason
        if trigger != "abort" and not is_safe and self._abort is not None:
            trigger = "abort"  # a write failure or a signal landed while the state finished
        nxt = self._fire(trigger, current)
        if nxt == m.safe_state and not is_safe and self._abort is None and self._routed_to_safe is None:
            self._routed_to_safe = f"{current}: {record.outcome}"
        if trigger != "abort" and not is_safe:
            self._checkpoint(ctx, resources, current, trigger, nxt)
        return nxt

    def _fire(self, trigger: str, current: str) -> str:
        self._model.trigger(f"on_{trigger}")
        nxt = self._model.state
        self.recorder.event("transition", source=current, trigger=trigger, dest=nxt)
        self.recorder.log("mission/state", _graph_doc(f"**{nxt}**  (from {current} on {trigger})"))
        self.recorder.log("mission/graph", graph_nodes(self.mission, nxt))
        self.recorder.log_text(f"{current} --{trigger}--> {nxt}", level="WARN" if trigger in ("abort", "exhausted") else "INFO")
        return nxt

    def _run_state(
        self, ctx: Context, resources: Resources, name: str, record: StateRecord, is_safe: bool
    ) -> tuple[str, CancelReason | None]:
        """Run a state with its retries; return the trigger to fire and why, if aborted."""
        rs = self.mission.states[name]
        spec = rs.spec
        retry = spec.retry
        attempt = 0
        while True:
            attempt += 1
            record.attempts = attempt
            result = self._attempt(ctx, resources, name, attempt, is_safe)
            if result.outcome is None:
                reason = result.reason or CancelReason(kind="error", detail="no outcome")
                if reason.kind == "timeout" and not is_safe:
                    outcome = TIMEOUT
                else:
                    return "abort", reason
            else:
                outcome = result.outcome
            if is_safe:
                return outcome, None
            if retry is not None and outcome in retry.on:
                if attempt <= retry.max:
                    delay = retry.delay_s(attempt)
                    self.recorder.event("retry", state=name, attempt=attempt + 1, after=outcome, backoff_s=delay)
                    self.recorder.log_text(f"retry {attempt + 1}/{retry.max + 1} of {name} after {outcome} (backoff {delay:g} s)", level="WARN")
                    stopped = self._backoff(resources, delay)
                    if stopped is not None:
                        return "abort", stopped
                    self._model.trigger("on_retry")
                    continue
                self.recorder.event("retries_exhausted", state=name, attempts=attempt, last=outcome)
                if retry.exhausted is None and outcome in spec.on:
                    return outcome, None  # the outcome's own route, now that retrying is over
                return "exhausted", None
            if outcome == TIMEOUT and TIMEOUT not in spec.on:
                return "abort", result.reason
            return outcome, None

    def _attempt(self, ctx: Context, resources: Resources, name: str, attempt: int, is_safe: bool) -> Attempt:
        rs = self.mission.states[name]
        assert rs.plugin is not None and rs.params is not None
        timeout = rs.spec.timeout_s or (self.mission.model.safe_timeout_s if is_safe else None)
        clock = resources.clock
        token = CancelToken(now=clock.now, deadline_s=clock.now() + timeout if timeout else None)
        if self._signal is not None and not is_safe:
            token.cancel(CancelReason(kind="signal", detail=f"signal {self._signal}"))
        self.scope.enter(token)
        self.watchdogs.armed = not is_safe
        self._in_safe_state = is_safe
        resources.on_state(name)
        self.recorder.event("state_entered", state=name, attempt=attempt, plugin=rs.spec.plugin, timeout_s=timeout)
        self.recorder.log("mission/state", _graph_doc(f"**{name}**  (attempt {attempt})"))
        self.recorder.log("mission/graph", graph_nodes(self.mission, name))
        instance = rs.plugin(name, rs.params)
        box: dict[str, Any] = {}

        def work() -> None:
            self.scope.bind_thread(token)
            ctx.bind(name, rs.plugin.writes, attempt)
            try:
                box["outcome"] = instance.run(ctx)
            except Cancelled as exc:
                box["cancelled"] = exc.reason
            except BaseException as exc:  # a plugin's bug must not take the run down
                box["error"] = exc
                box["traceback"] = traceback.format_exc()
            finally:
                ctx.bind(None, None)

        wall0 = time.monotonic()
        worker = threading.Thread(target=work, name=f"state-{name}", daemon=True)
        worker.start()
        cancelled_at: float | None = None
        while worker.is_alive():
            worker.join(0.005)
            now = time.monotonic()
            if timeout is not None and now - wall0 > timeout:
                token.cancel(CancelReason(kind="timeout", detail=f"{name} ran past its {timeout:g} s timeout (wall clock)"))
            if token.is_cancelled():
                cancelled_at = cancelled_at or now
                if now - cancelled_at > self.cancel_grace_s:
                    self.recorder.event("abandoned", state=name, grace_s=self.cancel_grace_s, reason=token.reason.model_dump() if token.reason else None)
                    return Attempt(None, token.reason)
        wall = time.monotonic() - wall0
        if "error" in box:
            exc = box["error"]
            self.recorder.event("error", state=name, attempt=attempt, error=f"{type(exc).__name__}: {exc}", traceback=box["traceback"])
            self.recorder.log_text(f"{name} raised {type(exc).__name__}: {exc}", level="ERROR")
            return Attempt(None, CancelReason(kind="error", detail=f"{name}: {type(exc).__name__}: {exc}"))
        if "cancelled" in box or "outcome" not in box:
            reason = box.get("cancelled") or token.reason or CancelReason(kind="error", detail="stopped")
            self.recorder.event("cancelled", state=name, attempt=attempt, reason=reason)
            self.recorder.log_text(f"{name} stopped: {reason.kind}: {reason.detail}", level="WARN")
            return Attempt(None, reason)
        outcome = box["outcome"]
        if outcome not in rs.plugin.outcomes:
            detail = f"{name} returned {outcome!r}, which plugin {rs.spec.plugin!r} does not declare"
            self.recorder.event("error", state=name, error=detail)
            return Attempt(None, CancelReason(kind="error", detail=detail))
        if token.is_cancelled() and token.reason is not None and token.reason.kind != "timeout":
            # a signal or trip that landed after the work finished still aborts
            return Attempt(None, token.reason)
        if rs.guard is not None:
            try:
                ok = rs.guard.evaluate(ctx.get)
            except Exception as exc:  # GuardError, a missing key, anything: the safe state runs
                text = str(exc) if isinstance(exc, (GuardError, KeyError)) else f"{type(exc).__name__}: {one_line(exc)[:200]}"
                self.recorder.event("error", state=name, error=f"guard: {text}")
                return Attempt(None, CancelReason(kind="error", detail=f"{name} guard: {text}"))
            self.recorder.event("guard", state=name, guard=rs.guard.text, value=ok)
            if not ok:
                outcome = GUARD_FAILED
        self.recorder.event("outcome", state=name, attempt=attempt, outcome=outcome, wall_s=wall)
        return Attempt(outcome, None)

    def _backoff(self, resources: Resources, delay_s: float) -> CancelReason | None:
        """Wait on the mission clock; a signal or trip during the wait aborts."""
        token = CancelToken()
        if self._signal is not None:
            return CancelReason(kind="signal", detail=f"signal {self._signal}")
        self.scope.enter(token)
        end = resources.clock.now() + delay_s
        while resources.clock.now() < end:
            if token.is_cancelled():
                return token.reason
            resources.clock.sleep(min(0.05, end - resources.clock.now()))
        return token.reason

    def _approved(self, name: str, description: str) -> bool:
        self.recorder.event("approval_requested", state=name)
        self._awaiting_operator = True
        try:
            ok = self.operator.approve(name, description)
        except _OperatorInterrupted:
            ok = False
        finally:
            self._awaiting_operator = False
        self.recorder.event("approval", state=name, approved=ok)
        return ok

    # -- checkpoints, watchdogs, signals ----------------------------------------------------
    def _checkpoint(self, ctx: Context, resources: Resources, completed: str, outcome: str, nxt: str) -> None:
        m = self.mission.model
        point = Checkpoint(
            mission=m.mission.name,
            mission_version=str(m.mission.version),
            mission_hash=mission_identity(self.mission),
            completed=completed,
            outcome=outcome,
            next_state=nxt,
            t_s=resources.clock.now(),
            snapshot=resources.snapshot(),
        )
        # inputs are reloaded on resume; only what the states made is saved, with state.json, all or nothing
        values = {k: v for k, v in ctx.values().items() if k not in self._input_keys}
        save_values(values, self.run_dir / CHECKPOINT_DIR, also={"state.json": point.model_dump_json(indent=1)})
        self.recorder.event("checkpoint", completed=completed, next_state=nxt)

    def _on_write_error(self, detail: str) -> None:
        """A run file could not be written (disk full, I/O error): a fault like a watchdog trip."""
        if self._abort is None:
            self._abort = CancelReason(kind="write", detail=detail)
        if not self._in_safe_state:
            self.scope.cancel(CancelReason(kind="write", detail=detail))

    def _on_trip(self, trip: Trip) -> None:
        self.summary.trips.append(trip.model_dump())
        self.recorder.event("watchdog_trip", **trip.model_dump(), armed=self.watchdogs.armed)
        self.recorder.log_text(f"watchdog {trip.monitor}: {trip.value:g} over limit {trip.limit:g} {trip.detail}", level="ERROR")

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.recorder.event("signal", signal=_signal_name(signum), during_safe_state=self._in_safe_state)
        if self._signal is None:
            self._signal = signum
        if self._awaiting_operator:
            raise _OperatorInterrupted()
        if not self._in_safe_state:
            self.scope.cancel(CancelReason(kind="signal", detail=f"{_signal_name(signum)} received"))

    def _install_signals(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}
        # a SIGHUP already ignored (``nohup liverfsm run ...``) stays ignored: the user asked for that
        wanted = [s for s in STOP_SIGNALS if not (s == signal.SIGHUP and signal.getsignal(s) == signal.SIG_IGN)]
        return {s: signal.signal(s, self._on_signal) for s in wanted}

    def _restore_signals(self, previous: dict[int, Any]) -> None:
        for s, handler in previous.items():
            signal.signal(s, handler)

    def _finish(self, outcome: str, final_state: str | None, reason: str | None, code: int, wall0: float) -> RunResult:
        problem = self.recorder.finish_recording()
        if problem is not None:  # a run file that could not be written, a run.rrd that does not verify: never a success
            if code == EXIT_SUCCESS:
                outcome, code, reason = "failure", EXIT_FAILURE, problem
            reason = reason or problem
        if self._signal is not None:
            outcome, code = "aborted", EXIT_SIGNAL.get(signal.Signals(self._signal), 128 + self._signal)
        s = self.summary
        s.outcome, s.final_state, s.reason, s.exit_code = outcome, final_state, reason, code  # type: ignore[assignment]
        s.ended, s.wall_s = utc_now(), time.monotonic() - wall0
        s.mission_time_s = self.recorder.now()
        self.recorder.event("run_finished", outcome=outcome, final_state=final_state, reason=reason, exit_code=code)
        self.recorder.write_summary()
        return RunResult(outcome=outcome, final_state=final_state, exit_code=code, run_dir=str(self.run_dir), reason=reason)


def _signal_name(signum: int | None) -> str:
    try:
        return signal.Signals(signum).name if signum is not None else "signal"
    except ValueError:
        return f"signal {signum}"


def one_line(exc: BaseException) -> str:
    """A pydantic error (``--seed -1`` reaching the backend's settings) as one line, not a report."""
    if isinstance(exc, ValidationError):
        return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors())
    return " ".join(str(exc).split())


class BadInput(Exception):
    """An input that failed to load (located as file:line); the run stops before anything moves."""


class _OperatorInterrupted(Exception):
    """Ctrl-C while the operator prompt waits: treated as a refusal."""


def _graph_doc(text: str) -> Any:
    import rerun as rr

    return rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN)
