"""Where a run's events go: a state's ``ctx.log`` as a ``log`` event in events.jsonl, stdlib
logging and the recording; ``liverfsm run``'s live lines and closing summary; the effective
seed and profile in the summary; watchdog listeners that see every tick and never trip."""

from __future__ import annotations

import logging
from pathlib import Path
from textwrap import dedent
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel

from liverfsm.backend import Resources, RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.cli import main
from liverfsm.context import Context
from liverfsm.drivers.base import FORCE_NORM_N, RobotTick
from liverfsm.drivers.monitors import ForceLimit, ForceLimitParams
from liverfsm.events import ConsoleSink
from liverfsm.plugin import State
from liverfsm.watchdog import Watchdogs
from tests.recording.helpers import Rrd

from .helpers import SAFE, TOY, read_events, read_summary, run_in_process, write_mission
from .toy import ToyBackend, ToyResources


class Chatty(State):
    """Logs on every attempt (DEBUG, INFO and a WARN), fails its first, succeeds on its second."""

    outcomes = ("done", "failed")

    def run(self, ctx: Context) -> str:
        ctx.log(f"frame detail of attempt {ctx.attempt}", level="DEBUG")
        ctx.log(f"attempt {ctx.attempt} starting")
        ctx.resources.driver.step()
        if ctx.attempt == 1:
            ctx.log("poor fit: quality 0.41", level="WARN")
            return "failed"
        return "done"


class SeededResources(ToyResources):
    def settings_used(self) -> dict[str, Any]:
        return {"seed": 11, "profile": "toy_profile"}


class SeededBackend(ToyBackend):
    @classmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        return SeededResources(settings, scope, watchdogs)  # type: ignore[arg-type]


BODY = dedent(f"""\
    initial: C
    safe_state: Safe
    states:
      C:
        plugin: "tests.engine.test_events:Chatty"
        retry: {{max: 1, on: [failed], backoff_s: 0.5}}
        on: {{done: Done}}
    """) + SAFE


def test_ctx_log_is_an_event_a_log_record_and_a_recorded_line(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    lines: list[str] = []
    with caplog.at_level(logging.DEBUG, logger="liverfsm.state"):
        result, _, events = run_in_process(write_mission(tmp_path, BODY), tmp_path / "run", sinks=[ConsoleSink(lines.append)])
    assert result.outcome == "success"
    logs = [e for e in events if e["kind"] == "log"]
    assert [(e["state"], e["attempt"], e["level"], e["text"]) for e in logs] == [
        ("C", 1, "DEBUG", "frame detail of attempt 1"),
        ("C", 1, "INFO", "attempt 1 starting"),
        ("C", 1, "WARN", "poor fit: quality 0.41"),
        ("C", 2, "DEBUG", "frame detail of attempt 2"),
        ("C", 2, "INFO", "attempt 2 starting"),
    ]
    records = [(r.name, r.levelno, r.getMessage()) for r in caplog.records if r.name.startswith("liverfsm.state")]
    assert records[:3] == [
        ("liverfsm.state.C", logging.DEBUG, "frame detail of attempt 1"),
        ("liverfsm.state.C", logging.INFO, "attempt 1 starting"),
        ("liverfsm.state.C", logging.WARNING, "poor fit: quality 0.41"),
    ]
    # the recording: each message in the text log at its level, at the step of its state's entry
    rrd = Rrd(tmp_path / "run" / "run.rrd")
    assert ("WARN", "[C] poor fit: quality 0.41") in rrd.texts() and ("DEBUG", "[C] frame detail of attempt 2") in rrd.texts()
    entered = [e["seq"] for e in events if e["kind"] == "state_entered" and e["state"] == "C"]
    steps = [t["step"] for t, text in rrd.rows("mission/log", "TextLog:text") if text[0].startswith("[C] attempt")]
    assert steps == entered  # a log event does not advance the step: a state's records share one
    # the terminal: transitions, the retry and the messages (not DEBUG), each with its mission time
    assert [line.split(" s  ", 1)[1] for line in lines if "[C]" in line or "-->" in line or "retry" in line] == [
        "[C] attempt 1 starting",
        "WARN [C] poor fit: quality 0.41",
        "WARN retry 2/2 of C after failed (backoff 0.5 s)",
        "[C] attempt 2 starting",
        "C --done--> Done",
    ]
    times = [float(line.split(" s  ", 1)[0]) for line in lines]
    assert times == sorted(times) and times[-1] == pytest.approx(0.5 + 0.002, abs=1e-3)  # backoff + two toy ticks


def test_run_shows_live_lines_and_the_review_summary_and_quiet_silences_them(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_mission(tmp_path, BODY)
    assert main(["run", str(path), "--out", str(tmp_path / "loud"), "--autonomy", "full", "--no-record"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"running toy -> {tmp_path / 'loud'}"
    assert any(line.endswith("s  WARN [C] poor fit: quality 0.41") for line in out)
    assert any(line.endswith("s  C --done--> Done") for line in out)
    tail = out[out.index(next(line for line in out if line.startswith("run "))):]
    assert tail[0] == f"run {tmp_path / 'loud'}: toy  outcome success  exit 0  final state Done"
    assert tail[2].startswith("states (1):") and "x2" in tail[3]  # what `liverfsm review` prints
    assert main(["run", str(path), "--out", str(tmp_path / "quiet"), "--autonomy", "full", "--no-record", "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"running toy -> {tmp_path / 'quiet'}",
        f"success: final state Done; see {tmp_path / 'quiet'}/summary.json",
    ]


def test_the_summary_has_the_seed_and_profile_the_backend_used(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    header = 'mission: {name: toy}\ndrivers: {backend: "tests.engine.test_events:SeededBackend"}\n'
    path = write_mission(tmp_path, BODY, header=header)
    run_in_process(path, tmp_path / "run", record=False)
    summary = read_summary(tmp_path / "run")
    assert summary["backend_options"] == {"seed": 11, "profile": "toy_profile"}
    assert main(["review", str(tmp_path / "run"), "--no-viewer"]) == 0
    assert "seed 11  profile toy_profile" in capsys.readouterr().out
    run_in_process(write_mission(tmp_path, BODY, name="plain.yaml"), tmp_path / "plain", record=False)
    assert read_summary(tmp_path / "plain")["backend_options"] == {}  # a backend without any
    assert main(["review", str(tmp_path / "plain"), "--no-viewer"]) == 0
    assert "  seed " not in capsys.readouterr().out


def _tick(t_s: float, force_n: float) -> RobotTick:
    return RobotTick(t_s, np.array([400.0, 0.0, 100.0]), np.array([0.0, 0.0, force_n]), 10.0, True)


def test_listeners_hear_every_tick_before_the_monitors_and_never_trip() -> None:
    scope = CancelScope()
    watchdogs = Watchdogs([ForceLimit("mission_force", ForceLimitParams(max_force_n=30.0)), ForceLimit("cap", ForceLimitParams(max_force_n=45.0))], scope)
    heard: list[tuple[float, bool]] = []
    watchdogs.listen(lambda sample: heard.append((sample.t_s, scope.is_cancelled())))
    assert watchdogs.limit(FORCE_NORM_N) == 30.0 and watchdogs.limit("speed_mm_s") is None
    assert watchdogs.tick(_tick(0.0, 10.0)) is None
    trip = watchdogs.tick(_tick(0.002, 31.0))
    assert trip is not None and trip.monitor == "mission_force" and scope.is_cancelled()
    assert heard == [(0.0, False), (0.002, False)]  # the tripping tick was heard, before it cancelled
    assert [m.name for m in watchdogs.monitors] == ["mission_force", "cap"]  # no listener among the monitors


def test_a_failing_listener_cannot_keep_the_monitors_from_a_tick() -> None:
    def broken(sample: RobotTick) -> None:
        raise RuntimeError("telemetry broke")

    scope = CancelScope()
    watchdogs = Watchdogs([ForceLimit("mission_force", ForceLimitParams(max_force_n=30.0))], scope)
    watchdogs.listen(broken)
    trip = watchdogs.tick(_tick(0.0, 31.0))  # the over-limit tick still trips and cancels
    assert trip is not None and trip.monitor == "mission_force" and scope.is_cancelled()
    quiet = Watchdogs([ForceLimit("mission_force", ForceLimitParams(max_force_n=30.0))], CancelScope())
    quiet.listen(broken)
    with pytest.raises(RuntimeError, match="telemetry broke"):  # below the limit the listener's error surfaces
        quiet.tick(_tick(0.0, 10.0))


def test_events_jsonl_still_numbers_every_event(tmp_path: Path) -> None:
    run_in_process(write_mission(tmp_path, BODY), tmp_path / "run", record=False)
    events = read_events(tmp_path / "run")
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    assert events[0]["kind"] == "run_started" and events[-1]["kind"] == "run_finished"
