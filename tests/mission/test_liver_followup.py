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
    assert [s["name"] for s in summary["states"]][:8] == ["Contact", "HVSearch", "Centralize", "Acquire", "Register", "SliceMatch", "SlipCheck", "Image"]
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


STOP_AFTER_CENTRALIZE = [
    "--set", "states.Centralize.on.centred=Hold",
    "--set", "states.Hold={plugin: wait, params: {seconds: 0}, on: {done: Done, failed: Acquire}}",
]


def _true_confluence_base_mm(seed: int) -> np.ndarray:
    from liverfsm.cancel import CancelScope
    from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig
    from liverfsm.geometry import apply

    world = make_sim_rig(SimSettings(seed=seed, profile="bench"), CancelScope(), None).world
    return world.ct_to_base(apply(world.phantom.T_ct_from_phantom, np.asarray(world.phantom.confluence_mm))[None])[0]


@pytest.mark.slow
def test_the_ct_informed_search_finds_a_confluence_40_mm_off_the_contact_point(tmp_path: Path) -> None:
    """Seed 9's confluence lies 40+ mm to the side of the contact point: the body-surface fit to the CT skin
    predicts it, and HVSearch finds it within the spiral around the prediction (no wide search)."""
    proc, summary, _ = run(tmp_path / "run", "--seed", "9", "--no-record", *STOP_AFTER_CENTRALIZE)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    outcomes = {s["name"]: s["outcome"] for s in summary["states"]}
    assert outcomes["HVSearch"] == "found" and "HVSearchWide" not in outcomes and outcomes["Centralize"] == "centred"
    ctx = json.loads((tmp_path / "run" / "checkpoint" / "context.json").read_text())
    hit, p0 = ctx["hv_hit"]["data"], np.asarray(ctx["contact"]["data"]["p0_mm"])
    truth = _true_confluence_base_mm(9)
    assert np.linalg.norm(p0[:2] - truth[:2]) >= 40.0  # the premise: a 40 mm off-centre contact
    assert hit["waypoints_tried"] <= 9  # inside the spiral around the prediction
    assert np.linalg.norm(np.asarray(hit["predicted_mm"]) - truth[:2]) < 12.0
    assert np.linalg.norm(np.asarray(hit["position_mm"][:2]) - truth[:2]) < 20.0


@pytest.mark.slow
def test_a_confluence_off_the_authors_line_is_found_by_the_wide_search(tmp_path: Path) -> None:
    """The authors' search alone (start: contact): seed 9's HVSearch misses, HVSearchWide finds it."""
    only_authors = ["--set", "states.HVSearch.params.start=contact"]
    proc, summary, _ = run(tmp_path / "run", "--seed", "9", "--no-record", *STOP_AFTER_CENTRALIZE, *only_authors)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    outcomes = {s["name"]: s["outcome"] for s in summary["states"]}
    assert outcomes["HVSearch"] == "not_found" and outcomes["HVSearchWide"] == "found" and outcomes["Centralize"] == "centred"
