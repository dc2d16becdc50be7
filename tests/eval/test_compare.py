"""liverfsm.eval.compare: two results.json are equal but for their times and where they ran."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

from liverfsm.eval.compare import differences, main


def _results() -> dict[str, Any]:
    return {
        "config": {"out": "logs/a", "workers": 1, "executor": "local", "seed": 7100, "trials": 1},
        "versions": {"liverfsm": "0.1"},
        "registration": {"paper": {"tre_median_mm": 1.4990229751378312, "trials_ok": 1}},
        "durations": {"states_s": {"Register": 12.5}, "states_wall_s": {"Register": 8.25}, "trial_wall_s": {"mean": 53.5, "n": 1}},
        "trials": [{"cpu_s": 50.1, "wall_s": 53.5, "runs": [{"states": [{"duration_s": 2.0, "wall_s": 0.2}]}], "targets": []}],
        "wall_s": 53.6,
        "cpu_s": 50.1,
    }


def test_times_and_run_fields_are_left_out_every_other_leaf_counts() -> None:
    a = _results()
    b = copy.deepcopy(a)
    b["config"].update(out="logs/b", workers=2)
    b["durations"]["states_wall_s"]["Register"] = 9.6
    b["trials"][0].update(cpu_s=46.0, wall_s=50.2)
    b["trials"][0]["runs"][0]["states"][0]["wall_s"] = 0.3
    b["wall_s"], b["cpu_s"] = 50.3, 46.0
    assert differences(a, b) == []
    b["registration"]["paper"]["tre_median_mm"] = 1.4990230334890335  # the last digits count
    b["durations"]["states_s"]["Register"] = 12.0  # mission-clock durations are figures
    b["config"]["seed"] = 7101
    b["trials"][0]["targets"] = [{"index": 0}]
    assert differences(a, b) == [
        (".config.seed", 7100, 7101),
        (".durations.states_s.Register", 12.5, 12.0),
        (".registration.paper.tre_median_mm", 1.4990229751378312, 1.4990230334890335),
        (".trials[0].targets", [], "(absent)"),
        (".trials[0].targets[0].index", "(absent)", 0),
    ]


def test_command_line_exit_status_and_output(tmp_path: Path, capsys: Any) -> None:
    a = tmp_path / "a"
    a.mkdir()
    (a / "results.json").write_text(json.dumps(_results()))
    b = _results()
    b["config"]["out"], b["wall_s"] = "elsewhere", 1.0
    (tmp_path / "b.json").write_text(json.dumps(b))
    assert main([str(a), str(tmp_path / "b.json")]) == 0  # a folder or the file itself
    assert "identical" in capsys.readouterr().out
    b["registration"]["paper"]["trials_ok"] = 0
    (tmp_path / "b.json").write_text(json.dumps(b))
    assert main([str(a), str(tmp_path / "b.json")]) == 1
    assert ".registration.paper.trials_ok: 1 != 0" in capsys.readouterr().out
    (tmp_path / "bad.json").write_text("{\n  nope")
    assert main([str(a), str(tmp_path / "bad.json")]) == 2
    assert f"{tmp_path / 'bad.json'}:2: not JSON" in capsys.readouterr().err
    assert main([str(a), str(tmp_path / "missing")]) == 2
