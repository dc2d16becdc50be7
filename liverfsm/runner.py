"""One attempt of one state: its cancel token, its worker thread and its grace period.

The engine asks :meth:`StateRunner.enter` for the attempt's token (it becomes the scope's
current one, what watchdog trips and signals cancel) before it announces the state, then
:meth:`StateRunner.run` runs the plugin in a worker thread bound to that token. A timeout
(mission clock through the token's deadline, wall clock by polling), a trip or a signal
cancels the token, so the plugin's next driver call raises :class:`~liverfsm.cancel.Cancelled`;
a worker that has not stopped ``grace_s`` after its cancel is abandoned: its token stays
cancelled, so it can never drive anything again. The result is an :class:`Attempt`: the
plugin's outcome, or why there is none.
"""

from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from liverfsm.cancel import CancelReason, CancelScope, CancelToken, Cancelled
from liverfsm.clock import Clock
from liverfsm.events import Event, EventSink

if TYPE_CHECKING:
    from liverfsm.context import Context
    from liverfsm.mission import ResolvedState

POLL_S = 0.005  # how often the engine's thread looks at a running worker (wall clock)


@dataclass
class Attempt:
    """What one attempt gave: an outcome the plugin declares, or None and why (cancelled, failed)."""

    outcome: str | None
    reason: CancelReason | None = None
    wall_s: float = 0.0


class StateRunner:
    """Runs attempts of a run's states; events (errors, cancels, abandons) go to ``events``."""

    def __init__(self, scope: CancelScope, clock: Clock, events: EventSink, grace_s: float = 2.0) -> None:
        self.scope = scope
        self.clock = clock
        self.events = events
        self.grace_s = grace_s

    def _emit(self, kind: str, text: str | None = None, level: str = "INFO", **fields: Any) -> None:
        self.events.emit(Event(kind, fields, text, level, self.clock.now()))

    def enter(self, timeout_s: float | None, stop: CancelReason | None = None) -> CancelToken:
        """A fresh token with the timeout's deadline on the mission clock, made the scope's
        current one; cancelled at once with ``stop`` (a signal that came before the state)."""
        now = self.clock.now
        token = CancelToken(now=now, deadline_s=now() + timeout_s if timeout_s else None)
        if stop is not None:
            token.cancel(stop)
        self.scope.enter(token)
        return token

    def run(self, ctx: "Context", rs: "ResolvedState", attempt: int, token: CancelToken, timeout_s: float | None) -> Attempt:
        """Run ``rs``'s plugin once under ``token`` (from :meth:`enter`); wait for it or abandon it."""
        assert rs.plugin is not None and rs.params is not None
        name, plugin = rs.name, rs.plugin
        instance = plugin(name, rs.params)
        box: dict[str, Any] = {}

        def work() -> None:
            self.scope.bind_thread(token)
            ctx.bind(name, plugin.writes, attempt)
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
        if not self._wait(worker, token, name, timeout_s, wall0):
            return Attempt(None, token.reason, time.monotonic() - wall0)
        return self._result(box, rs, attempt, token, time.monotonic() - wall0)

    def _wait(self, worker: threading.Thread, token: CancelToken, name: str, timeout_s: float | None, wall0: float) -> bool:
        """Wait for the worker; False if it outlived its grace period after a cancel (abandoned)."""
        cancelled_at: float | None = None
        while worker.is_alive():
            worker.join(POLL_S)
            now = time.monotonic()
            if timeout_s is not None and now - wall0 > timeout_s:
                token.cancel(CancelReason(kind="timeout", detail=f"{name} ran past its {timeout_s:g} s timeout (wall clock)"))
            if token.is_cancelled():
                cancelled_at = cancelled_at or now
                if now - cancelled_at > self.grace_s:
                    reason = token.reason.model_dump() if token.reason else None
                    self._emit("abandoned", state=name, grace_s=self.grace_s, reason=reason)
                    return False
        return True

    def _result(self, box: dict[str, Any], rs: "ResolvedState", attempt: int, token: CancelToken, wall_s: float) -> Attempt:
        """The finished worker's outcome, or why it has none (recorded)."""
        assert rs.plugin is not None
        name = rs.name
        if "error" in box:
            exc = box["error"]
            error = f"{type(exc).__name__}: {exc}"
            self._emit("error", f"{name} raised {error}", "ERROR", state=name, attempt=attempt, error=error, traceback=box["traceback"])
            return Attempt(None, CancelReason(kind="error", detail=f"{name}: {error}"), wall_s)
        if "cancelled" in box or "outcome" not in box:
            reason = box.get("cancelled") or token.reason or CancelReason(kind="error", detail="stopped")
            self._emit("cancelled", f"{name} stopped: {reason.kind}: {reason.detail}", "WARN", state=name, attempt=attempt, reason=reason)
            return Attempt(None, reason, wall_s)
        outcome = box["outcome"]
        if outcome not in rs.plugin.outcomes:
            detail = f"{name} returned {outcome!r}, which plugin {rs.spec.plugin!r} does not declare"
            self._emit("error", state=name, error=detail)
            return Attempt(None, CancelReason(kind="error", detail=detail), wall_s)
        if token.is_cancelled() and token.reason is not None and token.reason.kind != "timeout":
            return Attempt(None, token.reason, wall_s)  # a signal or trip that landed after the work finished still aborts
        return Attempt(outcome, None, wall_s)

    def backoff(self, delay_s: float, stop: CancelReason | None = None) -> CancelReason | None:
        """Wait ``delay_s`` on the mission clock under a fresh token; why it was cut short (a trip,
        a signal, or ``stop``: one already received), else None."""
        if stop is not None:
            return stop
        token = CancelToken()
        self.scope.enter(token)
        end = self.clock.now() + delay_s
        while self.clock.now() < end:
            if token.is_cancelled():
                return token.reason
            self.clock.sleep(min(0.05, end - self.clock.now()))
        return token.reason
