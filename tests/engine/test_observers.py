"""Observers (liverfsm/observe.py): the engine hands them each state's entry and exit, every
probe frame on the state's thread, and every section a state reports, which they may extend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from liverfsm.backend import Backend, Resources, RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.context import Context
from liverfsm.drivers.base import FrameTap, UsFrame
from liverfsm.observe import Observer, StateVisit
from liverfsm.plugin import OBSERVER_GROUP, Registry, State
from liverfsm.watchdog import Watchdogs

from tests.engine.helpers import read_summary, run_in_process, write_mission

HERE = "tests.engine.test_observers"


class ClockProbe:
    """A probe whose frames are 50 ms apart on the mission clock, each frame's pixels its number."""

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.n = 0

    def frame(self, newer_than_s: float | None = None) -> UsFrame:
        self.clock.sleep(0.05)
        self.n += 1
        return UsFrame(image=np.full((4, 6), self.n, np.uint8), spacing_mm=(0.5, 0.5), t_s=self.clock.now(), T_base_from_probe=np.eye(4))


class ProbeResources(Resources):
    def __init__(self) -> None:
        self.clock = VirtualClock()
        self.probe: Any = ClockProbe(self.clock)

    def tap_frames(self, listener: Any) -> None:
        self.probe = FrameTap(self.probe, listener)


class ProbeSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ProbeBackend(Backend):
    Settings = ProbeSettings

    @classmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        return ProbeResources()


class Shots(BaseModel):
    frames: int
    mean_intensity: float


class TakeFrames(State):
    """Takes three frames and reports how bright they were: its own estimate only."""

    outcomes = ("done",)

    def run(self, ctx: Context) -> str:
        frames = [ctx.resources.probe.frame() for _ in range(3)]
        ctx.report("shots", Shots(frames=3, mean_intensity=float(np.mean([f.image.mean() for f in frames]))))
        return "done"


class ScoredShots(Shots):
    seen_by_observer: list[float]


class Witness(Observer):
    """Writes down what it is shown, and adds the frame times it saw to the ``shots`` section."""

    wants_frames = True
    log: list[tuple[Any, ...]] = []

    @classmethod
    def attach(cls, resources: Any) -> "Witness | None":
        return cls() if isinstance(resources, ProbeResources) else None

    def state_entered(self, ctx: Context, visit: StateVisit) -> None:
        self.log.append(("entered", visit.name, visit.plugin.__name__ if visit.plugin else None))

    def frame(self, ctx: Context, frame: Any) -> None:
        self.log.append(("frame", ctx.state_name, frame.t_s, int(frame.image[0, 0])))

    def report(self, ctx: Context, key: str, section: Any) -> Any:
        self.log.append(("report", ctx.state_name, key))
        seen = [round(e[2], 3) for e in self.log if e[0] == "frame" and e[1] == ctx.state_name]
        return ScoredShots(**dict(section), seen_by_observer=seen) if key == "shots" else section

    def state_exited(self, ctx: Context, visit: StateVisit) -> None:
        self.log.append(("exited", visit.name, visit.outcome, round(visit.ended_s or 0.0, 3)))


@pytest.fixture
def witness(monkeypatch: pytest.MonkeyPatch) -> list[tuple[Any, ...]]:
    """The run's observers: the installed ones (none applies to this backend) and the witness."""
    registry = Registry(OBSERVER_GROUP, Observer, builtins={"witness": f"{HERE}:Witness"})
    monkeypatch.setattr("liverfsm.plugin.observer_registry", lambda: registry)
    Witness.log = []
    return Witness.log


def observed_mission(tmp_path: Path, names: list[str]) -> Path:
    """States ``names``, each taking three frames, one after the other."""
    chain = [*names[1:], "Done"]
    states = "".join(f'  {n}: {{plugin: "{HERE}:TakeFrames", on: {{done: {nxt}}}}}\n' for n, nxt in zip(names, chain))
    body = f"""\
drivers: {{backend: "{HERE}:ProbeBackend"}}
initial: {names[0]}
safe_state: Safe
states:
{states}  Safe: {{plugin: wait, params: {{seconds: 0}}, on: {{done: Failed, failed: Failed}}}}
  Done: {{terminal: success}}
  Failed: {{terminal: failure}}
"""
    return write_mission(tmp_path, body, header="mission: {name: observed, version: 1}\n")


def test_an_observer_sees_entries_frames_reports_and_exits(tmp_path: Path, witness: list[tuple[Any, ...]]) -> None:
    path = observed_mission(tmp_path, ["First", "Second"])
    result, summary, _ = run_in_process(path, tmp_path / "run")
    assert result.outcome == "success", result.reason
    assert witness == [
        ("entered", "First", "TakeFrames"),
        ("frame", "First", pytest.approx(0.05), 1),
        ("frame", "First", pytest.approx(0.10), 2),
        ("frame", "First", pytest.approx(0.15), 3),
        ("report", "First", "shots"),
        ("exited", "First", "done", 0.15),
        ("entered", "Second", "TakeFrames"),
        ("frame", "Second", pytest.approx(0.20), 4),
        ("frame", "Second", pytest.approx(0.25), 5),
        ("frame", "Second", pytest.approx(0.30), 6),
        ("report", "Second", "shots"),
        ("exited", "Second", "done", 0.3),
    ]
    # the section as stored: the state's estimate, extended by the observer
    assert read_summary(tmp_path / "run")["shots"] == {"frames": 3, "mean_intensity": 5.0, "seen_by_observer": [0.2, 0.25, 0.3]}


def test_without_an_observer_that_applies_the_probe_is_not_tapped(tmp_path: Path, witness: list[tuple[Any, ...]], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Witness, "attach", classmethod(lambda cls, resources: None))
    path = observed_mission(tmp_path, ["First"])
    result, summary, _ = run_in_process(path, tmp_path / "run")
    assert result.outcome == "success" and witness == []
    assert summary["shots"] == {"frames": 3, "mean_intensity": 2.0}
