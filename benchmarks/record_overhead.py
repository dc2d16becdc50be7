"""What recording costs: the liver mission with and without run.rrd, same seed, in one process.

Run: .venv/bin/python benchmarks/record_overhead.py [--repeats 3] [--mission missions/liver_followup.yaml]
     [--profile ideal] [--set KEY=VALUE]...  (e.g. a run that gets through slice matching and imaging)
Prints each run's wall time, the medians, their ratio (target <= 1.20) and the .rrd size
(target < 100 MB). Runs alternate (off, on, off, on, ...) so drift on a shared machine hits
both alike; the backend's phantom build is part of both.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

from liverfsm.backend import RunOptions
from liverfsm.engine import Engine
from liverfsm.mission import load_mission
from liverfsm.operator import AutoApprove

ROOT = Path(__file__).resolve().parents[1]


def run_once(mission_path: Path, out: Path, record: bool, seed: int, profile: str | None = None, overrides: list[str] | None = None) -> tuple[float, float, str, int]:
    """Wall and CPU seconds (all threads of this process, rerun's writer included), outcome and .rrd bytes of one run."""
    mission = load_mission(mission_path, list(overrides or []))
    options = RunOptions(backend={"seed": seed, "profile": profile}, run_dir=out)
    t0, c0 = time.perf_counter(), time.process_time()
    result = Engine(mission, out, options=options, operator=AutoApprove(), record=record).run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rrd = out / "run.rrd"
    return wall, cpu, f"{result.outcome}@{result.final_state}", rrd.stat().st_size if rrd.exists() else 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", type=Path, default=ROOT / "missions" / "liver_followup.yaml")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", choices=["ideal", "bench", "hard"], help="sim profile (default: the mission's)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="mission override, as liverfsm run")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    walls: dict[bool, list[float]] = {False: [], True: []}
    cpus: dict[bool, list[float]] = {False: [], True: []}
    sizes: list[int] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for record in (False, True):
                out = Path(tmp) / f"{i}-{'rec' if record else 'norec'}"
                wall, cpu, outcome, size = run_once(args.mission, out, record, args.seed, args.profile, args.set)
                walls[record].append(wall)
                cpus[record].append(cpu)
                if record:
                    sizes.append(size)
                print(f"run {i} {'record   ' if record else 'no-record'}: {wall:6.2f} s wall, {cpu:6.2f} s CPU  {outcome}" + (f"  run.rrd {size / 1e6:.1f} MB" if record else ""), flush=True)
    off, on = statistics.median(walls[False]), statistics.median(walls[True])
    print(f"median wall: no-record {off:.2f} s, record {on:.2f} s; ratio {on / off:.3f} (target <= 1.20)")
    c_off, c_on = statistics.median(cpus[False]), statistics.median(cpus[True])
    print(f"median CPU:  no-record {c_off:.2f} s, record {c_on:.2f} s; ratio {c_on / c_off:.3f} (steadier than wall on a shared machine)")
    print(f"run.rrd: median {statistics.median(sizes) / 1e6:.1f} MB, largest {max(sizes) / 1e6:.1f} MB (target < 100 MB)")


if __name__ == "__main__":
    main()
