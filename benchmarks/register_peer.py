"""`best` against a peer elastix registration on an evaluation's own acquisitions, side by side.

Each trial's H_US (the prefix checkpoint of a finished ``liverfsm eval``) is registered by:

- ``best``: the project's method as it ships (global FFT search, Gauss-Newton chamfer refinement);
- ``best_powell``: the same with the previous refinement (Powell, CT distance map over the whole
  CT): the "before" of the speed-up, on the same acquisitions;
- ``elastix``: rigid elastix on capped distance maps sampled near the US vessels, 3 resolutions
  (liverfsm/vision/register_elastix.py), started from the twin's truth moved by ``--start-mm`` in
  a direction drawn per trial (the evaluation's starts are within ~5 mm; ``best`` takes only the
  start's orientation, which is the truth's);

and the error is the registration's own (the probe's calibration left out) at the trial's grid
targets, as the evaluation reports it, and the TRE against where the targets truly lie. Times are CPU
seconds of this process on one core (``taskset -c 0`` and one ITK thread; the machine may be
loaded, so wall times are printed too and only ratios taken in this one process compare).

    taskset -c 0 .venv/bin/python benchmarks/register_peer.py --eval logs/eval-bench --seeds 0 1 2 3 4 5 6 7 8 9

Needs ``pip install -e ".[peer]"`` (itk-elastix) for the elastix rows.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from liverfsm.eval.robustness import Acquisition, elastix_available, error_mm, load_acquisition, perturbed_start
from liverfsm.geometry import apply
from liverfsm.vision.register import best_settings, register


def _register_best(acq: Acquisition, T_start: np.ndarray, **update: object) -> np.ndarray:
    s = best_settings().model_copy(update=update)
    return register(acq.h_us, acq.hv_ct, s, R_base_from_ct_prior=T_start[:3, :3].T).T()


def _register_elastix(acq: Acquisition, T_start: np.ndarray) -> np.ndarray:
    from liverfsm.vision.register_elastix import elastix_register

    return elastix_register(acq.h_us, acq.hv_ct, T_start).T_base_from_ct()


METHODS = {
    "best": lambda acq, T: _register_best(acq, T),
    "best_powell": lambda acq, T: _register_best(acq, T, optimizer="powell", focus_margin_mm=None),
    "elastix": _register_elastix,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--eval", type=Path, default=Path("logs/eval-bench"), help="a finished liverfsm eval's --out (its trials' prefix checkpoints)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--profile", default="bench")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma list of {', '.join(METHODS)}")
    ap.add_argument("--start-mm", type=float, default=5.0, help="elastix's start: the truth moved this far")
    args = ap.parse_args()
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)
    methods = args.methods.split(",")
    if "elastix" in methods:
        if not elastix_available():
            raise SystemExit('elastix: itk-elastix is not installed (pip install -e ".[peer]")')
        import itk

        _ = itk.ElastixRegistrationMethod  # itk loads lazily: load it before any timing
    rows: dict[str, list[tuple[float, float, float, float]]] = {m: [] for m in methods}
    for seed in args.seeds:
        folder = args.eval / "trials" / f"seed_{seed:04d}"
        if not (folder / "prefix" / "checkpoint" / "context.json").exists():
            print(f"seed {seed}: no prefix checkpoint in {folder}, skipped")
            continue
        acq = load_acquisition(folder, seed, args.profile)
        direction = float(np.random.default_rng(seed).uniform(0.0, 360.0))
        T_start = perturbed_start(acq, args.start_mm, direction, 0.0)
        line = [f"seed {seed}:"]
        for m in methods:
            c0, t0 = time.process_time(), time.perf_counter()
            T = METHODS[m](acq, T_start)
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
            tre = float(np.median(np.linalg.norm(apply(T, acq.targets_ct_mm) - acq.true_mm, axis=1)))
            rows[m].append((error_mm(acq, T), tre, cpu, wall))
            line.append(f"{m} {rows[m][-1][0]:.2f} mm ({cpu:.2f} s cpu, {wall:.1f} s wall)")
        print("  ".join(line), flush=True)
    if not any(rows.values()):
        raise SystemExit(f"no trial of {args.eval} has a prefix checkpoint")
    print()
    print("| method | trials | registration error, probe's frame: median of trial medians (mm) | worst trial (mm) | "
          "TRE incl. calibration error, median (mm) | CPU per registration, median (s) | wall, median (s) | CPU / best's |")
    print("|---|---|---|---|---|---|---|---|")
    ref = float(np.median([r[2] for r in rows[methods[0]]]))
    for m in methods:
        a = np.asarray(rows[m])
        print(f"| {m} | {len(a)} | {np.median(a[:, 0]):.2f} | {a[:, 0].max():.2f} | {np.median(a[:, 1]):.2f} | "
              f"{np.median(a[:, 2]):.2f} | {np.median(a[:, 3]):.2f} | {np.median(a[:, 2]) / ref:.2f} |")


if __name__ == "__main__":
    main()
