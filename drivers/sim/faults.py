"""Faults the simulators inject, to test that missions and drivers fail safe: one :class:`FaultSpec`.

The digital twin's faults fire while a named mission state runs (the engine tells the rig
which state it entered, :meth:`FaultSchedule.enter`), from ``at_s`` seconds into that state.
Configured in a mission under ``drivers.faults`` or on the command line as ``KIND@STATE``.

- ``force_spike``: an external force of ``force_n`` N (default 80, above any mission's
  force limit, below the 150 N protective stop) pushes up on the probe.
- ``frame_freeze``: the probe stops delivering new frames (for ``duration_s``, default: for
  the rest of the state).
- ``frame_dropout``: the probe delivers black frames (same duration rule).
- ``protective_stop``: the arm's controller latches a protective stop, once per entry.
- ``no_body``: the camera sees an empty table.
- ``phantom_slip``: the phantom slides ``slip_mm`` (default 3) along the base's +x (its
  inferior-superior axis, the one a missed image plane lies along) on the table, once per
  entry: a slip between registration and imaging that no push of the probe caused.

The fake UR controller (drivers/sim/fake_ur.py, ``liverfsm sim-ur``) takes the same model for
its wire-level faults, ``at_s`` after it starts (or at once, from its control port): ``drop``
(ports closed, for ``duration_s`` or for good), ``silence`` (nothing sent or read), a
``protective_stop`` and a ``force_spike`` (``force_n`` for ``duration_s``, default 0.05 s),
optionally armed until a servoL stream or a stop command (``during``).
:meth:`FaultSpec.twin_problem` and :meth:`FaultSpec.controller_problem` say which fields and
kinds each simulator honours. The mission form's ``magnitude`` (``KIND@STATE=MAGNITUDE``) is
``force_n`` for a spike, ``duration_s`` for a frame freeze or dropout and ``slip_mm`` for a slip.
"""

from __future__ import annotations

import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

FaultKind = Literal["force_spike", "frame_freeze", "frame_dropout", "protective_stop", "no_body", "phantom_slip", "drop", "silence"]
FAULT_KINDS: tuple[str, ...] = ("force_spike", "frame_freeze", "frame_dropout", "protective_stop", "no_body", "phantom_slip")  # the twin's
CONTROLLER_FAULT_KINDS: tuple[str, ...] = ("drop", "silence", "protective_stop", "force_spike")  # the fake UR controller's
DEFAULT_SPIKE_N = 80.0
DEFAULT_SLIP_MM = 3.0
_TIMED = ("frame_freeze", "frame_dropout")


class FaultSpec(BaseModel):
    """One injected fault: what, when (in which state, how long after), how long, how strong."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    kind: FaultKind
    state: str | None = Field(None, description="twin: mission state during which it fires; None = the whole run")
    at_s: float = Field(0.0, ge=0, description="delay after the state is entered (twin, mission clock) or the controller starts (s)")
    duration_s: float | None = Field(
        None, ge=0, description="frame_freeze/frame_dropout: how long (None: the rest of the state); controller: how long "
        "a drop or silence lasts (None: for good) or a spike (None: 0.05 s)",
    )
    force_n: float | None = Field(None, description=f"force_spike: the force (None: {DEFAULT_SPIKE_N:g} N)")
    slip_mm: float | None = Field(None, gt=0, le=50, description=f"phantom_slip: travel along base +x (None: {DEFAULT_SLIP_MM:g} mm)")
    during: Literal["servo", "stop"] | None = Field(
        None,
        description="controller: armed at at_s, fires at the first tick of a servoL stream (a force-held move) or on the "
        "next stop command, before the controller answers it (None: fires at at_s)",
    )

    @model_validator(mode="before")
    @classmethod
    def _magnitude(cls, data: Any) -> Any:
        """The mission form's ``magnitude``: a spike's newtons, a frame fault's seconds."""
        if not isinstance(data, dict) or "magnitude" not in data:
            return data
        data = dict(data)
        magnitude = data.pop("magnitude")
        if magnitude is None:
            return data
        if not isinstance(magnitude, (int, float)) or isinstance(magnitude, bool) or not magnitude > 0:
            raise ValueError(f"magnitude: Input should be greater than 0 (got {magnitude!r})")
        kind = data.get("kind")
        if kind == "force_spike":
            data["force_n"] = magnitude
        elif kind in _TIMED:
            data["duration_s"] = magnitude
        elif kind == "phantom_slip":
            data["slip_mm"] = magnitude
        else:
            raise ValueError(f"fault {kind} takes no magnitude")
        return data

    @property
    def magnitude(self) -> float | None:
        """The mission form's magnitude: ``force_n`` of a spike, ``duration_s`` of a frame fault."""
        if self.kind == "phantom_slip":
            return self.slip_mm
        return self.force_n if self.kind == "force_spike" else self.duration_s if self.kind in _TIMED else None

    def spike_n(self) -> float:
        return self.force_n if self.force_n is not None else DEFAULT_SPIKE_N

    def travel_mm(self) -> float:
        return self.slip_mm if self.slip_mm is not None else DEFAULT_SLIP_MM

    def twin_problem(self) -> str | None:
        """Why the digital twin cannot inject this fault (None: it can)."""
        if self.kind not in FAULT_KINDS:
            return f"fault {self.kind}: the fake UR controller's; the twin injects {', '.join(FAULT_KINDS)}"
        if self.during is not None:
            return f"fault {self.kind}: 'during' is the fake UR controller's; the twin fires in a state"
        if self.duration_s is not None and self.kind not in _TIMED:
            return f"fault {self.kind}: takes no duration_s on the twin"
        if self.force_n is not None and self.force_n <= 0:
            return f"fault {self.kind}: force_n must be greater than 0"
        if self.slip_mm is not None and self.kind != "phantom_slip":
            return f"fault {self.kind}: takes no slip_mm (phantom_slip does)"
        return None

    def controller_problem(self) -> str | None:
        """Why the fake UR controller cannot inject this fault (None: it can)."""
        if self.kind not in CONTROLLER_FAULT_KINDS:
            return f"fault {self.kind}: the twin's; the fake UR controller injects {', '.join(CONTROLLER_FAULT_KINDS)}"
        if self.state is not None:
            return f"fault {self.kind}: the fake UR controller knows no mission states (state {self.state!r})"
        return None


def twin_faults(faults: list[FaultSpec]) -> list[FaultSpec]:
    """``faults``, or ValueError naming the first the twin cannot inject (a pydantic validator)."""
    for f in faults:
        problem = f.twin_problem()
        if problem:
            raise ValueError(problem)
    return faults


def controller_faults(faults: list[FaultSpec]) -> list[FaultSpec]:
    """``faults``, or ValueError naming the first the fake UR controller cannot inject."""
    for f in faults:
        problem = f.controller_problem()
        if problem:
            raise ValueError(problem)
    return faults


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
    if kind not in FAULT_KINDS:  # the twin's: this is the mission form
        raise ValueError(f"bad fault {text!r}: unknown kind {kind!r}, expected one of {', '.join(FAULT_KINDS)}")
    state = None if m["state"] in (None, "*") else m["state"]
    try:
        return FaultSpec.model_validate(
            {"kind": kind, "state": state, "at_s": float(m["at"]) if m["at"] else 0.0, "magnitude": float(m["mag"]) if m["mag"] else None}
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
        self.robot_faults = any(f.kind in ("force_spike", "protective_stop", "phantom_slip") for f in self.faults)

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
            if f.kind in _TIMED and f.duration_s is not None and t_s >= start + f.duration_s:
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
