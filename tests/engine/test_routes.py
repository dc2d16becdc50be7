"""The one routing table and the retry decision: what validation, the graph and the engine share."""

from __future__ import annotations

from pathlib import Path
from textwrap import dedent

import pytest

from liverfsm.context import Context
from liverfsm.engine import Engine
from liverfsm.graph import to_mermaid
from liverfsm.mission import GUARD_FAILED, TIMEOUT, RetrySpec, StateSpec, load_mission
from liverfsm.plugin import State
from liverfsm.routes import ABORT, EXHAUSTED, RETRY, Decision, Route, retry_decision, routes
from liverfsm.yamlsource import SourceError

from .helpers import SAFE, TOY, read_events, run_in_process, write_mission

REPO = Path(__file__).resolve().parents[2]


class SelfCount(State):
    """Reads and writes ``n``: it can only read what an earlier visit of itself wrote."""

    outcomes = ("done", "failed")
    reads = ("n",)
    writes = ("n",)

    def run(self, ctx: Context) -> str:
        ctx.set("n", ctx.get("n") + 1)
        return "done"


FLAKY = dedent(f"""\
    initial: F
    safe_state: Safe
    states:
      F:
        plugin: "{TOY}:Flaky"
        params: {{fail_times: 10}}
        retry: {{max: MAX, on: [failed], exhausted: GiveUp}}
        on: {{done: Done, failed: Done}}
      GiveUp: {{terminal: failure}}
    """) + SAFE


def test_routes_lists_outcomes_retries_exhaustion_and_aborts(tmp_path: Path) -> None:
    mission = load_mission(write_mission(tmp_path, FLAKY.replace("MAX", "2")))
    table = routes(mission.model)
    assert table == mission.routes()
    assert [r for r in table if r.source == "F"] == [
        Route("F", "done", "Done"), Route("F", "failed", "Done"), Route("F", RETRY, "F"), Route("F", EXHAUSTED, "GiveUp"), Route("F", ABORT, "Safe")
    ]
    assert [r for r in table if r.source == "Safe"] == [Route("Safe", "done", "Failed")]  # the safe state only ends the run
    assert not [r for r in table if r.source in ("Done", "Failed", "GiveUp")]


def test_max_zero_has_no_self_edge_but_keeps_its_exhaustion_route(tmp_path: Path) -> None:
    """With ``max: 0`` no attempt repeats, so there is no retry edge; the retries run out on the
    first attempt, so ``exhausted:`` is where the run goes (before: the engine's machine had no
    such trigger and the run died of an engine error in the safe state)."""
    path = write_mission(tmp_path, FLAKY.replace("MAX", "0"))
    mission = load_mission(path)
    assert {(r.trigger, r.dest) for r in mission.routes() if r.source == "F"} == {("done", "Done"), ("failed", "Done"), (EXHAUSTED, "GiveUp"), (ABORT, "Safe")}
    drawn = to_mermaid(mission)
    assert "F --> GiveUp : retries exhausted" in drawn and "F --> F" not in drawn
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert (result.outcome, result.final_state, result.exit_code) == ("failure", "GiveUp", 1)
    assert [e["kind"] for e in events if e["kind"] in ("state_entered", "retry", "retries_exhausted", "error")] == ["state_entered", "retries_exhausted"]
    assert [(e["source"], e["trigger"], e["dest"]) for e in events if e["kind"] == "transition"] == [("F", EXHAUSTED, "GiveUp")]


@pytest.mark.parametrize("max_retries, refused", [(0, True), (1, False)])
def test_a_state_reads_its_own_write_only_if_it_can_retry(tmp_path: Path, max_retries: int, refused: bool) -> None:
    body = dedent(f"""\
        initial: S
        safe_state: Safe
        states:
          S:
            plugin: "tests.engine.test_routes:SelfCount"
            retry: {{max: {max_retries}, on: [failed], exhausted: Failed}}
            on: {{done: Done, failed: Done}}
        """) + SAFE
    path = write_mission(tmp_path, body)
    if refused:
        with pytest.raises(SourceError, match="reads context key 'n' that no earlier state or input writes"):
            load_mission(path)
    else:
        load_mission(path)


def _spec(on: dict[str, str], retry: dict | None = None) -> StateSpec:
    return StateSpec(plugin="x", on=on, retry=RetrySpec(**retry) if retry is not None else None)


@pytest.mark.parametrize(
    "spec, outcome, attempt, expected",
    [
        (_spec({"done": "B"}), "done", 1, Decision("done")),
        (_spec({"done": "B"}), TIMEOUT, 1, Decision(ABORT)),  # a timeout the state does not route aborts
        (_spec({"done": "B", TIMEOUT: "C"}), TIMEOUT, 3, Decision(TIMEOUT)),
        (_spec({"done": "B"}, {"max": 2, "on": ["failed"], "backoff_s": 1.5, "backoff_factor": 2}), "failed", 1, Decision(RETRY, backoff_s=1.5)),
        (_spec({"done": "B"}, {"max": 2, "on": ["failed"], "backoff_s": 1.5, "backoff_factor": 2}), "failed", 2, Decision(RETRY, backoff_s=3.0)),
        (_spec({"done": "B"}, {"max": 2, "on": ["failed"]}), "failed", 3, Decision(EXHAUSTED, exhausted=True)),
        (_spec({"done": "B", "failed": "C"}, {"max": 2, "on": ["failed"]}), "failed", 3, Decision("failed", exhausted=True)),  # its own route
        (_spec({"done": "B", "failed": "C"}, {"max": 2, "on": ["failed"], "exhausted": "D"}), "failed", 3, Decision(EXHAUSTED, exhausted=True)),
        (_spec({"done": "B", "failed": "C"}, {"max": 0, "on": ["failed"], "exhausted": "D"}), "failed", 1, Decision(EXHAUSTED, exhausted=True)),
        (_spec({"done": "B"}, {"max": 2, "on": [TIMEOUT]}), TIMEOUT, 1, Decision(RETRY)),
        (_spec({"done": "B"}, {"max": 1, "on": [TIMEOUT]}), TIMEOUT, 2, Decision(EXHAUSTED, exhausted=True)),
        (_spec({"done": "B"}, {"max": 2, "on": ["failed"]}), "done", 1, Decision("done")),  # not a retried outcome
        (_spec({GUARD_FAILED: "B", "done": "C"}, {"max": 1, "on": [GUARD_FAILED]}), GUARD_FAILED, 2, Decision(GUARD_FAILED, exhausted=True)),
    ],
)
def test_retry_decision(spec: StateSpec, outcome: str, attempt: int, expected: Decision) -> None:
    assert retry_decision(spec, outcome, attempt) == expected


@pytest.mark.parametrize("mission_file", ["missions/liver_followup.yaml", "missions/collect_grid.yaml", "missions/engine_demo.yaml"])
def test_every_decision_fires_a_route_of_the_machine(tmp_path: Path, mission_file: str) -> None:
    """For each state of the shipped missions, each outcome it can have on each attempt up to
    past its retries: the trigger retry_decision picks is one the engine's machine has there."""
    mission = load_mission(REPO / mission_file)
    engine = Engine(mission, tmp_path / "run", record=False)
    engine.recorder.close()
    triggers = {r.source: set() for r in mission.routes()}
    for r in mission.routes():
        triggers[r.source].add(r.trigger)
    for name, rs in mission.states.items():
        assert set(engine.machine.get_triggers(name)) == {f"on_{t}" for t in triggers.get(name, ())}
        if rs.plugin is None or name == mission.model.safe_state:
            continue
        outcomes = set(rs.plugin.outcomes) | {TIMEOUT} | ({GUARD_FAILED} if rs.guard else set())
        last = (rs.spec.retry.max if rs.spec.retry else 0) + 2
        for outcome in outcomes:
            for attempt in range(1, last + 1):
                decision = retry_decision(rs.spec, outcome, attempt)
                assert decision.trigger in triggers[name], (name, outcome, attempt, decision)


def test_retry_events_and_attempts_follow_the_decision(tmp_path: Path) -> None:
    path = write_mission(tmp_path, FLAKY.replace("MAX", "2").replace("fail_times: 10", "fail_times: 1"))
    result, summary, events = run_in_process(path, tmp_path / "run")
    assert (result.outcome, summary["states"][0]["attempts"]) == ("success", 2)
    assert [(e["attempt"], e["after"]) for e in events if e["kind"] == "retry"] == [(2, "failed")]
    assert [e["trigger"] for e in read_events(tmp_path / "run") if e["kind"] == "transition"] == ["done"]  # the retry is no transition event
