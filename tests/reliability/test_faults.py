"""Faults on the digital twin during the liver mission: each must end with the arm stopped and
lifted off the body, the force bounded, and a complete run directory naming the reason.

Every run is a real ``liverfsm run`` process (the runs go in parallel, a few at a time). The
table of outcomes (final clearance above the body, peak force, reaction time) is written to
``logs/reliability/faults.md`` and printed with ``-s``.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.engine.helpers import REPO, read_events, read_summary, rrd_verify, run_in_process

MISSION = REPO / "missions" / "liver_followup.yaml"
FORCE_LIMIT_N = 35.0  # the liver mission's force_limit watchdog
SPIKE_N = 80.0  # drivers/sim/faults.py DEFAULT_SPIKE_N
FORCE_MARGIN_N = 5.0  # the arm's own push may exceed the limit by this much at the trip tick
TICK_S = 0.002
PARALLEL = 3


@dataclass
class Case:
    name: str
    args: list[str]
    expect_reason: str  # a substring of summary.json's reason
    spike_n: float = 0.0
    signal_at: tuple[str, int] | None = None  # (state, signal): sent once the state was entered
    exit_code: int = 1
    trip: str | None = None  # the watchdog expected to trip
    result: dict = field(default_factory=dict)


CASES = [
    Case("force_spike@Contact", ["--fault", "force_spike@Contact+2"], "force_limit", spike_n=SPIKE_N, trip="force_limit"),
    Case("force_spike@HVSearch", ["--fault", "force_spike@HVSearch"], "force_limit", spike_n=SPIKE_N, trip="force_limit"),
    Case("force_spike@Centralize", ["--fault", "force_spike@Centralize"], "force_limit", spike_n=SPIKE_N, trip="force_limit"),
    Case("force_spike@Acquire", ["--fault", "force_spike@Acquire+1"], "force_limit", spike_n=SPIKE_N, trip="force_limit"),
    Case("protective_stop@Acquire", ["--fault", "protective_stop@Acquire+1"], "protective stop"),
    Case("frame_freeze@Acquire", ["--fault", "frame_freeze@Acquire+1"], "frame_stall", trip="frame_stall"),
    Case("frame_dropout@Acquire", ["--fault", "frame_dropout@Acquire"], "Acquire: "),
    Case("no_body@Contact", ["--fault", "no_body@Contact"], "Contact: no_body"),
    Case("plugin exception@Acquire", ["--set", "states.Acquire.plugin=tests.reliability.plugins:ExplodingAcquire"], "injected plugin failure"),
    Case("SIGINT@Contact", [], "SIGINT", signal_at=("Contact", signal.SIGINT), exit_code=130),
    Case("SIGTERM@Register", [], "SIGTERM", signal_at=("Register", signal.SIGTERM), exit_code=143),
]


def _entered(run_dir: Path, state: str) -> bool:
    path = run_dir / "events.jsonl"
    if not path.exists():
        return False
    return any(f'"state": "{state}"' in line and '"state_entered"' in line for line in path.read_text().splitlines())


def _run_all(base: Path) -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    pending = list(CASES)
    running: dict[str, tuple[Case, subprocess.Popen, Path, float]] = {}
    while pending or running:
        while pending and len(running) < PARALLEL:
            case = pending.pop(0)
            out = base / case.name.replace("@", "_at_").replace(" ", "_").replace("=", "_")
            argv = [sys.executable, "-m", "liverfsm", "run", str(MISSION), "--autonomy", "full", "--out", str(out), *case.args]
            proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            running[case.name] = (case, proc, out, time.monotonic())
        for name, (case, proc, out, t0) in list(running.items()):
            if case.signal_at is not None and "signalled" not in case.result and _entered(out, case.signal_at[0]):
                time.sleep(0.3)
                proc.send_signal(case.signal_at[1])
                case.result["signalled"] = True
            if proc.poll() is not None or time.monotonic() - t0 > 240:
                if proc.poll() is None:
                    proc.kill()
                text, _ = proc.communicate()
                case.result.update(rc=proc.returncode, output=text, run_dir=out, wall_s=time.monotonic() - t0)
                del running[name]
        time.sleep(0.05)


@pytest.fixture(scope="module")
def fault_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Case]:
    _run_all(tmp_path_factory.mktemp("faults"))
    for case in CASES:
        _measure(case)
    _write_table(CASES)
    return {c.name: c for c in CASES}


def _utc(e: dict) -> float:
    return dt.datetime.fromisoformat(e["utc"]).timestamp()


def _measure(case: Case) -> None:
    run_dir: Path = case.result["run_dir"]
    if not (run_dir / "summary.json").exists():
        return
    summary, events = read_summary(run_dir), read_events(run_dir)
    case.result["summary"], case.result["events"] = summary, events
    retract = summary.get("retract") or {}
    case.result["clearance_mm"] = retract.get("clearance_mm")
    trips = [e for e in events if e["kind"] == "watchdog_trip"]
    if trips:
        trip = trips[0]
        left = next(e for e in events if e["kind"] == "state_left" and e["seq"] > trip["seq"])
        case.result["trip"] = trip
        case.result["peak_n"] = max(t["value"] for t in trips if "force" in t["monitor"]) if any("force" in t["monitor"] for t in trips) else None
        case.result["reaction_mission_s"] = left["t_s"] - trip["t_s"]
        case.result["reaction_wall_s"] = _utc(left) - _utc(trip)
    else:
        stop = next((e for e in events if e["kind"] in ("error", "signal")), None)
        left = next((e for e in events if e["kind"] == "state_left" and stop is not None and e["seq"] > stop["seq"]), None)
        if stop is not None and left is not None:
            case.result["reaction_mission_s"] = left["t_s"] - stop["t_s"]
            case.result["reaction_wall_s"] = _utc(left) - _utc(stop)


def _write_table(cases: list[Case]) -> None:
    rows = ["| fault | exit | states | reason | clearance above body (mm) | peak force (N) | reaction: mission / wall (ms) | wall (s) |", "|---|---|---|---|---|---|---|---|"]
    for c in cases:
        r = c.result
        s = r.get("summary", {})
        states = " > ".join(f"{x['name']}" for x in s.get("states", []))
        peak = f"{r['peak_n']:.1f}" if r.get("peak_n") is not None else "-"
        react = f"{abs(1000 * r['reaction_mission_s']):.0f} / {1000 * r['reaction_wall_s']:.0f}" if "reaction_wall_s" in r else "-"
        clear = f"{r['clearance_mm']:.0f}" if r.get("clearance_mm") is not None else "-"
        rows.append(f"| {c.name} | {r.get('rc')} | {states} | {(s.get('reason') or '')[:70]} | {clear} | {peak} | {react} | {r.get('wall_s', 0):.0f} |")
    table = "\n".join(rows) + "\n"
    out = REPO / "logs" / "reliability"
    out.mkdir(parents=True, exist_ok=True)
    (out / "faults.md").write_text(table)
    print("\n" + table)


@pytest.mark.slow
@pytest.mark.parametrize("name", [c.name for c in CASES])
def test_fault_ends_safe_and_recorded(name: str, fault_runs: dict[str, Case]):
    case = fault_runs[name]
    r = case.result
    assert r["rc"] == case.exit_code, r["output"][-2000:]
    assert "Traceback" not in r["output"], r["output"][-2000:]
    summary, events = r["summary"], r["events"]
    # the run directory: summary naming the reason, events, a verified recording
    assert summary["outcome"] in ("aborted", "failure") and summary["final_state"] == "Aborted", summary.get("reason")
    if case.expect_reason:
        assert case.expect_reason in (summary["reason"] or ""), summary["reason"]
    assert events[0]["kind"] == "run_started" and events[-1]["kind"] == "run_finished"
    verify = rrd_verify(r["run_dir"] / "run.rrd")
    assert verify.returncode == 0, verify.stdout + verify.stderr
    # the safe state ran to the end: arm stopped, any protective stop released, lifted off the body
    states = summary["states"]
    assert states[-1]["name"] == "SafeRetract" and states[-1]["outcome"] == "done", states[-1]
    retract = summary["retract"]
    assert retract["safety_normal"] is True
    assert retract["clearance_mm"] > 50.0, retract  # lift_mm 80 from wherever it stopped, at least to z 300
    assert retract["tcp_mm"][2] >= 300.0 - 0.5
    if "protective" in name:
        assert retract["cleared_protective_stop"] is True
    # the force: a trip on the very tick the spike lands, the arm's own push within limit + margin
    if case.trip is not None:
        trip = r["trip"]
        assert trip["monitor"] == case.trip
        if case.spike_n:
            faulted = next(s for s in states if name.split("@")[1].split("=")[0].startswith(s["name"]))
            entered = next(e for e in events if e["kind"] == "state_entered" and e["state"] == faulted["name"])
            at_s = float(case.args[1].split("+")[1].split("=")[0]) if "+" in case.args[1] else 0.0
            # the first sample at or after the spike's onset reads it: within one control period
            # (+- the events' rounding of times to 1 us)
            assert -1e-5 <= trip["t_s"] - (entered["t_s"] + at_s) <= TICK_S + 1e-5, (trip, entered)
            assert trip["value"] - case.spike_n <= FORCE_LIMIT_N + FORCE_MARGIN_N, trip
        # stopped within the tick: the state ends with no mission time passing after the trip
        assert r["reaction_mission_s"] <= TICK_S + 1e-9
        assert r["reaction_wall_s"] < 2.5  # at worst the engine's cancel grace (2 s)
    if case.signal_at is not None:
        assert any(e["kind"] == "signal" for e in events)


def test_a_spike_during_hvsearchs_surface_fit_trips_at_its_onset_and_the_run_retracts(tmp_path: Path):
    """HVSearch starts with a computation (the body surface fitted to the CT skin, accounted on
    the mission clock): the controller runs through it, so a spike at the state's entry trips
    the force limit within one control period, the computing state stops there (its prediction
    is never logged) and the mission retracts."""
    _, summary, events = run_in_process(MISSION, tmp_path / "run", ["drivers.faults=[force_spike@HVSearch]"], record=False)
    assert [s["name"] for s in summary["states"]] == ["Contact", "HVSearch", "SafeRetract"], summary["states"]
    assert summary["final_state"] == "Aborted" and "force_limit" in summary["reason"]
    entered = next(e for e in events if e["kind"] == "state_entered" and e["state"] == "HVSearch")
    trip = next(e for e in events if e["kind"] == "watchdog_trip")
    assert trip["monitor"] == "force_limit" and trip["value"] > SPIKE_N
    assert -1e-5 <= trip["t_s"] - entered["t_s"] <= TICK_S + 1e-5, (trip, entered)  # events round times to 1 us
    logs = [e.get("text") or "" for e in events if e["kind"] == "log" and e.get("state") == "HVSearch"]
    assert not any("CT-informed start" in t for t in logs), logs  # the fit's result was dropped at the trip
    left = next(e for e in events if e["kind"] == "state_left" and e["seq"] > trip["seq"])
    assert left["state"] == "HVSearch" and left["t_s"] - trip["t_s"] <= 1e-5  # no mission time after the trip
    assert not any(e["kind"] == "abandoned" for e in events)  # the computing thread stopped by itself
    retract = summary["retract"]
    assert summary["states"][-1]["outcome"] == "done" and retract["safety_normal"] is True
    assert retract["tcp_mm"][2] >= 300.0 - 0.5
