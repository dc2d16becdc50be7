"""Fuzzing the mission loader and the ``--set`` parser with hypothesis.

Whatever the text, loading and checking a mission raises only :class:`SourceError`, and
every problem formats as ``where: message`` with a line number (or ``--set #n``).
"""

from __future__ import annotations

import re
from typing import Any

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from liverfsm.mission import check_document
from liverfsm.yamlsource import Document, SourceError, apply_overrides, parse_document, parse_override

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)
WHERE = re.compile(r"^(m\.yaml:\d+|m\.yaml \(--set .*\)|--set #\d+)$")

VALID = """\
mission: {name: fuzz}
initial: A
safe_state: Safe
states:
  A:
    plugin: wait
    params: {seconds: 0.5}
    timeout_s: 5
    retry: {max: 1, on: [failed]}
    on: {done: Done, failed: Safe}
  Safe:
    plugin: log
    on: {done: Failed}
  Done: {terminal: success}
  Failed: {terminal: failure}
"""

YAML_BITS = [
    "mission:", "states:", "initial:", "safe_state:", "plugin:", "params:", "on:", "retry:", "terminal:",
    "{", "}", "[", "]", ":", ",", "-", "&a", "*a", "!!python/object", "!!binary", "? ", "|", ">", "'", '"',
    "\t", "\n", "  ", ".nan", ".inf", "-1", "0", "1e400", "null", "~", "true", "A", "Safe", "Done", "wait",
    "log", "success", "failure", "%YAML 1.2", "---", "...", "#", "\x00", "\ufeff", "é", "<<: *a",
]


def assert_located(exc: SourceError) -> None:
    assert exc.problems, "a SourceError with no problem"
    for p in exc.problems:
        line = p.format()
        assert "\n" not in line, line
        assert WHERE.match(p.where), p.where
        assert line.startswith(p.where + ": ") and line[len(p.where) + 2:].strip(), line


def load_text(text: str) -> None:
    try:
        check_document(parse_document(text, "m.yaml"))
    except SourceError as exc:
        assert_located(exc)


@FUZZ
@given(st.text(max_size=300))
def test_random_text_only_raises_source_error(text: str):
    load_text(text)


@FUZZ
@given(st.lists(st.sampled_from(YAML_BITS) | st.text(max_size=8), max_size=60).map("".join))
def test_yamlish_text_only_raises_source_error(text: str):
    load_text(text)


@FUZZ
@given(st.integers(0, len(VALID) - 1), st.integers(0, 40), st.text(max_size=12))
def test_mutated_mission_only_raises_source_error(at: int, cut: int, insert: str):
    load_text(VALID[:at] + insert + VALID[at + cut:])


SCALARS = st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True) | st.text(max_size=10)
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=8)
NAMES = st.sampled_from(["A", "Safe", "Done", "Failed", "B", "", "1x", "a b"])
KEYS = st.sampled_from(["plugin", "params", "on", "retry", "timeout_s", "guard", "approve", "terminal", "bogus"])


def state_spec() -> st.SearchStrategy[dict[str, Any]]:
    return st.fixed_dictionaries(
        {},
        optional={
            "plugin": st.sampled_from(["wait", "log", "nope", "tests.engine.toy:Count", "x:y"]) | SCALARS,
            "params": st.dictionaries(st.sampled_from(["seconds", "outcome", "message", "level", "by", "zz"]), SCALARS, max_size=3) | SCALARS,
            "on": st.dictionaries(st.sampled_from(["done", "failed", "timeout", "guard_failed", "x"]), NAMES | SCALARS, max_size=3),
            "retry": st.fixed_dictionaries({}, optional={"max": SCALARS, "on": st.lists(st.sampled_from(["failed", "done", "x"])), "backoff_s": SCALARS, "exhausted": NAMES}),
            "timeout_s": SCALARS,
            "guard": st.sampled_from(["ctx.count > 1", "ctx.count >", "ctx.a and", "1 +", "not ctx.x"]) | st.text(max_size=10),
            "approve": SCALARS,
            "terminal": st.sampled_from(["success", "failure", "maybe"]) | SCALARS,
            "bogus": VALUES,
        },
    )


MISSIONS = st.fixed_dictionaries(
    {},
    optional={
        "mission": st.fixed_dictionaries({"name": st.sampled_from(["m", "bad name", ""]) | SCALARS}) | SCALARS,
        "drivers": st.dictionaries(st.sampled_from(["backend", "seed", "x"]), st.sampled_from(["none", "sim", "nope"]) | SCALARS, max_size=2),
        "inputs": st.dictionaries(st.sampled_from(["ct", "targets", "mri"]), VALUES, max_size=2),
        "watchdogs": st.lists(st.dictionaries(st.sampled_from(["monitor", "params", "name"]), VALUES, max_size=3), max_size=2) | SCALARS,
        "initial": NAMES | SCALARS,
        "safe_state": NAMES | SCALARS,
        "states": st.dictionaries(NAMES, state_spec(), max_size=5) | VALUES,
        "extra": VALUES,
    },
)


@FUZZ
@given(MISSIONS)
def test_structured_missions_only_raise_source_error(data: dict[str, Any]):
    text = yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
    load_text(text)


OVERRIDE_KEYS = st.lists(st.sampled_from(["states", "A", "params", "seconds", "on", "done", "retry", "max", "0", "9", "", "mission", "name", "x"]), min_size=0, max_size=5).map(".".join)
OVERRIDE_VALUES = st.sampled_from(["1", "-1", ".nan", "[", "{a: 1}", "[1, 2]", "", "null", "'x", "&a [*a]", "Safe", "!!binary x"]) | st.text(max_size=10)


@FUZZ
@given(st.text(max_size=60))
def test_parse_override_raises_only_value_error(text: str):
    try:
        path, _ = parse_override(text)
    except ValueError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("--set ")
    else:
        assert path and all(p != "" for p in path)


@FUZZ
@given(st.lists(st.tuples(OVERRIDE_KEYS, st.sampled_from(["=", "", "=="]), OVERRIDE_VALUES).map("".join), min_size=1, max_size=4))
def test_overrides_on_a_valid_mission_only_raise_source_error(overrides: list[str]):
    doc = parse_document(VALID, "m.yaml")
    try:
        apply_overrides(doc, overrides, creatable=frozenset({"params", "on", "retry"}))
        check_document(doc)
    except SourceError as exc:
        assert_located(exc)


def test_the_fuzz_base_mission_is_valid():
    """The mutations start from a mission that passes, so they test the edges, not a broken base."""
    loaded = check_document(parse_document(VALID, "m.yaml"))
    assert set(loaded.states) == {"A", "Safe", "Done", "Failed"}
    assert isinstance(parse_document(VALID, "m.yaml"), Document)
