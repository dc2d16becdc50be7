"""The engine: a checked mission run as a ``transitions`` state machine.

The machine is built from the mission's one routing table (:func:`liverfsm.routes.routes`):
one ``on_<trigger>`` per route. Each state runs in a worker thread bound to its own cancel
token (:class:`liverfsm.runner.StateRunner`). Timeouts (on the mission clock and on the wall
clock), watchdog trips and signals cancel that token, so the state's next driver call
raises; a state that does not stop within the grace period is abandoned (its token stays
cancelled, so it cannot drive anything) and the mission routes to its safe state. An
attempt's outcome becomes a retry or a trigger by :func:`liverfsm.routes.retry_decision`;
an exception or an undeclared outcome is recorded and aborts to the safe state, which runs
with the watchdogs disarmed (trips are still recorded) under a timeout of its own.
Everything that happens is an :class:`~liverfsm.events.Event` to the run's sinks:
events.jsonl, the recording, stdlib logging (the states' messages) and whatever the caller
adds (``liverfsm run``'s terminal lines).

Where ``transitions`` does the work and where it does not:

* The transition event is the machine's own ``after`` callback on every route but the retry
  self-edges (a retry is its own ``retry`` event, recorded before the backoff).
* Guards are not ``conditions``. A false guard is an outcome of its own (``guard_failed``)
  that may retry the state or take its own route, and a guard that raises must send the run
  to its safe state; a false condition only leaves the machine where it is, and a raising one
  propagates out of ``trigger``. The engine evaluates the guard after the attempt, and the
  result picks the trigger.
* Timeouts are not ``transitions.extensions.states.Timeout``: that fires a timer thread that
  cannot stop the work; a cancel token makes the state's next driver call raise, and its
  deadline is on the mission clock (virtual on the sim), which no timer thread sees.
* The forced moves to the safe state (an engine error, which may strike in any state, and a
  fault between states) use ``set_state`` and record the same transition event.
"""

from __future__ import annotations

import signal
import threading
import time
import traceback
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Sequence

from pydantic import BaseModel
from transitions import EventData, Machine

from liverfsm.backend import Resources, RunOptions
from liverfsm.cancel import CancelReason, CancelScope
from liverfsm.checkpoint import CHECKPOINT_DIR, BadInput, Checkpoint, mission_identity, one_line, read_checkpoint, write_checkpoint
from liverfsm.context import Context
from liverfsm.events import Event, EventSink, JsonlSink, Sinks, StateLogging
from liverfsm.guard import GuardError
from liverfsm.mission import LoadedMission, ResolvedState
from liverfsm.observe import Observers, StateVisit
from liverfsm.operator import AutoApprove, Operator
from liverfsm.record import RunRecorder, StateRecord, Summary, utc_now
from liverfsm.rerun_sink import RerunSink
from liverfsm.routes import ABORT, EXHAUSTED, GUARD_FAILED, RETRY, TIMEOUT, retry_decision
from liverfsm.runner import Attempt, StateRunner
from liverfsm.watchdog import Trip, Watchdogs

__all__ = ["CHECKPOINT_DIR", "BadInput", "Checkpoint", "Engine", "RunResult", "mission_identity", "one_line"]

EXIT_SUCCESS, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
# SIGHUP (a dropped SSH session) is handled like SIGTERM: the safe state runs, then exit 128 + 1
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}


class RunResult(BaseModel):
    outcome: str
    final_state: str | None
    exit_code: int
    run_dir: str
    reason: str | None = None


class _Model:
    """The object whose ``state`` transitions manages (it adds ``trigger``)."""

    state: str
    trigger: Callable[[str], bool]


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
        sinks: Sequence[EventSink] = (),
    ) -> None:
        """``resume_at`` (with ``resume_from``) starts the resumed run at that state instead of the
        checkpoint's ``next_state``: a run stopped early (say ``Acquire.on.done=Done``) can then be
        continued at ``Register``, and several resumes can share one prefix (the evaluation does).
        ``sinks`` hear every event after events.jsonl, the recording and logging have."""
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
        self.events = Sinks([JsonlSink(self.recorder), RerunSink(self.recorder, mission), StateLogging(), *sinks])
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
        self.machine = self._machine()
        # what a run holds once its backend is open (run() sets them)
        self._resources: Resources
        self._ctx: Context
        self._runner: StateRunner

    def _machine(self) -> Machine:
        """The state machine of the routing table: ``on_<trigger>`` per route, the transition
        event recorded by the ``after`` callback (not on retries: they have their own event)."""
        return Machine(
            model=self._model,
            states=list(self.mission.states),
            transitions=[
                {"trigger": f"on_{r.trigger}", "source": r.source, "dest": r.dest, "after": None if r.trigger == RETRY else self._moved}
                for r in self.mission.routes()
            ],
            initial=self.mission.model.initial,
            queued=True,
            auto_transitions=False,
            ignore_invalid_triggers=False,
            send_event=True,
        )

    def _emit(self, kind: str, text: str | None = None, level: str = "INFO", **fields: Any) -> None:
        self.events.emit(Event(kind, fields, text, level, self.recorder.now()))

    # -- public -----------------------------------------------------------------------------
    def run(self) -> RunResult:
        wall0 = time.monotonic()
        previous = self._install_signals()
        resources: Resources | None = None
        try:
            self.recorder.on_write_error = self._on_write_error
            self._emit("run_started", mission=self.mission.name, run_dir=str(self.run_dir))
            try:
                resources = self.mission.backend.open(self.mission.backend_settings, self.options, self.scope, self.watchdogs)
            except (ValueError, FileNotFoundError) as exc:  # bad settings or options: one line, exit 2
                return self._finish("aborted", None, f"backend: {one_line(exc)}", EXIT_BAD_INPUT, wall0)
            self.recorder.set_clock(resources.clock.now)
            self._record_settings_used(resources)
            self._resources = resources
            observers = Observers.attach(resources)
            self._ctx = Context(resources.clock, self.scope, self.recorder, resources, events=self.events, observers=observers)
            observers.bind(self._ctx, resources)
            self._runner = StateRunner(self.scope, resources.clock, self.events, self.cancel_grace_s)
            try:
                start = self._prepare()
            except BadInput as exc:
                self._emit("bad_input", error=str(exc))
                return self._finish("aborted", None, str(exc), EXIT_BAD_INPUT, wall0)
            return self._loop(start, wall0)
        except BaseException as exc:  # never leave files unfinished
            self._emit("error", where="engine", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            return self._finish("aborted", getattr(self._model, "state", None), f"engine error: {exc}", EXIT_FAILURE, wall0)
        finally:
            if resources is not None:
                try:
                    resources.close()
                except Exception as exc:  # a failing close must not hide the run's result
                    self._emit("error", where="close", error=str(exc))
            self._restore_signals(previous)
            self.recorder.close()

    def _record_settings_used(self, resources: Resources) -> None:
        """summary.json's backend options with the values the backend resolved (the sim's seed and
        profile also when the command line gave none; ``Resources.settings_used``, empty by default)."""
        settings = resources.settings_used()
        if settings:
            self.summary.backend_options = {**self.summary.backend_options, **settings}

    # -- setup ------------------------------------------------------------------------------
    def _prepare(self) -> str:
        ctx, resources = self._ctx, self._resources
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
        if self.resume_from is None:
            return self.mission.model.initial
        folder = self.resume_from / CHECKPOINT_DIR
        ignored: list[str] = []
        point, values = read_checkpoint(folder, self.mission, self._input_keys, self.resume_at is None, ignored)
        if ignored:  # written by a state this mission does not have (a variant's plugin): not restored
            self._emit("checkpoint_keys_ignored", keys=[k[:80] for k in ignored[:20]], count=len(ignored))
        for key, value in values.items():
            ctx.set(key, value)
        try:
            resources.restore(point.snapshot)
        except (ValueError, TypeError, KeyError) as exc:
            raise BadInput(f"{folder / 'state.json'}:1: snapshot: {one_line(exc)[:200]}") from None
        start = point.next_state if self.resume_at is None else self.resume_at
        self.machine.set_state(start)
        self._emit("resumed", from_run=str(self.resume_from), after=point.completed, outcome=point.outcome, at=start)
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

    # -- the loop ---------------------------------------------------------------------------
    def _loop(self, start: str, wall0: float) -> RunResult:
        """Run states until a terminal. Whatever raises here (a checkpoint or summary write, a
        transition, a driver hook) still routes the run through its safe state, once."""
        current = start
        while True:
            try:
                step = self._step(current, wall0)
            except Exception as exc:
                detail = f"engine error in {current}: {type(exc).__name__}: {one_line(exc)[:300]}"
                self._emit("error", where="engine", state=current, error=detail, traceback=traceback.format_exc())
                if self._safe_ran or current == self.mission.model.safe_state:
                    return self._finish("aborted", current, detail, EXIT_FAILURE, wall0)
                self._abort = self._abort or CancelReason(kind="error", detail=detail)
                current = self._goto_safe(current, "error")
                continue
            if isinstance(step, RunResult):
                return step
            current = step

    def _step(self, current: str, wall0: float) -> "str | RunResult":
        """Run state ``current``; the next state's name, or the run's result at a terminal."""
        m = self.mission.model
        spec = self.mission.states[current].spec
        if spec.terminal is not None:
            outcome = "aborted" if self._abort is not None else spec.terminal
            code = EXIT_SUCCESS if outcome == "success" else EXIT_FAILURE
            self._emit("terminal", state=current, terminal=spec.terminal)
            # a failure names why: the abort, else the outcome that routed the run to its safe state
            why = self._abort.detail if self._abort else self._routed_to_safe if spec.terminal == "failure" else None
            return self._finish(outcome, current, why, code, wall0)
        is_safe = current == m.safe_state
        if self._safe_ran and not is_safe:  # validation forbids it; never move again after the safe state
            return self._finish("aborted", current, f"the safe state routed to {current}, which is not a terminal", EXIT_FAILURE, wall0)
        if (self._abort is not None or self._signal is not None) and not is_safe:
            # a fault or signal between states (a write failure, a signal during a transition)
            self._abort = self._abort or CancelReason(kind="signal", detail=f"{_signal_name(self._signal)} received")
            return self._goto_safe(current, ABORT)
        if spec.approve and not is_safe and not self._approved(current, spec.description or (spec.plugin or "")):
            self._abort = CancelReason(kind="operator", detail=f"operator declined {current}")
            self._emit("operator_declined", state=current)
            return self._fire(ABORT)
        clock = self._resources.clock
        record = StateRecord(name=current, started=utc_now(), started_s=clock.now())
        wall_entered = time.monotonic()
        self.summary.states.append(record)
        if is_safe:
            self._safe_ran = True
        visit = StateVisit(current, self.mission.states[current].plugin, started_s=record.started_s)
        observers = self._ctx.observers
        if observers is not None:
            observers.state_entered(self._ctx, visit)
        trigger, reason = self._run_state(current, record, is_safe)
        record.ended, record.ended_s = utc_now(), clock.now()
        record.duration_s = record.ended_s - record.started_s
        record.wall_s = time.monotonic() - wall_entered
        record.outcome = trigger if reason is None or trigger != ABORT else f"abort ({reason.kind})"
        record.reason = reason.detail if reason else None
        if observers is not None:  # the observers score the visit (liverfsm/observe.py)
            observers.state_exited(self._ctx, replace(visit, outcome=record.outcome, ended_s=record.ended_s))
        self._emit("state_left", state=current, outcome=record.outcome, attempts=record.attempts, duration_s=record.duration_s)
        self.recorder.write_summary()
        if is_safe and trigger == ABORT:  # the safe state itself failed: stop here
            return self._finish("aborted", current, reason.detail if reason else "safe state failed", EXIT_FAILURE, wall0)
        if trigger == ABORT and self._abort is None:
            self._abort = reason
        if trigger != ABORT and not is_safe and self._abort is not None:
            trigger = ABORT  # a write failure or a signal landed while the state finished
        nxt = self._fire(trigger)
        if nxt == m.safe_state and not is_safe and self._abort is None and self._routed_to_safe is None:
            self._routed_to_safe = f"{current}: {record.outcome}"
        if trigger != ABORT and not is_safe:
            self._checkpoint(current, trigger, nxt)
        return nxt

    def _goto_safe(self, current: str, why: str) -> str:
        safe = self.mission.model.safe_state
        self.machine.set_state(safe)
        self._transition(current, why, safe)
        return safe

    def _fire(self, trigger: str) -> str:
        """Fire ``on_<trigger>``; the machine's ``after`` callback records the transition."""
        self._model.trigger(f"on_{trigger}")
        return self._model.state

    def _moved(self, event: EventData) -> None:
        """transitions' ``after`` callback of every route but the retry self-edges."""
        assert event.transition is not None and event.transition.dest is not None  # every route has a destination
        self._transition(event.transition.source, event.event.name.removeprefix("on_"), event.transition.dest)

    def _transition(self, source: str, trigger: str, dest: str) -> None:
        level = "WARN" if trigger in (ABORT, EXHAUSTED) else "INFO"
        self._emit("transition", f"{source} --{trigger}--> {dest}", level, source=source, trigger=trigger, dest=dest)

    def _run_state(self, name: str, record: StateRecord, is_safe: bool) -> tuple[str, CancelReason | None]:
        """Run a state with its retries; return the trigger to fire and why, if aborted."""
        spec = self.mission.states[name].spec
        attempt = 0
        while True:
            attempt += 1
            record.attempts = attempt
            result = self._attempt(name, attempt, is_safe)
            if result.outcome is not None:
                outcome = result.outcome
            elif result.reason is not None and result.reason.kind == "timeout" and not is_safe:
                outcome = TIMEOUT
            else:
                return ABORT, result.reason or CancelReason(kind="error", detail="no outcome")
            if is_safe:
                return outcome, None
            decision = retry_decision(spec, outcome, attempt)
            if decision.trigger != RETRY:
                if decision.exhausted:
                    self._emit("retries_exhausted", state=name, attempts=attempt, last=outcome)
                return decision.trigger, result.reason if decision.trigger == ABORT else None
            assert spec.retry is not None
            delay = decision.backoff_s
            text = f"retry {attempt + 1}/{spec.retry.max + 1} of {name} after {outcome} (backoff {delay:g} s)"
            self._emit("retry", text, "WARN", state=name, attempt=attempt + 1, after=outcome, backoff_s=delay)
            stopped = self._runner.backoff(delay, self._signal_stop())
            if stopped is not None:
                return ABORT, stopped
            self._model.trigger(f"on_{RETRY}")

    def _attempt(self, name: str, attempt: int, is_safe: bool) -> Attempt:
        """One attempt: its token, the state announced, the plugin run, the guard applied."""
        rs = self.mission.states[name]
        timeout = rs.spec.timeout_s or (self.mission.model.safe_timeout_s if is_safe else None)
        token = self._runner.enter(timeout, None if is_safe else self._signal_stop())
        self.watchdogs.armed = not is_safe
        self._in_safe_state = is_safe
        self._resources.on_state(name)
        self._emit("state_entered", state=name, attempt=attempt, plugin=rs.spec.plugin, timeout_s=timeout)
        result = self._runner.run(self._ctx, rs, attempt, token, timeout)
        if result.outcome is None:
            return result
        if rs.guard is not None:
            guarded = self._guard(rs)
            if isinstance(guarded, CancelReason):
                return Attempt(None, guarded, result.wall_s)
            if not guarded:
                result.outcome = GUARD_FAILED
        self._emit("outcome", state=name, attempt=attempt, outcome=result.outcome, wall_s=result.wall_s)
        return result

    def _guard(self, rs: ResolvedState) -> bool | CancelReason:
        """The state's guard on the context after its attempt; why not, if it cannot be evaluated."""
        assert rs.guard is not None
        try:
            ok = rs.guard.evaluate(self._ctx.get)
        except Exception as exc:  # GuardError, a missing key, anything: the safe state runs
            text = str(exc) if isinstance(exc, (GuardError, KeyError)) else f"{type(exc).__name__}: {one_line(exc)[:200]}"
            self._emit("error", state=rs.name, error=f"guard: {text}")
            return CancelReason(kind="error", detail=f"{rs.name} guard: {text}")
        self._emit("guard", state=rs.name, guard=rs.guard.text, value=ok)
        return ok

    def _signal_stop(self) -> CancelReason | None:
        """The cancel reason of a signal already received (it stops the next attempt or backoff at once)."""
        return CancelReason(kind="signal", detail=f"signal {self._signal}") if self._signal is not None else None

    def _approved(self, name: str, description: str) -> bool:
        self._emit("approval_requested", state=name)
        self._awaiting_operator = True
        try:
            ok = self.operator.approve(name, description)
        except _OperatorInterrupted:
            ok = False
        finally:
            self._awaiting_operator = False
        self._emit("approval", state=name, approved=ok)
        return ok

    # -- checkpoints, watchdogs, signals ----------------------------------------------------
    def _checkpoint(self, completed: str, outcome: str, nxt: str) -> None:
        # inputs are reloaded on resume; only what the states made is saved, with state.json, all or nothing
        values = {k: v for k, v in self._ctx.values().items() if k not in self._input_keys}
        resources = self._resources
        write_checkpoint(self.run_dir / CHECKPOINT_DIR, self.mission, completed, outcome, nxt, resources.clock.now(), resources.snapshot(), values)
        self._emit("checkpoint", completed=completed, next_state=nxt)

    def _on_write_error(self, detail: str) -> None:
        """A run file could not be written (disk full, I/O error): a fault like a watchdog trip."""
        if self._abort is None:
            self._abort = CancelReason(kind="write", detail=detail)
        if not self._in_safe_state:
            self.scope.cancel(CancelReason(kind="write", detail=detail))

    def _on_trip(self, trip: Trip) -> None:
        self.summary.trips.append(trip.model_dump())
        text = f"watchdog {trip.monitor}: {trip.value:g} over limit {trip.limit:g} {trip.detail}"
        self._emit("watchdog_trip", text, "ERROR", **trip.model_dump(), armed=self.watchdogs.armed)

    def _on_signal(self, signum: int, frame: Any) -> None:
        self._emit("signal", signal=_signal_name(signum), during_safe_state=self._in_safe_state)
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
        self._emit("run_finished", outcome=outcome, final_state=final_state, reason=reason, exit_code=code)
        self.recorder.write_summary()
        return RunResult(outcome=outcome, final_state=final_state, exit_code=code, run_dir=str(self.run_dir), reason=reason)


def _signal_name(signum: int | None) -> str:
    try:
        return signal.Signals(signum).name if signum is not None else "signal"
    except ValueError:
        return f"signal {signum}"


class _OperatorInterrupted(Exception):
    """Ctrl-C while the operator prompt waits: treated as a refusal."""
