"""Reading a run's files back: events.jsonl, the checkpointed context, and run.rrd's columns."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

ROOT = Path(__file__).resolve().parents[2]
MISSION = ROOT / "missions" / "liver_followup.yaml"
RERUN = Path(sys.executable).with_name("rerun")


def run_mission(out: Path, *extra: str, sigint_at_state: str | None = None, timeout_s: float = 240) -> subprocess.CompletedProcess:
    """The liver mission in a subprocess; with ``sigint_at_state``, SIGINT once that state is entered."""
    cmd = [sys.executable, "-m", "liverfsm", "run", str(MISSION), "--autonomy", "full", "--out", str(out), *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    if sigint_at_state is not None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            if any(e["kind"] == "state_entered" and e["state"] == sigint_at_state for e in events(out)):
                proc.send_signal(signal.SIGINT)
                break
            time.sleep(0.05)
    stdout, _ = proc.communicate(timeout=timeout_s)
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, "")


def events(run_dir: Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def context_value(run_dir: Path, key: str) -> Any:
    doc = json.loads((Path(run_dir) / "checkpoint" / "context.json").read_text())
    def decode(value: Any) -> Any:
        if isinstance(value, list):
            return [decode(v) for v in value]
        return value["data"] if isinstance(value, dict) and "__model__" in value else value

    return decode(doc[key])


def verify(rrd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)


class Rrd:
    """A recording's chunks by entity path, with column access on a time line."""

    def __init__(self, path: Path) -> None:
        self.chunks: dict[str, list[Any]] = defaultdict(list)
        for chunk in RrdReader(str(path)).stream().to_chunks():
            self.chunks[chunk.entity_path.lstrip("/")].append(chunk)

    def entities(self) -> set[str]:
        return set(self.chunks)

    def rows(self, entity: str, component: str) -> list[tuple[dict[str, int], Any]]:
        """(time lines, value) per temporal row that has ``component`` (e.g. ``Scalars:scalars``)."""
        out = []
        for chunk in self.chunks.get(entity, []):
            if chunk.is_static:
                continue
            batch: pa.RecordBatch = chunk.to_record_batch()
            if component not in batch.schema.names:
                continue
            values = batch.column(component).to_pylist()
            times = {name: batch.column(name).cast(pa.int64()).to_pylist() for name in ("mission_time", "step", "frame") if name in batch.schema.names}
            for i, v in enumerate(values):
                if v is not None:
                    out.append(({k: t[i] for k, t in times.items()}, v))
        return sorted(out, key=lambda r: (r[0].get("mission_time", 0), r[0].get("frame", 0)))

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """(mission time in s, value) of a Scalars entity."""
        rows = self.rows(entity, "Scalars:scalars")
        return np.array([r[0]["mission_time"] / 1e9 for r in rows]), np.array([r[1][0] for r in rows])

    def texts(self, entity: str = "mission/log") -> list[tuple[str, str]]:
        """(level, text) of a TextLog entity, in order."""
        texts = self.rows(entity, "TextLog:text")
        levels = self.rows(entity, "TextLog:level")
        return [(lv[1][0] if isinstance(lv[1], list) else lv[1], tx[1][0] if isinstance(tx[1], list) else tx[1]) for tx, lv in zip(texts, levels)]
