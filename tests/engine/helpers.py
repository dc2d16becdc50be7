"""Helpers for the engine tests: write a toy mission, run it, read what it wrote."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

from liverfsm.backend import RunOptions
from liverfsm.engine import Engine, RunResult
from liverfsm.mission import load_mission

REPO = Path(__file__).resolve().parents[2]
TOY = "tests.engine.toy"

# the toy safe state and the two terminals most test missions end with
SAFE = f"""\
  Safe:
    plugin: "{TOY}:Retract"
    on: {{done: Failed}}
  Done: {{terminal: success}}
  Failed: {{terminal: failure}}
"""

HEADER = f"""\
mission: {{name: toy, version: 1}}
drivers: {{backend: "{TOY}:ToyBackend", clock: virtual}}
"""


def write_mission(tmp_path: Path, body: str, header: str = HEADER, name: str = "m.yaml") -> Path:
    path = tmp_path / name
    path.write_text(header + textwrap.dedent(body))
    return path


def run_in_process(path: Path, out: Path, overrides: list[str] | None = None, **engine_args: Any) -> tuple[RunResult, dict, list[dict]]:
    mission = load_mission(path, overrides or [])
    result = Engine(mission, out, options=RunOptions(run_dir=out), **engine_args).run()
    return result, read_summary(out), read_events(out)


def read_summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def read_events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]


def cli(*args: str, timeout: float = 60, **kwargs: Any) -> subprocess.CompletedProcess:
    """Run ``python -m liverfsm`` from the repo root (so ``tests.engine.toy`` imports)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(
        [sys.executable, "-m", "liverfsm", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env, **kwargs
    )


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    rerun = Path(sys.executable).with_name("rerun")
    return subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
