"""docs/writing-a-state.md's skeleton, copied out of the page, run as a mission on the twin.

The state module sits beside its mission in a folder of its own (resolved from there, not from
the current folder), validates, lists with ``liverfsm states``, type-checks with the project's
mypy config, runs, and writes its summary section; under a backend without a rig, validation
refuses it at the line of its ``plugin:``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from liverfsm.cli import main
from tests.test_typing import REPO

DOC = REPO / "docs" / "writing-a-state.md"


def _block(lang: str, index: int = 0) -> str:
    """The fenced ``lang`` block number ``index`` of the page."""
    found = re.findall(rf"^```{lang}\n(.*?)^```$", DOC.read_text(), re.S | re.M)
    assert len(found) > index, f"{DOC} has no {lang} block number {index}"
    return str(found[index])


@pytest.fixture()
def skeleton(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "hover.py").write_text(_block("python"))
    (folder / "hover.yaml").write_text(_block("yaml"))
    monkeypatch.chdir(tmp_path)  # not the mission's folder
    return folder


def test_the_skeleton_runs_as_a_mission(skeleton: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mission = skeleton / "hover.yaml"
    assert main(["validate", str(mission)]) == 0, capsys.readouterr()
    out = tmp_path / "run"
    assert main(["run", str(mission), "--out", str(out), "--autonomy", "full", "--no-record"]) == 0, capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_state"] == "Done"
    assert [(s["name"], s["outcome"]) for s in summary["states"]] == [("Hover", "done")]
    # the twin starts the probe tip at z = 500 mm; lift_mm: 30 in the mission
    assert summary["hover"]["height_mm"] == pytest.approx(530.0, abs=1e-6)
    assert 0.0 <= summary["hover"]["peak_force_n"] < 2.0  # in the air: sensor noise under touch_n
    # 30 mm at 20 mm/s plus the 1 s hold, on the mission clock
    assert summary["states"][0]["duration_s"] >= 2.5


def test_the_skeleton_lists_and_type_checks(skeleton: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(skeleton)
    assert main(["states", "hover:Hover"]) == 0
    listed = capsys.readouterr().out
    assert "outcomes: done, touching" in listed and "requires: rig" in listed
    assert "lift_mm: float = 20.0  [> 0, <= 100]  how far to lift the probe tip" in listed
    schema = main(["schema", "hover:Hover"])
    rules = json.loads(capsys.readouterr().out)["$defs"]["StateSpec"]["allOf"]
    consts = [r["if"]["properties"]["plugin"]["const"] for r in rules]
    assert schema == 0 and "hover:Hover" in consts and "safe_retract" in consts and len(consts) == len(set(consts))
    assert main(["typecheck", str(skeleton / "hover.py")]) == 0, capsys.readouterr()
    assert "typecheck: 0 error(s) in 1 file(s)" in capsys.readouterr().err


def test_typecheck_reports_a_wrong_param_type_in_the_users_file_only(skeleton: Path, capsys: pytest.CaptureFixture[str]) -> None:
    broken = skeleton / "hover.py"
    source = broken.read_text()
    assert "T_base_from_tcp[2, 3] += p.lift_mm" in source
    broken.write_text(source.replace("T_base_from_tcp[2, 3] += p.lift_mm", "T_base_from_tcp[2, 3] += p.lift_mm.upper()"))
    assert main(["typecheck", str(broken)]) == 1
    captured = capsys.readouterr()
    errors = [line for line in captured.out.splitlines() if ": error:" in line]
    assert len(errors) == 1 and '"float" has no attribute "upper"' in errors[0], captured.out
    assert errors[0].split(":")[0].endswith("hover.py") and "typecheck: 1 error(s) in 1 file(s)" in captured.err
    assert main(["typecheck", str(skeleton / "hover.yaml")]) == 2 and "not a Python file" in capsys.readouterr().err


def test_a_rig_state_under_a_backend_without_a_rig_is_refused_where_it_is_named(skeleton: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mission = skeleton / "hover.yaml"
    mission.write_text(mission.read_text().replace("backend: sim", "backend: none"))
    plugin_line = 1 + mission.read_text().splitlines().index("    plugin: hover:Hover")
    assert main(["validate", str(mission)]) == 2
    err = capsys.readouterr().err
    assert f"{mission}:{plugin_line}:" in err and "requires a 'rig', which backend 'none' does not provide (it provides nothing)" in err, err


def test_the_pages_stub_rig_test_passes_on_the_skeleton(skeleton: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    code = _block("python", 1)
    assert 'monkeypatch.syspath_prepend("path/to/mine")' in code
    namespace: dict[str, object] = {}
    exec(compile(code.replace("path/to/mine", str(skeleton)), str(DOC), "exec"), namespace)
    test = namespace["test_hover_lifts_off_the_slab"]
    assert callable(test)
    test(monkeypatch)  # the page's assertions: Hover lifted off the pressed slab reads no force
