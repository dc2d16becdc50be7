"""A mission's routing table, and what an attempt's outcome does under the state's retry policy.

:func:`routes` is the one statement of which trigger moves which state where. Validation
(reachability, what a state may read), ``liverfsm graph``, the recording's graph and the
engine's ``transitions.Machine`` are all built from it. :func:`retry_decision` is the one
statement of what an outcome does: retry after a backoff, or fire a trigger; every trigger it
returns for a non-safe state is one that :func:`routes` lists for that state.

The retry self-edge exists only when ``retry.max`` is above 0 (with ``max: 0`` no attempt is
ever repeated); the exhaustion route exists whenever a retried outcome needs one, ``max: 0``
included: its retries run out on the first attempt, and ``exhausted:`` is where it then goes.
The safe state runs once and ends the run: it has only its outcome routes.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    from liverfsm.mission import Mission, StateSpec

# Outcomes the engine itself can produce besides a plugin's own.
GUARD_FAILED = "guard_failed"
TIMEOUT = "timeout"
# Triggers that are not outcomes.
RETRY = "retry"
EXHAUSTED = "exhausted"
ABORT = "abort"


class Route(NamedTuple):
    """One edge of the state machine: ``trigger`` in ``source`` moves to ``dest``."""

    source: str
    trigger: str
    dest: str


def routes(model: "Mission") -> list[Route]:
    """Every edge: outcome routes, retry self-edges, exhaustion and abort routes, in state order."""
    safe = model.safe_state
    out: list[Route] = []
    for name, spec in model.states.items():
        out += [Route(name, outcome, dest) for outcome, dest in spec.on.items()]
        if spec.terminal is not None or name == safe:
            continue
        retry = spec.retry
        if retry is not None:
            if retry.max > 0:
                out.append(Route(name, RETRY, name))
            if retry.exhausted is not None or not set(retry.on) <= set(spec.on):
                out.append(Route(name, EXHAUSTED, retry.exhausted or safe))
        out.append(Route(name, ABORT, safe))
    return out


def successors(table: list[Route]) -> dict[str, list[str]]:
    """The states each state can hand over to, in route order without repeats."""
    out: dict[str, list[str]] = defaultdict(list)
    for source, _, dest in table:
        if dest not in out[source]:
            out[source].append(dest)
    return out


@dataclass(frozen=True)
class Decision:
    """What an attempt's outcome does: ``trigger`` is RETRY (wait ``backoff_s``, run the state
    again) or the trigger to fire; ``exhausted`` when the outcome retries but its retries ran out."""

    trigger: str
    backoff_s: float = 0.0
    exhausted: bool = False


def retry_decision(spec: "StateSpec", outcome: str, attempt: int) -> Decision:
    """The decision for ``outcome`` of attempt ``attempt`` (1-based) of a non-safe state.

    A retried outcome repeats the state while ``attempt <= retry.max``, each wait
    ``retry.delay_s``; then it takes ``retry.exhausted`` if set, else its own ``on`` route,
    else the exhaustion route (the safe state). A timeout that the state does not route aborts.
    """
    retry = spec.retry
    if retry is not None and outcome in retry.on:
        if attempt <= retry.max:
            return Decision(RETRY, backoff_s=retry.delay_s(attempt))
        own_route = retry.exhausted is None and outcome in spec.on
        return Decision(outcome if own_route else EXHAUSTED, exhausted=True)
    if outcome == TIMEOUT and TIMEOUT not in spec.on:
        return Decision(ABORT)
    return Decision(outcome)
