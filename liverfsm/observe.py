"""Observers: code that watches a run without taking part in it (the sim's scoring against the truth).

A state does the work and reports its own estimates (``ctx.report``); an observer sees

- every probe frame as the probe delivers it (:meth:`Observer.frame`, through the rig's
  frame tap, on the state's thread: the moment the frame was taken, so the truth of that
  moment is at hand),
- every section a state reports to summary.json (:meth:`Observer.report`), and may return
  it extended with its own fields (the sim adds the TRE to ``registration``),
- each state's entry and exit (:meth:`Observer.state_entered`, :meth:`Observer.state_exited`,
  called by the engine around the state's attempts).

Observers are found through the entry-point group ``liverfsm.observers``
(:func:`liverfsm.plugin.observer_registry`); each is offered the run's resources and takes
part only where it applies (the twin's observer: a rig with a truth). A state module is
therefore the same on the sim and on the bench: only the observers differ.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence, TypeVar

from pydantic import BaseModel

if TYPE_CHECKING:
    from liverfsm.context import Context

Section = TypeVar("Section", bound="BaseModel | Sequence[BaseModel]")


@dataclass(frozen=True, slots=True)
class StateVisit:
    """One visit of a mission state: its name, its plugin class and, at exit, how it ended."""

    name: str
    plugin: type | None
    outcome: str | None = None
    started_s: float = 0.0
    ended_s: float | None = None


class Observer:
    """Base of the observers; every hook does nothing unless overridden."""

    wants_frames: bool = False  # the rig's probe is tapped only when an observer wants its frames

    @classmethod
    def attach(cls, resources: Any) -> "Observer | None":
        """The observer for a run on ``resources``; None where it does not apply."""
        return cls()

    def state_entered(self, ctx: "Context", visit: StateVisit) -> None:
        """A state is about to run (before its first attempt)."""

    def frame(self, ctx: "Context", frame: Any) -> None:
        """The probe delivered ``frame`` to the running state (called on that state's thread)."""

    def report(self, ctx: "Context", key: str, section: Any) -> Any:
        """The section a state reports under ``key``; return it, or a model extending it."""
        return section

    def state_exited(self, ctx: "Context", visit: StateVisit) -> None:
        """A state's visit ended (after its last attempt; ``visit.outcome`` is how)."""


class Observers:
    """The observers of one run, called in the order the registry lists them."""

    def __init__(self, observers: Sequence[Observer] = ()) -> None:
        self.observers = list(observers)
        self._ctx: "Context | None" = None

    @classmethod
    def attach(cls, resources: Any, names: Sequence[str] | None = None) -> "Observers":
        """Every registered observer (or those ``names``) that applies to ``resources``."""
        from liverfsm.plugin import observer_registry

        registry = observer_registry()
        found = [registry.get(name).attach(resources) for name in (registry.names() if names is None else names)]
        return cls([o for o in found if o is not None])

    def bind(self, ctx: "Context", resources: Any) -> None:
        """Start observing the run of ``ctx``: tap the rig's frames if an observer wants them."""
        self._ctx = ctx
        if any(o.wants_frames for o in self.observers):
            resources.tap_frames(self._frame)

    def _frame(self, frame: Any) -> None:
        assert self._ctx is not None
        for o in self.observers:
            if o.wants_frames:
                o.frame(self._ctx, frame)

    def state_entered(self, ctx: "Context", visit: StateVisit) -> None:
        for o in self.observers:
            o.state_entered(ctx, visit)

    def report(self, ctx: "Context", key: str, section: Section) -> Section:
        for o in self.observers:
            section = o.report(ctx, key, section)
        return section

    def state_exited(self, ctx: "Context", visit: StateVisit) -> None:
        for o in self.observers:
            o.state_exited(ctx, visit)
