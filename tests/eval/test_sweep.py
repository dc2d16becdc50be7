"""The study file and the commands' checks, without running a trial: located errors, the points
a study makes, --dry-run, --executor ray without Ray, and missions found through the package."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from liverfsm.cli import main
from liverfsm.eval.missions import find_mission, localize, mission_ref, packaged_missions_dir, ref_path
from liverfsm.eval.runner import EvalConfig, default_mission
from liverfsm.eval.study import load_study
from liverfsm.yamlsource import SourceError

BAD = """\
study:
  name: has spaces
mission: liver_followup
experiments: [targets, imaging]
trials: 0
axes:
  force:
    states.Contact.params.press:
      - {target_force_n: 20}
      - {target_force_n: 99}
  nowhere:
    states.NoSuchState.params.x: [1]
  length:
    states.Acquire.params.length_mm: [40, 60]
    states.Acquire.params.n_frames: [64]
colour: blue
"""


def test_a_bad_study_file_gets_every_problem_at_its_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(BAD)
    assert main(["sweep", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"{path}:2: study.name: string should match pattern '^[A-Za-z0-9_.-]+$'",
        f"{path}:4: experiments: unknown experiment(s) imaging: expected segmentation, registration, targets, mission, robustness",
        f"{path}:5: trials: must be greater than or equal to 1",
        f"{path}:16: colour: unknown key",
    ]
    # with the study's own keys right, the axes: one axis's keys step together
    path.write_text(BAD.replace("has spaces", "ok").replace(", imaging", "").replace("trials: 0", "trials: 1").replace("colour: blue\n", ""))
    assert main(["sweep", str(path), "--dry-run"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"{path}:13: axes.length: the keys of one axis step together, so they need as many values each (got 2, 1)",
    ]
    # then every point's overrides, loaded into the mission, each problem at the value that caused it
    path.write_text(path.read_text().replace("n_frames: [64]", "n_frames: [64, 32]"))
    with pytest.raises(SourceError) as caught:
        load_study(path)
    lines = [p.format() for p in caught.value.problems]
    assert lines == [
        f"{path}:10: states.Contact.params.press.target_force_n: must be less than or equal to 45 (--set states.Contact.params.press={{\"target_force_n\": 99}})",
        f"{path}:12: states.NoSuchState: does not exist in {default_mission()} (--set states.NoSuchState.params.x=1)",
    ]


def test_a_missing_mission_and_an_override_of_the_study_are_located(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "s.yaml"
    path.write_text("study: {name: s}\nmission: nope\naxes:\n  a: {states.Acquire.params.length_mm: [40]}\n")
    assert main(["sweep", str(path), "--dry-run"]) == 2
    assert capsys.readouterr().err.startswith(f"{path}:2: mission: mission 'nope': no such file, nor a packaged mission (")
    assert main(["sweep", str(path), "--set", "mission=liver_followup", "--set", "trials=x", "--dry-run"]) == 2
    assert capsys.readouterr().err.splitlines() == [f"{path} (--set trials=x): trials: must be a valid integer, unable to parse string as an integer"]


def test_points_grid_zip_and_profiles(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "s.yaml"
    path.write_text(
        "study: {name: s}\ntrials: 3\nprofiles: [ideal, bench]\nset: {states.Image.params.save_png: false}\n"
        "axes:\n  length: {states.Acquire.params.length_mm: [40, 60]}\n"
        "  eps0:\n    states.HVSearch.params.area_threshold_px: [400, 800]\n    states.HVSearchWide.params.area_threshold_px: [400, 800]\n"
    )
    study = load_study(path)
    assert study.axis_names() == ["profile", "length", "eps0"]
    assert len(study.points) == 2 * 2 * 2
    p = study.points[3]
    assert (p.profile, p.values["length"]) == ("ideal", 60)
    assert p.overrides == ["states.Image.params.save_png=false", "states.Acquire.params.length_mm=60",
                           "states.HVSearch.params.area_threshold_px=800", "states.HVSearchWide.params.area_threshold_px=800"]
    # the same overrides on another profile are another point, cached apart
    assert study.points[7].overrides == p.overrides and study.points[7].key(study.mission) != p.key(study.mission)
    zipped = load_study(path, ["combine=zip", "profiles=[bench]"])
    assert [pt.values["length"] for pt in zipped.points] == [40, 60] and [pt.values["eps0"]["states.HVSearch.params.area_threshold_px"] for pt in zipped.points] == [400, 800]
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "8 points x 3 seeds = 24 trials: 0 cached, 24 to run" in out
    assert "profile=bench, length=60, eps0=(HVSearch.area_threshold_px=800, HVSearchWide.area_threshold_px=800)" in out
    assert not (tmp_path / "out").exists()


def test_executor_ray_without_ray_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as where it is not installed
    assert main(["eval", "--executor", "ray", "--trials", "1", "--out", str(tmp_path / "e")]) == 2
    assert capsys.readouterr().err.strip() == "liverfsm eval: --executor ray needs Ray: pip install 'liverfsm[cluster]' (./install.sh installs it)"
    study = tmp_path / "s.yaml"
    study.write_text("study: {name: s}\ntrials: 1\naxes:\n  a: {states.Acquire.params.length_mm: [40]}\n")
    assert main(["sweep", str(study), "--executor", "ray", "--out", str(tmp_path / "s")]) == 2
    assert "pip install 'liverfsm[cluster]'" in capsys.readouterr().err
    assert not (tmp_path / "e" / "trials").exists() and not (tmp_path / "s").exists()


def test_missions_are_found_through_the_package(tmp_path: Path) -> None:
    assert default_mission().parent == packaged_missions_dir() and default_mission().is_file()
    assert find_mission("liver_followup") == default_mission() == find_mission("liver_followup.yaml")
    ref = EvalConfig(trials=1).specs()[0].mission
    text = default_mission().read_text()
    assert ref == mission_ref(default_mission()) and ref.startswith("package:liver_followup.yaml#sha256=")
    assert ref_path(ref) == default_mission() and localize(ref, text, tmp_path) == default_mission()
    # a node whose copy differs (another version) runs the driver's text instead, from its scratch folder
    mine = tmp_path / "m.yaml"
    mine.write_text(text)
    changed = text.replace("max_force_n: 35", "max_force_n: 30")
    other = mission_ref(mine)
    mine.write_text(changed)
    local = localize(other, text, tmp_path / "scratch")
    assert local.parent == tmp_path / "scratch" and local.read_text() == text
    # the digest is part of the trial's cache key: the edited mission is another spec
    assert mission_ref(mine) != other and json.dumps(mission_ref(mine)).count("#sha256=") == 1
    with pytest.raises(ValueError, match="digest"):
        localize(other, changed, tmp_path / "scratch")
