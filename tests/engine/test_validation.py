"""Every class of mission error is found before anything moves, with its file:line."""

from __future__ import annotations

from pathlib import Path

import pytest

from liverfsm.mission import load_mission
from liverfsm.yamlsource import SourceError

from .helpers import TOY, write_mission

GOOD = f"""\
initial: A
safe_state: Safe
states:
  A:
    plugin: "{TOY}:Count"
    params: {{by: 2}}
    on: {{done: B}}
  B:
    plugin: "{TOY}:ReadCount"
    on: {{done: Done}}
  Safe:
    plugin: "{TOY}:Retract"
    on: {{done: Failed}}
  Done: {{terminal: success}}
  Failed: {{terminal: failure}}
"""


def problems(path: Path, overrides: list[str] | None = None) -> list[str]:
    with pytest.raises(SourceError) as info:
        load_mission(path, overrides or [])
    return [p.format() for p in info.value.problems]


def test_good_mission_loads(tmp_path: Path) -> None:
    mission = load_mission(write_mission(tmp_path, GOOD))
    assert list(mission.states) == ["A", "B", "Safe", "Done", "Failed"]
    assert mission.states["A"].params.by == 2  # type: ignore[union-attr]


@pytest.mark.parametrize(
    "old, new, expected",
    [
        # unknown key, at its own line (line numbers count the 2-line header)
        ("    params: {by: 2}\n", "    params: {by: 2}\n    colour: red\n", ":9: states.A.colour: unknown key"),
        # unknown plugin
        (f'"{TOY}:ReadCount"', '"nope"', ":11: states.B.plugin: unknown state 'nope'"),
        # outcome the plugin does not declare
        ("    on: {done: B}\n", "    on: {done: B, fail: B}\n", ":9: states.A.on.fail: plugin"),
        # declared outcome left unmapped (Flaky declares done and failed)
        (f'"{TOY}:ReadCount"', f'"{TOY}:Flaky"', ":12: states.B.on: outcome 'failed' is not mapped"),
        # transition to an undefined state
        ("on: {done: Done}", "on: {done: Nowhere}", ":12: states.B.on.done: transition to undefined state 'Nowhere'"),
        # params failing the plugin's Params model: range, type, NaN
        ("{by: 2}", "{by: 0}", ":8: states.A.params.by: must be greater than or equal to 1"),
        ("{by: 2}", "{by: two}", ":8: states.A.params.by: must be a valid integer"),
        ("{by: 2}", "{by: .nan}", ":8: states.A.params.by: must be a finite number"),
        ("{by: 2}", "{by: 2, speed: 3}", ":8: states.A.params.speed: unknown key"),
        # no safe_state
        ("safe_state: Safe\n", "", ":1: safe_state: required key is missing"),
        # safe_state names nothing
        ("safe_state: Safe\n", "safe_state: Ghost\n", ":4: safe_state: state 'Ghost' is not defined"),
        # no success terminal
        ("Done: {terminal: success}", "Done: {terminal: failure}", ":5: states: no state is 'terminal: success'"),
        # bad guard
        ("    on: {done: Done}\n", "    on: {done: Done, guard_failed: Done}\n    guard: ctx.count >\n", ":13: states.B.guard: bad guard"),
        # safe state routing to itself
        ("on: {done: Failed}", "on: {done: Safe}", ":15: states.Safe.on.done: the safe state cannot re-enter itself"),
    ],
)
def test_each_error_class_has_its_line(tmp_path: Path, old: str, new: str, expected: str) -> None:
    assert old in GOOD, old
    path = write_mission(tmp_path, GOOD.replace(old, new, 1))
    found = problems(path)
    assert any(expected in p for p in found), found
    assert all(p.startswith(str(path)) for p in found), found


def test_unreachable_state(tmp_path: Path) -> None:
    path = write_mission(tmp_path, GOOD + f'  Orphan:\n    plugin: "{TOY}:Count"\n    on: {{done: Done}}\n')
    assert any(":18: states.Orphan: state 'Orphan' is unreachable from 'A'" in p for p in problems(path))


def test_read_before_any_write_is_refused(tmp_path: Path) -> None:
    # B reads ctx.count, but now nothing before it writes it
    path = write_mission(tmp_path, GOOD.replace(f'"{TOY}:Count"', f'"{TOY}:Flaky"').replace("{by: 2}", "{}").replace("on: {done: B}", "on: {done: B, failed: B}"))
    found = problems(path)
    assert any(":11: states.B.plugin: reads context key 'count' that no earlier state or input writes" in p for p in found), found


def test_yaml_syntax_error_has_a_line(tmp_path: Path) -> None:
    path = write_mission(tmp_path, GOOD.replace("  B:\n", "  B: [unclosed\n"))
    found = problems(path)
    assert len(found) == 1 and found[0].startswith(f"{path}:11: YAML syntax error"), found


def test_several_problems_are_all_reported(tmp_path: Path) -> None:
    text = GOOD.replace("{by: 2}", "{by: -1}").replace("on: {done: Done}", "on: {done: Nowhere}")
    found = problems(write_mission(tmp_path, text))
    assert len(found) == 2, found


def test_override_is_validated_like_the_file(tmp_path: Path) -> None:
    path = write_mission(tmp_path, GOOD)
    found = problems(path, ["states.A.params.by=-3"])
    assert found == [f"{path} (--set states.A.params.by=-3): states.A.params.by: must be greater than or equal to 1"]


def test_override_to_a_missing_path_is_an_error(tmp_path: Path) -> None:
    path = write_mission(tmp_path, GOOD)
    found = problems(path, ["states.Nope.params.by=3"])
    assert found == [f"--set #1: states.Nope: does not exist in {path} (from --set states.Nope.params.by=3)"]


def test_override_changes_the_value(tmp_path: Path) -> None:
    mission = load_mission(write_mission(tmp_path, GOOD), ["states.A.params.by=7"])
    assert mission.states["A"].params.by == 7  # type: ignore[union-attr]


def test_bad_watchdog_and_backend_settings(tmp_path: Path) -> None:
    header = f'mission: {{name: toy}}\ndrivers: {{backend: "{TOY}:ToyBackend", clock: sundial}}\n'
    body = f'watchdogs:\n  - monitor: "{TOY}:ToyLimit"\n    params: {{limit: -1}}\n' + GOOD
    found = problems(write_mission(tmp_path, body, header=header))
    assert any(":2: drivers.clock: must be 'virtual' or 'wall'" in p for p in found), found
    assert any(":5: watchdogs[0].params.limit: must be greater than 0" in p for p in found), found
