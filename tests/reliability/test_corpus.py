"""The bad-input corpus: every malformed mission, override and fault answered by exit 2 and a
located one-line message, never a traceback (the input-file entries are in test_inputs.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.engine.helpers import REPO
from tests.reliability.helpers import CORPUS, Entry, assert_bad_input, corpus_entries, run_main

ENTRIES = corpus_entries()


def test_corpus_is_big_enough():
    bad = [e for e in ENTRIES if e.expect != "OK"]
    assert len(bad) >= 30
    assert all(e.expect.strip() for e in bad)


@pytest.mark.parametrize("entry", ENTRIES, ids=[e.path.stem for e in ENTRIES])
def test_corpus_entry(entry: Entry, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    code, out, err = run_main(entry.argv(tmp_path / "run"), capsys)
    if entry.expect == "OK":
        assert code == 0, err
        assert "ok (5 states" in out
        return
    lines = assert_bad_input(code, err, entry.expect)
    # a file's problems name the corpus file; override and fault problems name the flag
    if not entry.args or entry.command == "validate" and not any(a.startswith("--set") for a in entry.args):
        assert all(line.startswith(str(entry.path)) for line in lines), lines
    if entry.command == "run" and "backend:" not in entry.expect:
        assert not (tmp_path / "run").exists(), "refused input must not leave a run directory"


SUBPROCESS_SAMPLE = ["syntax_unclosed_flow", "duplicate_state", "cap_force_limit", "set_over_cap", "fault_unknown_kind", "self_alias"]


@pytest.mark.slow
def test_corpus_sample_in_a_real_process(tmp_path: Path):
    """A sample through ``python -m liverfsm``: the process's own exit status and stderr."""
    by_name = {e.path.stem: e for e in ENTRIES}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = {}
    for name in SUBPROCESS_SAMPLE:
        argv = by_name[name].argv(tmp_path / name)
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "liverfsm", *argv], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        assert_bad_input(proc.returncode, err, by_name[name].expect)


def test_corpus_files_are_where_the_test_looks():
    assert CORPUS.is_dir() and len(list(CORPUS.glob("*.yaml"))) == len(ENTRIES)
