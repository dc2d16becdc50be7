"""The liver follow-up mission end to end on the digital twin (issue 5)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
MISSION = REPO / "missions" / "liver_followup.yaml"


def run(out: Path, *args: str, timeout: float = 400) -> tuple[subprocess.CompletedProcess, dict, list[dict]]:
    proc = subprocess.run(
        [sys.executable, "-m", "liverfsm", "run", str(MISSION), "--autonomy", "full", "--out", str(out), *args],
        cwd=REPO, capture_output=True, text=True, timeout=timeout,
    )
    summary = json.loads((out / "summary.json").read_text())
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    return proc, summary, events


@pytest.fixture(scope="module")
def default_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess, dict, list[dict], Path]:
    out = tmp_path_factory.mktemp("liver") / "run"
    proc, summary, events = run(out)
    return proc, summary, events, out


@pytest.mark.slow
def test_default_run_succeeds_with_every_target_reported(default_run) -> None:
    proc, summary, events, out = default_run
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert summary["outcome"] == "success" and summary["final_state"] == "Done"
    assert [s["name"] for s in summary["states"]][:7] == ["Contact", "HVSearch", "Centralize", "Acquire", "Register", "SliceMatch", "Image"]
    targets = summary["targets"]
    assert len(targets) >= 3
    for t in targets:
        assert len(t["ct_mm"]) == 3 and len(t["estimate_mm"]) == 3 and len(t["truth_mm"]) == 3
        assert t["error_mm"] == pytest.approx(np.linalg.norm(np.subtract(t["estimate_mm"], t["truth_mm"])))
        assert (out / "images" / f"target_{t['index']:03d}" / "poses.json").exists()
    reg = summary["registration"]
    assert reg["after"]["dice"] > reg["before"]["dice"]
    assert reg["tre_mm"]["median"] < 5.0


@pytest.mark.slow
def test_three_bench_seeds_succeed_with_median_plane_error_under_1_mm(tmp_path: Path) -> None:
    errors: list[float] = []
    for seed in (1, 2, 3):
        proc, summary, _ = run(tmp_path / f"seed{seed}", "--seed", str(seed), "--profile", "bench")
        assert proc.returncode == 0, f"seed {seed}: " + proc.stdout + proc.stderr
        errors += [t["plane_error_mm"] for t in summary["targets"]]
    assert np.median(errors) <= 1.0, np.round(errors, 2).tolist()


@pytest.mark.slow
def test_policy_changes_through_set_only(tmp_path: Path) -> None:
    # an impossible quality bar and one retry: Register must retry once, then take the exhausted route
    proc, summary, events = run(
        tmp_path / "run", "--set", "states.Register.params.min_quality=1.0", "--set", "states.Register.retry.max=1"
    )
    assert proc.returncode == 1
    retries = [e for e in events if e["kind"] == "retry" and e["state"] == "Register"]
    assert [r["attempt"] for r in retries] == [2]
    assert [e["attempts"] for e in events if e["kind"] == "retries_exhausted"] == [2]
    assert summary["final_state"] == "Aborted"
    effective = (tmp_path / "run" / "mission.yaml").read_text()
    assert "min_quality: 1.0" in effective


@pytest.mark.slow
def test_yawed_placement_reaches_success(tmp_path: Path) -> None:
    proc, summary, _ = run(
        tmp_path / "run", "--set", "drivers.placement={x_mm: [430, 430], y_mm: [0, 0], yaw_deg: [10, 10]}"
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert np.median([t["plane_error_mm"] for t in summary["targets"]]) <= 1.5


def test_search_offsets_authors_line_and_the_wide_lines() -> None:
    from liverfsm.states.hv_search import search_offsets

    authors = search_offsets("line", 10.0, 30.0, 50.0)
    assert len(authors) == 1 + 6 + 10 and authors[0].tolist() == [0.0, 0.0]
    assert set(np.unique(authors[7:, 1])) == {0.0}  # one inferior-superior line, through the contact point
    wide = search_offsets("line", 10.0, 0.0, 50.0, (-35.0, 35.0))
    assert len(wide) == 22 and set(np.unique(wide[:, 1])) == {-35.0, 35.0}
    assert np.all(np.diff(np.abs(wide[:, 0])) >= 0)  # nearest rows first


@pytest.mark.slow
def test_a_confluence_off_the_authors_line_is_found_by_the_wide_search(tmp_path: Path) -> None:
    """Seed 9's confluence lies 40 mm to the side of the contact point: HVSearch misses, HVSearchWide finds it."""
    stop = ["--set", "states.Centralize.on.centred=Hold", "--set", "states.Hold={plugin: wait, params: {seconds: 0}, on: {done: Done, failed: Acquire}}"]
    proc, summary, _ = run(tmp_path / "run", "--seed", "9", "--no-record", *stop)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    outcomes = {s["name"]: s["outcome"] for s in summary["states"]}
    assert outcomes["HVSearch"] == "not_found" and outcomes["HVSearchWide"] == "found" and outcomes["Centralize"] == "centred"
