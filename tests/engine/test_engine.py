"""The engine's behaviour on toy missions: routing, retries, timeouts, errors, watchdogs, guards, resume."""

from __future__ import annotations

import time
from pathlib import Path
from textwrap import dedent

import pytest

from liverfsm.context import load_values

from .helpers import SAFE, TOY, read_events, read_summary, rrd_verify, run_in_process, write_mission



def kinds(events: list[dict], kind: str) -> list[dict]:
    return [e for e in events if e["kind"] == kind]


def test_success_route_and_run_files(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: A
        safe_state: Safe
        states:
          A:
            plugin: "{TOY}:Count"
            on: {{done: B}}
          B:
            plugin: "{TOY}:Emit"
            params: {{outcome: b}}
            on: {{a: Failed, b: Done}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert (result.outcome, result.final_state, result.exit_code) == ("success", "Done", 0)
    assert [s["name"] for s in summary["states"]] == ["A", "B"]
    assert [s["outcome"] for s in summary["states"]] == ["done", "b"]
    assert [(e["source"], e["dest"]) for e in kinds(events, "transition")] == [("A", "B"), ("B", "Done")]
    assert (tmp_path / "run" / "checkpoint" / "state.json").exists()
    assert rrd_verify(tmp_path / "run" / "run.rrd").returncode == 0


def test_retries_back_off_on_the_mission_clock(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: F
        safe_state: Safe
        states:
          F:
            plugin: "{TOY}:Flaky"
            params: {{fail_times: 2}}
            retry: {{max: 3, on: [failed], backoff_s: 1.5, backoff_factor: 2}}
            on: {{done: Done}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert result.outcome == "success"
    retries = kinds(events, "retry")
    assert [r["backoff_s"] for r in retries] == [1.5, 3.0]
    entered = [e["t_s"] for e in kinds(events, "state_entered")]
    # three attempts; each gap is one toy tick (1 ms) plus the backoff, on the virtual clock
    assert len(entered) == 3
    assert entered[1] - entered[0] == pytest.approx(1.5 + 0.001, abs=1e-6)
    assert entered[2] - entered[1] == pytest.approx(3.0 + 0.001, abs=1e-6)
    assert summary["states"][0]["attempts"] == 3


def test_exhausted_retries_take_the_exhausted_route(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: F
        safe_state: Safe
        states:
          F:
            plugin: "{TOY}:Flaky"
            params: {{fail_times: 10}}
            retry: {{max: 2, on: [failed], exhausted: GiveUp}}
            on: {{done: Done}}
          GiveUp: {{terminal: failure}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert (result.outcome, result.final_state, result.exit_code) == ("failure", "GiveUp", 1)
    assert len(kinds(events, "state_entered")) == 3
    assert kinds(events, "retries_exhausted")[0]["attempts"] == 3


def test_timeout_stops_a_busy_state_within_100_ms(tmp_path: Path) -> None:
    header = f'mission: {{name: toy}}\ndrivers: {{backend: "{TOY}:ToyBackend", clock: wall}}\n'
    path = write_mission(tmp_path, dedent(f"""\
        initial: B
        safe_state: Safe
        states:
          B:
            plugin: "{TOY}:Busy"
            timeout_s: 0.3
            on: {{done: Done}}
        """) + SAFE, header=header)
    t0 = time.monotonic()
    result, summary, events = run_in_process(path, tmp_path / "run")
    entered = kinds(events, "state_entered")[0]["t_s"]
    cancelled = kinds(events, "cancelled")[0]
    assert cancelled["reason"]["kind"] == "timeout"
    overshoot = cancelled["t_s"] - entered - 0.3
    assert 0 <= overshoot < 0.1, overshoot
    assert (result.outcome, result.final_state) == ("aborted", "Failed")
    assert [s["name"] for s in summary["states"]] == ["B", "Safe"]
    assert time.monotonic() - t0 < 5


def test_timeout_can_be_an_outcome(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: B
        safe_state: Safe
        states:
          B:
            plugin: "{TOY}:Busy"
            timeout_s: 2
            on: {{done: Done, timeout: Done}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert result.outcome == "success"
    # virtual clock: the deadline is on the mission clock, ticks of 1 ms
    assert kinds(events, "cancelled")[0]["t_s"] == pytest.approx(2.0, abs=0.002)


def test_exception_routes_to_the_safe_state(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: X
        safe_state: Safe
        states:
          X:
            plugin: "{TOY}:Boom"
            on: {{done: Done}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert (result.outcome, result.final_state, result.exit_code) == ("aborted", "Failed", 1)
    error = kinds(events, "error")[0]
    assert "toy failure inside a plugin" in error["error"] and "Traceback" in error["traceback"]
    assert "RuntimeError" in summary["reason"]
    assert summary["states"][-1] == summary["states"][-1] | {"name": "Safe", "outcome": "done"}


@pytest.mark.parametrize("plugin, message", [("Liar", "does not declare"), ("Sneaky", "declares writes")])
def test_plugin_contract_violations_abort(tmp_path: Path, plugin: str, message: str) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: X
        safe_state: Safe
        states:
          X:
            plugin: "{TOY}:{plugin}"
            on: {{done: Done}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert result.outcome == "aborted"
    assert message in summary["reason"]


def test_state_that_ignores_cancellation_is_abandoned(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: S
        safe_state: Safe
        states:
          S:
            plugin: "{TOY}:Spin"
            timeout_s: 0.2
            on: {{done: Done}}
        """) + SAFE)
    t0 = time.monotonic()
    result, summary, events = run_in_process(path, tmp_path / "run", cancel_grace_s=0.3)
    assert time.monotonic() - t0 < 3
    assert kinds(events, "abandoned")[0]["state"] == "S"
    assert result.final_state == "Failed" and summary["states"][-1]["name"] == "Safe"


def test_watchdog_trip_stops_the_state_and_routes_to_safe(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        watchdogs:
          - monitor: "{TOY}:ToyLimit"
            name: toy_force
            params: {{limit: 20}}
        initial: P
        safe_state: Safe
        states:
          P:
            plugin: "{TOY}:Busy"
            params: {{ramp: 0.5}}
            on: {{done: Done}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    trip = kinds(events, "watchdog_trip")[0]
    assert trip["monitor"] == "toy_force" and trip["limit"] == 20
    assert trip["value"] == pytest.approx(20.5)  # the first sample over the limit: step 41 x 0.5
    assert trip["armed"] is True
    assert kinds(events, "cancelled")[0]["reason"]["kind"] == "watchdog"
    assert result.outcome == "aborted" and "toy_force" in summary["reason"]
    assert summary["trips"][0]["value"] == pytest.approx(20.5)
    assert [s["name"] for s in summary["states"]] == ["P", "Safe"]


def test_guard_true_and_false(tmp_path: Path) -> None:
    body = dedent(f"""\
        initial: A
        safe_state: Safe
        states:
          A:
            plugin: "{TOY}:Count"
            params: {{by: BY}}
            guard: "ctx.count * 2 >= 10 and not (ctx.count == 6)"
            on: {{done: Done, guard_failed: Low}}
          Low: {{terminal: failure}}
        """) + SAFE
    result, _, events = run_in_process(write_mission(tmp_path, body.replace("BY", "5")), tmp_path / "r1")
    assert result.final_state == "Done" and kinds(events, "guard")[0]["value"] is True
    result, _, events = run_in_process(write_mission(tmp_path, body.replace("BY", "6")), tmp_path / "r2")
    assert result.final_state == "Low" and kinds(events, "guard")[0]["value"] is False
    result, _, _ = run_in_process(write_mission(tmp_path, body.replace("BY", "4")), tmp_path / "r3")
    assert result.final_state == "Low"


def test_safe_state_failure_ends_the_run(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: X
        safe_state: Safe
        safe_timeout_s: 0.5
        states:
          X:
            plugin: "{TOY}:Boom"
            on: {{done: Done}}
          Safe:
            plugin: "{TOY}:Busy"
            on: {{done: Failed}}
          Done: {{terminal: success}}
          Failed: {{terminal: failure}}
        """))
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert (result.outcome, result.final_state) == ("aborted", "Safe")
    assert kinds(events, "cancelled")[-1]["reason"]["kind"] == "timeout"


def test_resume_continues_after_the_last_completed_state(tmp_path: Path) -> None:
    body = dedent(f"""\
        initial: A
        safe_state: Safe
        states:
          A:
            plugin: "{TOY}:Count"
            params: {{by: 3}}
            on: {{done: G}}
          G:
            plugin: "{TOY}:Gate"
            on: {{done: R}}
          R:
            plugin: "{TOY}:ReadCount"
            on: {{done: Done}}
        """) + SAFE
    path = write_mission(tmp_path, body)
    first, _, _ = run_in_process(path, tmp_path / "run1")
    assert first.outcome == "aborted"
    assert load_values(tmp_path / "run1" / "checkpoint")["count"] == 3
    from liverfsm.backend import RunOptions
    from liverfsm.engine import Engine
    from liverfsm.mission import load_mission

    mission = load_mission(path, ["states.G.params.ok=true"])
    second = Engine(mission, tmp_path / "run2", options=RunOptions(), resume_from=tmp_path / "run1").run()
    assert (second.outcome, second.final_state) == ("success", "Done")
    summary = read_summary(tmp_path / "run2")
    assert [s["name"] for s in summary["states"]] == ["G", "R"]
    resumed = [e for e in read_events(tmp_path / "run2") if e["kind"] == "resumed"][0]
    assert (resumed["after"], resumed["at"]) == ("A", "G")
    assert summary["resumed_from"] == str(tmp_path / "run1")


def test_approval_declined_aborts_before_entering(tmp_path: Path) -> None:
    class No:
        asked: list[str] = []

        def approve(self, state: str, description: str) -> bool:
            self.asked.append(state)
            return False

    path = write_mission(tmp_path, dedent(f"""\
        initial: A
        safe_state: Safe
        states:
          A:
            plugin: "{TOY}:Count"
            approve: true
            on: {{done: Done}}
        """) + SAFE)
    operator = No()
    result, summary, events = run_in_process(path, tmp_path / "run", operator=operator)
    assert operator.asked == ["A"]
    assert result.outcome == "aborted" and [s["name"] for s in summary["states"]] == ["Safe"]


def test_exhausted_retries_follow_the_outcome_route_when_mapped(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: F
        safe_state: Safe
        states:
          F:
            plugin: "{TOY}:Flaky"
            params: {{fail_times: 10}}
            retry: {{max: 1, on: [failed]}}
            on: {{done: Done, failed: GiveUp}}
          GiveUp: {{terminal: failure}}
        """) + SAFE)
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert (result.outcome, result.final_state) == ("failure", "GiveUp")
    assert [e["dest"] for e in kinds(events, "transition")] == ["GiveUp"]
    assert [e["attempt"] for e in kinds(events, "retry")] == [2]


def test_resume_at_a_named_state_shares_one_prefix(tmp_path: Path) -> None:
    """A run stopped early by route overrides continues at a chosen state, twice from one prefix."""
    from liverfsm.backend import RunOptions
    from liverfsm.engine import Engine
    from liverfsm.mission import load_mission

    body = dedent(f"""\
        initial: A
        safe_state: Safe
        states:
          A:
            plugin: "{TOY}:Count"
            params: {{by: 3}}
            on: {{done: B}}
          B:
            plugin: "{TOY}:Count"
            params: {{by: 10}}
            on: {{done: R}}
          R:
            plugin: "{TOY}:ReadCount"
            on: {{done: Done}}
        """) + SAFE
    path = write_mission(tmp_path, body)
    # stop after A, keeping B reachable (unreachable states are errors): a zero wait whose
    # never-taken `failed` branch leads on
    stop = ["states.A.on.done=Hold", "states.Hold={plugin: wait, params: {seconds: 0}, on: {done: Done, failed: B}}"]
    prefix = Engine(load_mission(path, stop), tmp_path / "prefix", options=RunOptions(), record=False).run()
    assert (prefix.outcome, prefix.final_state) == ("success", "Done")
    assert [s["name"] for s in read_summary(tmp_path / "prefix")["states"]] == ["A", "Hold"]
    for name, by in (("one", 10), ("two", 20)):
        mission = load_mission(path, [f"states.B.params.by={by}"])
        result = Engine(mission, tmp_path / name, options=RunOptions(), record=False, resume_from=tmp_path / "prefix", resume_at="B").run()
        assert (result.outcome, result.final_state) == ("success", "Done")
        assert [s["name"] for s in read_summary(tmp_path / name)["states"]] == ["B", "R"]
        assert load_values(tmp_path / name / "checkpoint")["count"] == 3 + by
    with pytest.raises(ValueError, match="no state 'Nope'"):
        Engine(load_mission(path, []), tmp_path / "bad", resume_from=tmp_path / "prefix", resume_at="Nope")
    with pytest.raises(ValueError, match="needs resume_from"):
        Engine(load_mission(path, []), tmp_path / "bad2", resume_at="B")
