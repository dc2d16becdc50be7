"""The paper's registration on one ITK thread (bit-identical run to run) against ITK's default (every core).

On an evaluation's own acquisition (the prefix checkpoint of a finished ``liverfsm eval``), the
paper's registration (Mattes MI, liverfsm/vision/register_intensity.py) runs ``--repeats`` times
with each setting, alternating, in this one process: ``itk_threads=1`` (the default: the same
transform bit for bit every run) and ``itk_threads=None`` (ITK's global default, one thread per
core here). Prints each setting's median wall and CPU time, their ratio, and how many distinct
transforms each gave. The machine may be loaded: only the ratio, taken in this process, compares.

    OMP_NUM_THREADS=1 nice -n 15 .venv/bin/python benchmarks/paper_registration_threads.py --eval logs/eval-small --seed 7100
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from liverfsm.eval.robustness import load_acquisition
from liverfsm.states.register import SUPINE_FEET_PLUS_X
from liverfsm.vision.register import paper_settings, register


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--eval", type=Path, required=True, help="a finished evaluation's --out folder")
    p.add_argument("--seed", type=int, required=True, help="the trial's seed (OUT/trials/seed_NNNN)")
    p.add_argument("--profile", default="bench")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    acq = load_acquisition(args.eval / "trials" / f"seed_{args.seed:04d}", args.seed, args.profile)
    prior = np.asarray(SUPINE_FEET_PLUS_X)
    settings = {"1 thread": paper_settings(), "ITK default": paper_settings().model_copy(update={"itk_threads": None})}
    walls: dict[str, list[float]] = {k: [] for k in settings}
    cpus: dict[str, list[float]] = {k: [] for k in settings}
    results: dict[str, set[bytes]] = {k: set() for k in settings}
    print(f"{os.cpu_count()} CPUs, ITK default {sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()} threads, load average {os.getloadavg()[0]:.1f}")
    for i in range(args.repeats):
        for name, s in settings.items():
            t0, c0 = time.perf_counter(), time.process_time()
            T = register(acq.h_us, acq.hv_ct, s, R_base_from_ct_prior=prior).T()
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(time.process_time() - c0)
            results[name].add(T.tobytes())
            print(f"  repeat {i + 1} {name:<12} wall {walls[name][-1]:6.2f} s  cpu {cpus[name][-1]:6.2f} s", flush=True)
    print("\n| ITK threads | median wall (s) | median CPU (s) | distinct transforms |\n|---|---|---|---|")
    for name in settings:
        print(f"| {name} | {np.median(walls[name]):.2f} | {np.median(cpus[name]):.2f} | {len(results[name])} of {args.repeats} |")
    ratio = np.median(walls["1 thread"]) / np.median(walls["ITK default"])
    print(f"\nwall, 1 thread / ITK default: {ratio:.2f}")


if __name__ == "__main__":
    main()
