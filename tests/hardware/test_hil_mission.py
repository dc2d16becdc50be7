"""Hardware in the loop: the liver mission on the hardware backend against the fake UR controller.

The real ur_rtde client drives ``liverfsm sim-ur`` (a separate process serving the twin's arm
for seed 0, bench profile) while the camera and the probe are the twin's, rendered at the pose
the UR5e driver reports. The run must end as the sim backend's does (success), with a valid
run directory. Moves take real time on the fake (500 Hz), so the test asks for faster motion
and fewer targets through ``--set`` (see ``FAST``); the states, routes and thresholds are the
mission's own.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from liverfsm.drivers.base import Calibration
from liverfsm.drivers.calibration import save_calibration
from liverfsm.drivers.sim.phantom import make_phantom, write_phantom
from liverfsm.vision.segment import package_weights_exist

from .conftest import next_loopback

REPO = Path(__file__).resolve().parents[2]
MISSION = REPO / "missions" / "liver_followup_ur5e.yaml"
SIM_MISSION = REPO / "missions" / "liver_followup.yaml"
SEED = 0
PROFILE = "bench"
RUN_TIMEOUT_S = 540.0  # the mission subprocess (about 3-4 min on two busy cores)
HARD_TIMEOUT_S = 660.0  # the whole test, phantom and fake controller included (read by conftest's hard_timeout)

# Faster only where it does not change what the probe sees: free-space and air moves, the descent to the
# body, fewer sweep frames, fewer targets and a shorter imaging range. The speeds, settling and force band
# of the moves on the body stay the mission's (the HV search on this trial is found at 534 px against an
# epsilon_0 of 520 px: a different force at the frames is enough to miss it). A nested model is set
# whole (--set creates no mapping the file leaves out but a state's params).
_PRESS = "{descend_speed_mm_s: 10, speed_mm_s: 2}"
_ON_BODY = f"{{air_speed_mm_s: 50, press: {_PRESS}}}"  # a lift starts in contact: the 50 mm/s cap
FAST: list[str] = [
    "states.Contact.params.approach_speed_mm_s=100",
    "states.Contact.params.approach_accel_mm_s2=500",
    "states.Contact.params.hover_mm=30",
    f"states.Contact.params.press={_PRESS}",
    *(f"states.{s}.params.motion={_ON_BODY}" for s in ("HVSearch", "Centralize", "Acquire", "SliceMatch", "SlipCheck", "Image")),
    "states.Acquire.params.n_frames=48",
    "states.Image.params.eps_mm=2",
    "states.Lift.params.speed_mm_s=40",
    "states.SafeRetract.params.speed_mm_s=40",
]
N_TARGETS = 2  # of the phantom's default targets


def _sections(path: Path) -> dict:
    data = yaml.safe_load(path.read_text())
    return {k: v for k, v in data.items() if k not in ("mission", "drivers", "inputs")}


def test_the_bench_mission_is_the_sim_mission_but_for_drivers_and_inputs() -> None:
    bench, sim = _sections(MISSION), _sections(SIM_MISSION)
    assert set(bench) == {"watchdogs", "initial", "safe_state", "states"}
    assert bench == sim
    drivers = yaml.safe_load(MISSION.read_text())["drivers"]
    assert drivers["backend"] == "hardware" and set(drivers) == {"backend", "robot", "camera", "probe", "calibration_file"}


def write_bench_files(folder: Path) -> dict[str, Path]:
    """The twin phantom's CT, HV label and targets, and a calibration file, as a bench would have them."""
    files = write_phantom(make_phantom(SEED), folder)
    targets = json.loads(files.targets.read_text())["targets_ct_mm"][:N_TARGETS]
    csv = folder / "targets.csv"
    csv.write_text("x,y,z\n" + "".join(f"{x},{y},{z}\n" for x, y, z in targets))
    calibration = save_calibration(Calibration(us_spacing_mm=(0.5, 0.5)), folder / "calibration.yaml")
    return {"ct": files.ct, "hv_label": files.hv_label, "targets": csv, "calibration": calibration}


def hil_args(host: str, files: dict[str, Path]) -> list[str]:
    twin = f"{{twin: {{seed: {SEED}, profile: {PROFILE}}}}}"
    sets = [
        f"drivers.robot.host={host}",
        # a loaded 2-core box starves the client's watchdog kicks, and stalls the fake (a Python process), past
        # the 0.1 s a real controller and client never miss: both limits get the 0.5 s of the driver tests
        # (test_ur5e.connect)
        "drivers.robot.controller_watchdog_hz=2",
        "drivers.robot.state_timeout_s=0.5",
        f"drivers.camera={twin}",
        f"drivers.probe={twin}",
        f"drivers.calibration_file={files['calibration']}",
        f"inputs.ct={{file: {files['ct']}}}",
        f"inputs.hv_label={{file: {files['hv_label']}}}",
        f"inputs.targets={{file: {files['targets']}}}",
        *FAST,
    ]
    return [arg for s in sets for arg in ("--set", s)]


@pytest.mark.slow
def test_the_liver_mission_runs_to_success_on_the_fake_ur5e_with_the_twins_sensors(tmp_path: Path, fake_factory) -> None:
    files = write_bench_files(tmp_path / "bench")
    fake = fake_factory("--seed", str(SEED), "--profile", PROFILE)
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "liverfsm", "run", str(MISSION), "--autonomy", "full", "--out", str(out), *hil_args(fake.host, files)],
        cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
    )
    log = proc.stdout + proc.stderr
    assert (out / "summary.json").is_file(), log
    summary = json.loads((out / "summary.json").read_text())
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    outcomes = {s["name"]: s["outcome"] for s in summary["states"]}

    # the drive itself: real ur_rtde against the fake controller, the twin's images
    assert summary["backend"] == "hardware"
    assert outcomes.get("Contact") == "done", log
    assert outcomes.get("HVSearch") == "found", log
    assert outcomes.get("Centralize") == "centred", log
    assert outcomes.get("Acquire") == "done", log
    context = json.loads((out / "checkpoint" / "context.json").read_text())
    contact, sweep = context["contact"]["data"], context["acquisition"]["data"]
    assert abs(contact["force_n"] - 20.0) <= 0.5  # pressed to the paper's 20 N over RTDE
    assert sweep["frames"] >= 32  # the mission's guard
    assert abs(sweep["mean_force_n"] - 20.0) < 1.5  # the servoL admittance stream held the force over the sweep
    assert 15.0 < sweep["force_range_n"][0] and sweep["force_range_n"][1] < 25.0
    assert fake.status()["protective_stop"] is False
    assert summary["trips"] == []

    # a valid run directory whatever the outcome
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run([str(rerun), "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert events[-1]["kind"] == "run_finished" and events[-1]["outcome"] == summary["outcome"]
    assert summary["retract"]["safety_normal"] is True

    if not (package_weights_exist("branch") and package_weights_exist("full")):
        pytest.xfail("no shipped U-Net weights: on the classical fallback the sim itself ends in the safe state after Register")
    # the outcome the sim backend reaches for this trial (tests/mission/test_liver_followup.py)
    assert proc.returncode == 0, log
    assert summary["outcome"] == "success" and summary["final_state"] == "Done"
    assert [s["name"] for s in summary["states"]] == [
        "Contact", "HVSearch", "Centralize", "Acquire", "Register", "SliceMatch", "SlipCheck", "Image", "Lift",
    ]
    assert summary["registration"]["tre_mm"]["median"] < 5.0  # the twin's truth: this run's world is sim-ur's
    assert len(summary["targets"]) == N_TARGETS
    for t in summary["targets"]:
        assert t["error_mm"] == pytest.approx(np.linalg.norm(np.subtract(t["estimate_mm"], t["truth_mm"])))
        assert t["error_mm"] < 5.0
        assert (out / "images" / f"target_{t['index']:03d}" / "poses.json").exists()


def doctor(*sets: str) -> subprocess.CompletedProcess:
    args = [arg for s in sets for arg in ("--set", s)]
    return subprocess.run(
        [sys.executable, "-m", "liverfsm", "doctor", str(MISSION), *args], cwd=REPO, capture_output=True, text=True, timeout=120
    )


def lines_of(proc: subprocess.CompletedProcess) -> dict[tuple[str, str], str]:
    """(device, check) -> 'ok ...' / 'FAIL ...' from the doctor's fixed-width lines."""
    out = {}
    for line in proc.stdout.splitlines():
        device, check, rest = line[:12].strip(), line[12:23].strip(), line[23:].strip()
        out[(device, check)] = rest
    return out


def test_doctor_on_the_bench_mission_with_nothing_connected(tmp_path: Path) -> None:
    proc = doctor(f"drivers.robot.host={next_loopback()}")
    lines = lines_of(proc)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert len(lines) == 9 and all(v.startswith("FAIL") for v in lines.values()), proc.stdout
    assert "Connection refused" in lines[("robot", "reachable")]
    assert "serial 000000000000" in lines[("camera", "reachable")]
    assert "calibration file not found" in lines[("probe", "calibrated")]


@pytest.mark.slow
def test_doctor_on_the_hil_setup_passes_every_check(tmp_path: Path, fake_factory) -> None:
    fake = fake_factory("--seed", str(SEED), "--profile", PROFILE)
    calibration = save_calibration(Calibration(us_spacing_mm=(0.5, 0.5)), tmp_path / "calibration.yaml")
    twin = f"{{twin: {{seed: {SEED}, profile: {PROFILE}}}}}"
    proc = doctor(f"drivers.robot.host={fake.host}", f"drivers.camera={twin}", f"drivers.probe={twin}", f"drivers.calibration_file={calibration}")
    lines = lines_of(proc)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert len(lines) == 9 and all(v.startswith("ok") for v in lines.values()), proc.stdout
    assert "Safetystatus: NORMAL" in lines[("robot", "reachable")]
    assert f"sim-ur --seed {SEED} --profile {PROFILE}" in lines[("camera", "reachable")]
    assert "160x300 B-mode" in lines[("probe", "streaming")]
