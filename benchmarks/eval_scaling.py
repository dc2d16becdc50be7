"""The same small evaluation on three executors in one run: local 1 worker, local 2 workers, Ray with 2 CPUs.

Run: .venv/bin/python benchmarks/eval_scaling.py [--trials 4] [--profile bench]
     [--experiments segmentation,registration] [--seed 0] [--out logs/bench-eval-scaling]

Prints each executor's wall time and the ratios against local 1 worker, then Ray's overhead
per trial, which must stay under 5 % of a trial's time. Every run starts from an empty cache,
and the figures of all three must be identical.

Ray's overhead per trial is read from Ray's own timeline of the run (``ray.timeline()``): per
task, the time in the task outside the trial itself (argument and result transfer, run_job's
parsing and mission check, as measured against the trial's own wall time) plus the gap between
one task's end and the next one's start on the same worker (scheduling). What a worker pays
once, not per trial, is reported apart: ``ray.init`` and each worker's first task's
deserialisation (importing liverfsm, torch and ITK, as a local pool's worker does once too). The
slot time outside trials, (wall x slots - sum of the trials' wall times) / trials, is printed for
every executor as well: it adds those one-off costs and the tail where one slot waits for the
last trial. The prediction for 64 CPUs is 64 slots of the measured trial time plus the overhead,
once at the trial's wall time here and once at its CPU time (what it takes with a CPU of its own).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from liverfsm.eval.compare import figures
from liverfsm.eval.runner import EvalConfig, run_evaluation

OVERHEAD_LIMIT = 0.05  # the bound: Ray's overhead per trial under 5 % of a trial's time
PREDICT_CPUS = 64


def run(name: str, config: EvalConfig, slots: int) -> dict[str, Any]:
    if config.out.exists():
        shutil.rmtree(config.out)
    t0 = time.perf_counter()
    results = run_evaluation(config)
    wall = time.perf_counter() - t0
    inside = [t.wall_s for t in results.trials]
    return {
        "name": name, "wall_s": wall, "slots": slots, "trials": len(inside), "trial_wall_s": sum(inside) / len(inside),
        "overhead_per_trial_s": (wall * slots - sum(inside)) / len(inside), "trial_walls_s": inside,
        "trial_cpu_s": sum(t.cpu_s or 0.0 for t in results.trials) / len(inside),
        "figures": figures(json.loads((config.out / "results.json").read_text())),
    }


def ray_overhead(events: list[dict[str, Any]], trial_walls_s: list[float]) -> tuple[float, list[float]]:
    """Ray's recurring cost per trial from its timeline, and each worker's one-off first load (s).

    Spans (microseconds) per worker: ``task::trial_task`` (the whole task) holds
    ``task:deserialize_arguments``, ``task:execute`` and ``task:store_outputs``.
    """
    tasks: dict[str, list[dict[str, Any]]] = {}
    loads: dict[str, list[dict[str, Any]]] = {}
    for e in events:
        if e.get("cat") == "task::trial_task":
            tasks.setdefault(e["tid"], []).append(e)
        elif e.get("cat") == "task:deserialize_arguments":
            loads.setdefault(e["tid"], []).append(e)
    first_load, in_task, gaps = [], 0.0, 0.0
    for tid, spans in tasks.items():
        spans.sort(key=lambda e: e["ts"])
        first = min(loads.get(tid, []), key=lambda e: e["ts"], default=None)
        first_load.append((first["dur"] if first else 0.0) / 1e6)
        in_task += sum(e["dur"] for e in spans) / 1e6 - first_load[-1]
        gaps += sum(b["ts"] - (a["ts"] + a["dur"]) for a, b in zip(spans, spans[1:])) / 1e6
    n = sum(len(v) for v in tasks.values())
    if n != len(trial_walls_s):
        raise SystemExit(f"the timeline has {n} trial tasks, the run {len(trial_walls_s)} trials")
    return (in_task - sum(trial_walls_s) + gaps) / n, first_load


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--profile", default="bench")
    parser.add_argument("--experiments", default="segmentation,registration")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("logs/bench-eval-scaling"))
    args = parser.parse_args()
    base = EvalConfig(experiments=args.experiments.split(","), trials=args.trials, seed=args.seed, profile=args.profile,
                      methods=["default"], plots=False, out=args.out)
    print(f"evaluation: {args.trials} trials, {args.experiments}, profile {args.profile}, seeds {args.seed}..{args.seed + args.trials - 1}; "
          f"{os.cpu_count()} CPUs here, load average {os.getloadavg()[0]:.1f}")
    runs = [
        run("local, 1 worker", base.model_copy(update={"workers": 1, "out": args.out / "local1"}), 1),
        run("local, 2 workers", base.model_copy(update={"workers": 2, "out": args.out / "local2"}), 2),
    ]
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=2, object_store_memory=256 * 1024**2, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    try:
        runs.append(run("ray, 2 CPUs", base.model_copy(update={"executor": "ray", "workers": 2, "out": args.out / "ray2"}), 2))
        time.sleep(2.0)  # the workers flush their task events to the GCS
        events = ray.timeline()
    finally:
        ray.shutdown()
    one = runs[0]["wall_s"]
    print(f"\n| executor | wall (s) | speed-up vs local 1 | mean trial (s) | slot time per trial outside trials (s) |\n|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['name']} | {r['wall_s']:.1f} | {one / r['wall_s']:.2f} | {r['trial_wall_s']:.1f} | {r['overhead_per_trial_s']:.2f} |")
    local2, ray2 = runs[1], runs[2]
    print(f"\nray / local 2 workers wall: {ray2['wall_s'] / local2['wall_s']:.3f}; ray.init (once, not per trial): {init_s:.1f} s")
    overhead, first_load = ray_overhead(events, ray2["trial_walls_s"])
    fraction = overhead / ray2["trial_wall_s"]
    verdict = "meets" if fraction < OVERHEAD_LIMIT else "FAILS"
    print(f"each Ray worker's first task loads liverfsm (once per worker): {', '.join(f'{t:.1f}' for t in first_load)} s")
    print(f"Ray's overhead per trial (timeline: in the task outside the trial, and the gap between tasks): {overhead:.3f} s "
          f"= {100 * fraction:.2f} % of a trial ({verdict} the {100 * OVERHEAD_LIMIT:.0f} % bound)")
    per_trial = ray2["trial_wall_s"] + max(overhead, 0.0)
    uncontended = ray2["trial_cpu_s"] + max(overhead, 0.0)
    print(f"prediction, {PREDICT_CPUS} CPUs, 1 CPU per trial: {PREDICT_CPUS * 3600 / per_trial:.0f} trials/hour at this run's trial wall time "
          f"({ray2['trial_wall_s']:.1f} s), {PREDICT_CPUS * 3600 / uncontended:.0f} trials/hour at its CPU time ({ray2['trial_cpu_s']:.1f} s: a CPU of its own)")
    same = all(r["figures"] == runs[0]["figures"] for r in runs[1:])
    print(f"identical figures on all three executors: {same}")
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
