"""A slip of the phantom between SliceMatch and Image (issue 15): SlipCheck sees it and follows it.

The twin's ``phantom_slip`` fault slides the phantom 3 mm along +x on the table at SlipCheck's
first control tick, after SliceMatch. Image takes one frame per target at r_x, as the
evaluation does, so each target's true plane distance is that frame's. With the check the
confluence's sweep measures the slip within 0.5 mm, the estimates follow and the targets are
imaged within 1 mm; with the check told to apply nothing under 10 mm (the same sweep, the same
timing) every target is imaged ~3 mm off its plane. A run without a slip changes nothing (the
noise of the measure stays under min_move_mm).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from liverfsm.eval.trial import DETERMINISTIC, TIMEOUTS

REPO = Path(__file__).resolve().parents[2]
MISSION = REPO / "missions" / "liver_followup.yaml"
SEED = 0
SLIP_MM = 3.0


def run_mission(out: Path, *args: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "liverfsm", "run", str(MISSION), "--autonomy", "full", "--no-record", "--quiet", "--out", str(out),
         "--seed", str(SEED), "--set", "states.Image.params.eps_mm=0",
         *(a for kv in [*TIMEOUTS, *DETERMINISTIC] for a in ("--set", kv)), *args],
        cwd=REPO, capture_output=True, text=True, timeout=1700,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads((out / "summary.json").read_text())


def plane_distances_mm(summary: dict) -> np.ndarray:
    return np.array([t["true_plane_distance_mm"][0] for t in summary["targets"]])


@pytest.mark.slow
@pytest.mark.timeout(1800)  # three whole missions: minutes on a loaded machine
def test_a_slip_before_imaging_is_measured_and_followed(tmp_path: Path) -> None:
    checked = run_mission(tmp_path / "checked", "--fault", f"phantom_slip@SlipCheck={SLIP_MM:g}")
    unchecked = run_mission(tmp_path / "unchecked", "--set", "states.SlipCheck.params.min_move_mm=10", "--fault", f"phantom_slip@SlipCheck={SLIP_MM:g}")
    quiet = run_mission(tmp_path / "quiet")

    report = checked["slip_check"]
    assert report["x_accepted"] and report["measured_x_mm"] == pytest.approx(SLIP_MM, abs=0.5)  # 3.13 when written
    assert report["applied_mm"][0] == report["measured_x_mm"] and report["applied_mm"][1:] == [0.0, 0.0]
    off, on = plane_distances_mm(unchecked), plane_distances_mm(checked)
    assert len(on) == len(off) == 6
    assert np.all(off > 2.0) and np.all(on <= 1.0)  # written: 2.85-3.21 mm against 0.06-0.28 mm
    assert unchecked["slip_check"]["applied_mm"] == [0.0, 0.0, 0.0]
    assert unchecked["slip_check"]["measured_x_mm"] == pytest.approx(report["measured_x_mm"], abs=0.3)  # the same slip seen

    assert quiet["slip_check"]["applied_mm"] == [0.0, 0.0, 0.0]
    assert abs(quiet["slip_check"]["measured_x_mm"]) < 0.5
    assert np.all(plane_distances_mm(quiet) <= 1.0)
