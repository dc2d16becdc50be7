"""How well SliceMatch's sweep recovers a known error along x, from sweeps saved by slice_match_dump.

Run ``python benchmarks/slice_match_recovery.py DIR [DIR ...]`` on the folders that
``benchmarks/slice_match_dump.py`` wrote. Each saved sweep is scored as it was taken (its error
is the registration's own) and again as if the registration had been off by a further d mm
along x (the CT planes read d mm further along, which the saved planes hold for |d| <= 3),
with the masks the U-Net made and with the twin's true masks (a perfect segmenter). Printed:
the share of sweeps whose resulting estimate lies within 1.0 and 1.5 mm of the truth, for
keeping g_hat (no slice matching), the sweep's best offset taken always, the gate without the peak test (min_peak_drop 0) and the
shipped gate. A slice matcher worth its sweep lifts the d != 0 columns towards the d = 0 one
without lowering d = 0. ``--every 2`` reads sweeps saved at 1 mm steps as if shot every 2 mm
(the same frames, half of them; the CT planes stay 1 mm apart), to compare the two on the same sweeps.
"""

from __future__ import annotations

import argparse
import glob
import os
from typing import Callable

import numpy as np

from liverfsm.states.slice_match import SliceMatchParams, accept_offset, match_sweep
from liverfsm.vision.sweep_match import SweepMatch

SEARCH_K = 7  # offsets searched in the shifted sweeps: the saved planes reach 10 beyond the sweep, 3 are used for d
ERRORS_MM = (-3, -2, 0, 2, 3)


def _sweeps(folders: list[str], masks: str, every: int) -> list[tuple[int, float, SweepMatch]]:
    rows = []
    params = SliceMatchParams()
    for folder in folders:
        for path in sorted(glob.glob(os.path.join(folder, "*.npz"))):
            with np.load(path) as saved:
                n = sum(1 for k in saved.files if k.endswith("_xs"))
                for i in range(n):
                    xs, planes, true = saved[f"s{i}_xs"], saved[f"s{i}_planes"], float(saved[f"s{i}_true_offset"])
                    if not np.isfinite(true):
                        continue
                    frames = saved[f"s{i}_{masks}"]
                    span = params.frame_stride(float(xs[1] - xs[0])) * (len(xs) - 1) + 1  # planes the sweep spans
                    K = (len(planes) - span) // 2
                    frames, step = frames[::every], float(xs[every] - xs[0])  # as if shot every `every` waypoints
                    span = params.frame_stride(step) * (len(frames) - 1) + 1
                    rows_mm, cols_mm = (float(v) for v in saved[f"s{i}_spacing_mm"])
                    for d in ERRORS_MM:
                        sub = planes[K + d - SEARCH_K : K + d + SEARCH_K + span]
                        rows.append((d, true - d, match_sweep(params, frames, sub, step, (rows_mm, cols_mm))))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--every", type=int, default=1, help="use every N-th waypoint of the saved sweeps (2: a 1 mm sweep as a 2 mm one)")
    args = ap.parse_args()
    p = SliceMatchParams()
    rules: dict[str, Callable[[SweepMatch], float]] = {
        "keep g_hat": lambda m: 0.0,
        "best offset, no gate": lambda m: m.best_offset_mm,
        "gain gate only": lambda m: m.best_offset_mm if accept_offset(m, p.min_gain, p.min_gain_per_mm) else 0.0,
        "shipped gate": lambda m: m.best_offset_mm if accept_offset(m, p.min_gain, p.min_gain_per_mm, p.min_peak_drop, p.peak_side_mm) else 0.0,
    }
    for masks in ("us", "truth"):
        rows = _sweeps(args.folders, masks, args.every)
        n = sum(1 for d, _, _ in rows if d == 0)
        print(f"\n{'U-Net masks' if masks == 'us' else 'true masks'}: {n} sweeps; within 1.0 / 1.5 mm of the truth, per added error d")
        print("| rule | " + " | ".join(f"d = {d:+d} mm" for d in ERRORS_MM) + " |")
        print("|---|" + "---|" * len(ERRORS_MM))
        for name, rule in rules.items():
            cells = []
            for d in ERRORS_MM:
                err = np.array([abs(rule(m) - t) for dd, t, m in rows if dd == d])
                cells.append(f"{np.mean(err <= 1.0):.2f} / {np.mean(err <= 1.5):.2f}")
            print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
