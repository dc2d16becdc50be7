"""F16 in the loop: the UR link drops during a force-held move of HVSearch, Acquire and Image.

The liver mission runs on the hardware backend against ``liverfsm sim-ur`` (the twin's arm,
seed 0, bench profile; the twin's camera and probe), as in test_hil_mission.py. Per state:
one run of the mission from its start up to that state, then more (N_RUNS in all) that ``--resume``
that run's checkpoint (which continues at that state, the probe still pressed on the body
where the last drop left it), all on one fake controller. In each, once the state has
started, a drop is armed for the next tick of a servoL stream (a force-held move) with a
delay that differs per run; the fake closes every UR connection then and reopens its ports
for the next run. Every run must end in the safe state within 1 s of the drop, wall time
(the drop's time is the fake's ``time.monotonic``, shared by every process of this host),
with the safe state reporting that it had no arm to move.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import pytest

from .conftest import FakeUR
from .test_hil_mission import MISSION, PROFILE, REPO, SEED, hil_args, write_bench_files

# runs per state: the suite checks 3 (each resumed run costs ~15 s of the suite's budget); the issue's
# measurement is 10 of 10: LIVERFSM_HIL_RUNS=10 .venv/bin/python -m pytest -s tests/hardware/test_hil_link_loss.py
N_RUNS = int(os.environ.get("LIVERFSM_HIL_RUNS", "3"))
PREFIX_TIMEOUT_S = {"HVSearch": 150.0, "Acquire": 240.0, "Image": 420.0}  # the mission up to the state, loaded box
RESUMED_TIMEOUT_S = 90.0  # one resumed run: start-up, connect, the state until the drop, the safe state
HARD_TIMEOUT_S = 1500.0  # read by conftest's hard_timeout: the whole test of one state
DROP_S = 1.5  # the fake's ports stay closed this long (the next run connects after it)
LIMIT_S = 1.0  # the promise: in the safe state, and the run ended, within this of the drop


@dataclass
class DropRun:
    run_dir: Path
    returncode: int
    log: str
    drop_mono: float  # when the fake dropped the link (time.monotonic)
    safe_after_s: float  # drop -> the safe state entered
    end_after_s: float  # drop -> run_finished


def _events(run_dir: Path) -> list[dict]:
    path = run_dir / "events.jsonl"
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    return [json.loads(line) for line in lines if line.endswith("}")]  # the last line may still be being written


def _mono(utc: str, offset_s: float) -> float:
    return datetime.fromisoformat(utc).timestamp() - offset_s


def run_with_drop(fake: FakeUR, args: list[str], run_dir: Path, state: str, delay_s: float, timeout_s: float) -> DropRun:
    """Start ``liverfsm run ARGS --out RUN_DIR``; once ``state`` starts, arm a drop for its next servo tick."""
    log_path = run_dir.with_suffix(".log")
    with log_path.open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "liverfsm", "run", *args, "--out", str(run_dir)], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout_s
        while not any(e["kind"] == "state_entered" and e["state"] == state for e in _events(run_dir)):
            assert proc.poll() is None, f"the run ended before {state}: {log_path.read_text(errors='replace')[-3000:]}"
            assert time.monotonic() < deadline, f"{state} not reached in {timeout_s:g} s"
            time.sleep(0.05)
        time.sleep(delay_s)
        t_arm = time.monotonic()
        fake.request(op="fault", kind="drop", during="servo", duration_s=DROP_S)
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    faults = [e for e in fake.events(t_arm) if e["kind"] == "fault"]
    log = log_path.read_text(errors="replace")
    assert len(faults) == 1, f"the drop never fired (no servo stream in {state}?): {log[-3000:]}"
    drop = faults[0]["t"]
    offset = time.time() - time.monotonic()  # utc seconds of monotonic zero, for every process of this host
    events = _events(run_dir)
    safe = [e for e in events if e["kind"] == "state_entered" and e["state"] == "SafeRetract"]
    end = [e for e in events if e["kind"] == "run_finished"]
    assert safe and end, log[-3000:]
    return DropRun(run_dir, proc.returncode, log, drop, _mono(safe[0]["utc"], offset) - drop, _mono(end[0]["utc"], offset) - drop)


def check_ended_in_the_safe_state(run: DropRun, state: str) -> None:
    summary = json.loads((run.run_dir / "summary.json").read_text())
    events = _events(run.run_dir)
    outcomes = {s["name"]: s for s in summary["states"]}
    assert run.returncode == 1, run.log[-3000:]
    assert summary["outcome"] == "aborted" and summary["final_state"] == "SafeRetract", summary
    assert outcomes[state]["outcome"] == "abort (error)", outcomes[state]
    assert "lost the connection to the UR controller" in outcomes[state]["reason"]
    assert summary["retract"]["arm_reachable"] is False and summary["retract"]["retracted"] is False
    assert "link lost" in summary["retract"]["detail"]
    assert "no arm to retract" in summary["reason"]
    assert [e["state"] for e in events if e["kind"] == "arm_unreachable"] == ["SafeRetract"]
    assert events[-1]["kind"] == "run_finished" and events[-1]["outcome"] == "aborted"
    assert run.end_after_s < LIMIT_S, f"{state}: {run.end_after_s:.3f} s from the drop to the end of the run"


@pytest.mark.slow
@pytest.mark.parametrize("state", ["HVSearch", "Acquire", "Image"])
def test_a_drop_during_a_force_held_move_ends_in_the_safe_state_within_a_second(tmp_path: Path, fake_factory, state: str) -> None:
    files = write_bench_files(tmp_path / "bench")
    fake = fake_factory("--seed", str(SEED), "--profile", PROFILE)
    delays = [0.5 * k / N_RUNS for k in range(N_RUNS)]  # where in the state's first half second the drop is armed
    # HVSearch's CT-informed start finds the confluence at its first waypoint, often before a drop armed
    # in its first half second lands: walk the authors' waypoints so the state stays in force-held moves
    walk = ["--set", "states.HVSearch.params.start=contact"] if state == "HVSearch" else []
    first = run_with_drop(
        fake, [str(MISSION), "--autonomy", "full", *walk, *hil_args(fake.host, files)], tmp_path / "run00", state, delays[0], PREFIX_TIMEOUT_S[state]
    )
    runs = [first]
    check_ended_in_the_safe_state(first, state)
    verify = subprocess.run(
        [str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(first.run_dir / "run.rrd")], capture_output=True, text=True, timeout=120
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr
    checkpoint = json.loads((first.run_dir / "checkpoint" / "state.json").read_text())
    assert checkpoint["next_state"] == state  # every later run starts at the state
    for k, delay in enumerate(delays[1:], start=1):
        time.sleep(max(0.0, runs[-1].drop_mono + DROP_S - time.monotonic()))  # until the fake listens again
        run = run_with_drop(fake, ["--resume", str(first.run_dir), "--autonomy", "full"], tmp_path / f"run{k:02d}", state, delay, RESUMED_TIMEOUT_S)
        runs.append(run)
        check_ended_in_the_safe_state(run, state)
        if (run.run_dir / "run.rrd").exists():
            (run.run_dir / "run.rrd").unlink()  # only the first is verified: keep tmp small
    worst_safe = max(r.safe_after_s for r in runs)
    worst_end = max(r.end_after_s for r in runs)
    print(f"F16 {state}: {len(runs)}/{N_RUNS} in the safe state; drop -> safe state worst {worst_safe * 1e3:.0f} ms, "
          f"drop -> run finished {[round(r.end_after_s * 1e3) for r in runs]} ms (worst {worst_end * 1e3:.0f} ms)")
    assert len(runs) == N_RUNS
    shutil.rmtree(tmp_path / "bench", ignore_errors=True)
