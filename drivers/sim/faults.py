"""Faults the digital twin can inject, to test that missions fail safe.

A fault fires while a named mission state runs (the engine tells the rig which state it
entered, :meth:`FaultSchedule.enter`), from ``at_s`` seconds into that state. Configured in a
mission under ``drivers.sim.faults`` or on the command line as ``KIND@STATE``.

- ``force_spike``: an external force of ``magnitude`` N (default 80, above any mission's
  force limit, below the 150 N protective stop) pushes up on the probe.
- ``frame_freeze``: the probe stops delivering new frames (for ``magnitude`` s, default: for
  the rest of the state).
- ``frame_dropout``: the probe delivers black frames (same duration rule).
- ``protective_stop``: the arm's controller latches a protective stop, once per entry.
- ``no_body``: the camera sees an empty table.
"""

from __future__ import annotations

import re
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

FaultKind = Literal["force_spike", "frame_freeze", "frame_dropout", "protective_stop", "no_body"]
FAULT_KINDS: tuple[str, ...] = ("force_spike", "frame_freeze", "frame_dropout", "protective_stop", "no_body")
DEFAULT_SPIKE_N = 80.0
_TIMED = ("frame_freeze", "frame_dropout")


class FaultSpec(BaseModel):
    """One injected fault: what, during which state, how long after entering it, how strong."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    kind: FaultKind
    state: str | None = Field(None, description="mission state during which it fires; None = the whole run")
    at_s: float = Field(0.0, ge=0, description="delay after the state is entered (mission clock, s)")
    magnitude: float | None = Field(
        None, gt=0, description="force_spike: newtons; frame_freeze/frame_dropout: duration (s); else unused"
    )

    @model_validator(mode="after")
    def _magnitude_meaningful(self) -> FaultSpec:
        if self.magnitude is not None and self.kind not in ("force_spike", *_TIMED):
            raise ValueError(f"fault {self.kind} takes no magnitude")
        return self

    def spike_n(self) -> float:
        return self.magnitude if self.magnitude is not None else DEFAULT_SPIKE_N


_FAULT_RE = re.compile(
    r"^(?P<kind>[a-z_]+)"
    r"(?:@(?P<state>[A-Za-z_][\w.\-]*|\*))?"
    r"(?:\+(?P<at>\d+(?:\.\d*)?|\.\d+))?"
    r"(?:=(?P<mag>\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|\.\d+))?$"
)


def parse_fault(text: str) -> FaultSpec:
    """Parse the CLI's ``KIND[@STATE][+AT_S][=MAGNITUDE]`` (``@*`` or no state: the whole run).

    Examples: ``force_spike@Contact``, ``frame_freeze@Acquire+2.5``, ``force_spike@Image=60``.
    Raises ValueError with a one-line message on anything else.
    """
    s = text.strip()
    m = _FAULT_RE.match(s)
    if m is None:
        raise ValueError(
            f"bad fault {text!r}: expected KIND[@STATE][+AT_S][=MAGNITUDE], KIND one of {', '.join(FAULT_KINDS)}"
        )
    kind = m["kind"]
    if kind not in FAULT_KINDS:
        raise ValueError(f"bad fault {text!r}: unknown kind {kind!r}, expected one of {', '.join(FAULT_KINDS)}")
    state = None if m["state"] in (None, "*") else m["state"]
    try:
        return FaultSpec(
            kind=kind,
            state=state,
            at_s=float(m["at"]) if m["at"] else 0.0,
            magnitude=float(m["mag"]) if m["mag"] else None,
        )
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        first = exc.errors()[0]["msg"] if hasattr(exc, "errors") else str(exc)
        raise ValueError(f"bad fault {text!r}: {first}") from None


class FaultSchedule:
    """Which faults are firing now, from the state the engine entered and the mission clock.

    Kept cheap: the robot asks on every control tick, via :attr:`robot_faults` first.
    """

    def __init__(self, faults: list[FaultSpec]) -> None:
        self.faults = list(faults)
        self.state: str | None = None
        self.entered_s = 0.0
        self._entry = 0
        self._fired: set[tuple[int, int]] = set()
        self.robot_faults = any(f.kind in ("force_spike", "protective_stop") for f in self.faults)

    def enter(self, state: str, t_s: float) -> None:
        """The engine entered ``state`` at mission time ``t_s``."""
        self.state = state
        self.entered_s = float(t_s)
        self._entry += 1

    def active(self, kind: str, t_s: float) -> FaultSpec | None:
        """The first fault of ``kind`` firing at ``t_s``, or None."""
        for f in self.faults:
            if f.kind != kind:
                continue
            if f.state is None:
                start = f.at_s
            elif f.state == self.state:
                start = self.entered_s + f.at_s
            else:
                continue
            if t_s < start:
                continue
            if f.kind in _TIMED and f.magnitude is not None and t_s >= start + f.magnitude:
                continue
            return f
        return None

    def fire_once(self, kind: str, t_s: float) -> FaultSpec | None:
        """Like :meth:`active`, but each fault fires once per state entry (a latch, not a level)."""
        f = self.active(kind, t_s)
        if f is None:
            return None
        key = (self.faults.index(f), self._entry if f.state is not None else 0)
        if key in self._fired:
            return None
        self._fired.add(key)
        return f
