"""Soak: 50 consecutive sim missions in one fresh process (25 without a recording, then 25 with).

Bounds, after 5 warm-up runs that fill import and allocator caches:

- without a recording: the process's anonymous memory (``RssAnon``: what it allocated; the
  mapped library files are not a leak) grows by at most ``RSS_BOUND_MB`` over the remaining
  runs, and rises by more than ``RISE_MB`` in at most ``MAX_RISES`` of them; native threads end
  where they began. A leak adds memory at (nearly) every run; glibc instead grows its arenas in
  one-off steps of 10-20 MiB at a run of its choosing (measured on this code: one step of
  13-16 MiB at run 3, 7 or 12 of the same 25 runs). A least-squares slope over 20 runs reads
  one such step as ~1 MiB/run, so the slope is printed, not bounded;
- always: open file descriptors and Python threads end where they began (every run's
  events.jsonl and run.rrd closed, no worker left behind);
- with a recording: a KNOWN leak in rerun 0.41 (rerun-io/rerun#2116: a Python-made
  RecordingStream is only disconnected, never dropped, so its batcher and sink threads live
  on): each recorded run leaves native threads and their malloc arenas behind. Bounded here
  at ``REC_THREADS_PER_RUN`` threads and ``REC_SLOPE_BOUND_MB`` MiB per run so it cannot get
  worse unnoticed; a process that runs many recorded missions (an evaluation) should record
  each in its own process until rerun drops them.

The figures are printed (``-s``) and written to ``logs/reliability/soak.md``.
"""

from __future__ import annotations

import ctypes
import gc
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import psutil
import pytest

from liverfsm.backend import RunOptions
from liverfsm.engine import Engine
from liverfsm.mission import load_mission
from tests.engine.helpers import REPO, read_summary

MISSION = Path(__file__).with_name("soak_mission.yaml")
RUNS = 50
WARMUP = 5
RSS_BOUND_MB = 60.0
RISE_MB = 1.0
MAX_RISES = 3
REC_THREADS_PER_RUN = 8
REC_SLOPE_BOUND_MB = 25.0


def _anon_rss_mib() -> float:
    """The process's anonymous resident memory (``RssAnon`` in /proc/self/status), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no RssAnon in /proc/self/status")


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def soak(folder: Path) -> dict[str, list]:
    """The 50 runs, measured; run in a fresh process (see the test) so earlier tests' memory
    and threads in the pytest process do not count against the bounds."""
    proc = psutil.Process()
    rss, fds, threads, native, outcomes = [], [], [], [], []
    for i in range(RUNS):
        record = i >= RUNS // 2
        out = folder / f"run{i:02d}"
        mission = load_mission(MISSION)
        result = Engine(mission, out, options=RunOptions(run_dir=out), record=record).run()
        outcomes.append(result.outcome)
        assert read_summary(out)["outcome"] == result.outcome
        assert (out / "run.rrd").exists() == record
        # a leak is memory still held; glibc keeps freed arenas of the rig's large temporary arrays
        # (the twin's CT-day warp) as RSS until trimmed: trim first, so fragmentation does not read as a leak
        gc.collect()
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        rss.append(_anon_rss_mib())
        fds.append(_fds())
        threads.append(threading.active_count())
        native.append(proc.num_threads())
    return {"rss": rss, "fds": fds, "threads": threads, "native": native, "outcomes": outcomes}


@pytest.mark.slow
def test_fifty_missions_in_one_process_do_not_leak(tmp_path: Path):
    code = f"import json, sys; from pathlib import Path; from tests.reliability.test_soak import soak; print(json.dumps(soak(Path({str(tmp_path)!r}))))"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    m = json.loads(done.stdout.strip().splitlines()[-1])
    rss, fds, threads, native, outcomes = m["rss"], m["fds"], m["threads"], m["native"], m["outcomes"]
    assert outcomes == ["success"] * RUNS
    # compare like with like: the recording runs against the first recording runs
    half = RUNS // 2
    growth_plain = max(rss[WARMUP:half]) - rss[WARMUP]
    slope_plain = float(np.polyfit(np.arange(WARMUP, half), rss[WARMUP:half], 1)[0])
    rises = int((np.diff(rss[WARMUP:half]) > RISE_MB).sum())
    slope_rec = float(np.polyfit(np.arange(half, RUNS), rss[half:], 1)[0])
    threads_per_rec = (native[-1] - native[half - 1]) / (RUNS - half)
    report = (
        "| runs | anonymous RSS first / after warm-up / end of plain / last (MiB) | plain: growth after warm-up, runs that rose > 1 MiB, slope | "
        "recording: slope, native threads per run | fds first / last / max | Python threads first / last | native threads first / end of plain / last |\n"
        "|---|---|---|---|---|---|---|\n"
        f"| {RUNS} ({half} plain, {RUNS - half} recording) | {rss[0]:.0f} / {rss[WARMUP]:.0f} / {rss[half - 1]:.0f} / {rss[-1]:.0f} "
        f"| {growth_plain:.1f} MiB, {rises}, {slope_plain:.2f} MiB/run | {slope_rec:.2f} MiB/run, {threads_per_rec:.1f} "
        f"| {fds[0]} / {fds[-1]} / {max(fds)} | {threads[0]} / {threads[-1]} | {native[0]} / {native[half - 1]} / {native[-1]} |\n"
    )
    logs = REPO / "logs" / "reliability"
    logs.mkdir(parents=True, exist_ok=True)
    (logs / "soak.md").write_text(report)
    print("\n" + report)
    assert growth_plain <= RSS_BOUND_MB and rises <= MAX_RISES, rss
    assert native[half - 1] <= native[0], native
    assert fds[-1] <= fds[0] + 1 and max(fds) <= fds[0] + 8, fds
    assert threads[-1] <= threads[0], threads
    assert threads_per_rec <= REC_THREADS_PER_RUN and slope_rec <= REC_SLOPE_BOUND_MB, (native, rss)
