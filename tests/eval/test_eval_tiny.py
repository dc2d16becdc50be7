"""A tiny evaluation end to end on the digital twin: structure, a known-good case, the cache,
the eps derivation against a real sweep, and results that do not depend on --workers."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from liverfsm.drivers.sim.scores import ScoredTarget
from liverfsm.eval.cli import register  # noqa: F401 - the entry point's module imports
from liverfsm.eval.missions import ref_path
from liverfsm.eval.runner import EvalConfig, cached, load_results, run_evaluation
from liverfsm.eval.success import EPS_CURVE_MM, found_at
from liverfsm.eval.trial import TrialSpec, _engine_run, shipped_weights

pytestmark = pytest.mark.slow

SEED = 1


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[EvalConfig, Path]:
    out = tmp_path_factory.mktemp("eval") / "out"
    config = EvalConfig(
        experiments=["segmentation", "targets", "mission"], trials=1, targets=4, seed=SEED, profile="ideal",
        methods=["default", "no_slice_match"], workers=1, out=out, plots=True,
    )
    run_evaluation(config)
    return config, out


def test_results_structure_and_a_known_good_case(tiny: tuple[EvalConfig, Path]) -> None:
    config, out = tiny
    doc = json.loads((out / "results.json").read_text())
    assert doc["profile"] == "ideal" and doc["target_seeds"] == [SEED]
    assert set(doc["targets"]) == {"default", "no_slice_match"}
    assert set(doc["registration"]) == {"best"}  # both methods share one registration
    (trial,) = doc["trials"]
    assert [r["name"] for r in trial["runs"]] == ["prefix", "reg_best", "tgt_default", "tgt_no_slice_match", "mission"]
    assert all(r["outcome"] == "success" for r in trial["runs"])
    for name, s in doc["targets"].items():
        assert s["eps_mm"] == list(EPS_CURVE_MM)
        assert len(s["mean"]) == len(EPS_CURVE_MM)
        assert np.all(np.diff(s["mean"]) >= 0)
        assert set(s["headline"]) == {"1", "3", "5", "9"}
        assert len(trial["targets"][name]["targets"]) == 4
    # ideal profile: the registration is good, so the estimate alone finds most targets at 5 mm
    assert doc["targets"]["no_slice_match"]["headline"]["5"]["mean"] >= 75.0
    assert doc["targets"]["default"]["headline"]["9"]["mean"] >= 75.0
    assert doc["registration"]["best"]["tre_median_mm"] < 4.0
    # ideal: no calibration error, so the probe's frame is the true one; the true mapping's Dice is the ceiling
    reg = trial["registration"]["best"]
    np.testing.assert_allclose(reg["tre_probe_per_target_mm"], reg["tre_per_target_mm"], atol=0.05)
    assert max(reg["calibration_error_per_target_mm"]) < 1e-6
    assert 0.4 < doc["registration"]["best"]["at_truth"]["dice"]["mean"] < 1.0
    assert doc["registration"]["best"]["after"]["dice"]["mean"] > 0.8 * doc["registration"]["best"]["at_truth"]["dice"]["mean"]
    # segmentation: the truth masks were taken at the acquired frames' poses, so a working model scores well
    seg = {s["model"]: s for s in doc["segmentation"]}
    assert set(seg) == {"full", "branch"}
    assert seg["full"]["frames"] == trial["acquired_frames"] >= 32
    assert seg["full"]["dice"]["mean"] > 0.4
    # the mission experiment: the shipped mission whole with the twin's 6 targets, its time per state
    mission = doc["mission"]
    assert mission["runs"] == mission["completed"] == 1 and mission["targets"] == 6
    assert mission["found"] >= 5  # ideal: the registration alone puts the targets inside Image's +-5 mm
    assert 60.0 < mission["median_s"] < 250.0
    assert mission["median_s"] == pytest.approx(sum(mission["states_s"].values()), abs=0.5)  # one run: its states add up
    assert list(mission["states_s"])[:2] == ["Contact", "HVSearch"] and "Image" in mission["states_s"]
    report = (out / "report.md").read_text()
    assert "measured on a physical phantom" in report and "| no_slice_match |" in report
    assert "## The mission as it ships" in report and f"| **mission** | **{mission['median_s']:.1f}**" in report
    assert (out / "success_vs_eps.png").stat().st_size > 5000


def test_cached_trials_are_reused(tiny: tuple[EvalConfig, Path]) -> None:
    config, out = tiny
    before = load_results(out)
    stamp = (out / "trials" / f"seed_{SEED:04d}" / "result.json").stat().st_mtime
    again = run_evaluation(config.model_copy(update={"plots": False}))
    assert (out / "trials" / f"seed_{SEED:04d}" / "result.json").stat().st_mtime == stamp
    assert again.targets["default"].mean == before.targets["default"].mean
    assert again.wall_s < 30


def test_a_cached_trial_of_other_weights_is_not_reused(tiny: tuple[EvalConfig, Path]) -> None:
    """The trial's cache key holds the shipped U-Nets' digests: a result made with other weights is stale."""
    config, out = tiny
    spec = next(s for s in config.specs() if s.seed == SEED)
    assert spec.weights == shipped_weights() and all(v is None or len(v) == 16 for v in spec.weights.values())
    assert cached(out, spec) is not None
    other = spec.model_copy(update={"weights": {**spec.weights, "full": "0" * 16}})
    assert cached(out, other) is None


def test_eps_derivation_matches_a_real_sweep(tiny: tuple[EvalConfig, Path]) -> None:
    """Image at eps = 3 mm for real (7 frames per target) agrees with the curve derived from one frame."""
    config, out = tiny
    folder = out / "trials" / f"seed_{SEED:04d}"
    doc = json.loads((folder / "result.json").read_text())
    spec = TrialSpec.model_validate(doc["spec"])
    spec = spec.model_copy(update={"mission": str(ref_path(spec.mission))})  # the spec names the packaged mission
    targets = [f"inputs.targets={{file: {folder / 'targets.csv'}}}"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result, summary = _engine_run(
            spec, out / "sweep3", [*targets, "states.Image.params.eps_mm=3", "states.Image.params.save_png=true"],
            folder / "reg_best", "SliceMatch",
        )
    assert result.outcome == "success"
    derived = [found_at(t["plane_distance_mm"], t["inside"], 3.0) for t in doc["targets"]["default"]["targets"]]
    real = [bool(t.found) for t in summary.section_list("targets", ScoredTarget)]
    assert real == derived


def test_ctrl_c_stops_the_evaluation_and_says_how_to_resume(tmp_path: Path) -> None:
    """Ctrl-C during a trial: the command exits 130 within seconds and says where the cache is."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "liverfsm", "eval", "--experiments", "targets", "--target-trials", "1", "--targets", "4",
           "--methods", "no_slice_match", "--profile", "ideal", "--workers", "1", "--no-plots", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while not (out / "trials").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)  # inside the trial's mission
    proc.send_signal(signal.SIGINT)
    sent = time.monotonic()
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, output[-2000:]
    assert time.monotonic() - sent < 30.0
    assert f"interrupted; the trials that finished are cached in {out}" in output
