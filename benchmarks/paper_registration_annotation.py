"""The paper's registration on an evaluation's checkpointed H_US, with the CT annotation whole or
cropped along inferior-superior around the confluence (docs/evaluation-notes.md).

    .venv/bin/python benchmarks/paper_registration_annotation.py --out logs/eval-bench --seeds 0 1 2 --crop-mm 0 40

Prints per seed and crop the Dice before/after and the TRE at the trial's grid targets, then the
medians over seeds. Needs a finished ``liverfsm eval`` in --out (its prefix checkpoints).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from liverfsm.cancel import CancelScope
from liverfsm.context import load_values
from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig
from liverfsm.geometry import apply
from liverfsm.states.register import SUPINE_FEET_PLUS_X
from liverfsm.vision.register import paper_settings, register
from liverfsm.vision.volume import hv_volume_from_labels


def cropped(hv: sitk.Image, centre_s_mm: float, crop_mm: float) -> sitk.Image:
    """The annotation with voxels farther than crop_mm along S (CT z) from centre_s_mm removed."""
    arr = sitk.GetArrayFromImage(hv)
    z = hv.GetOrigin()[2] + np.arange(arr.shape[0]) * hv.GetSpacing()[2]
    arr[np.abs(z - centre_s_mm) > crop_mm] = 0
    out = sitk.GetImageFromArray(arr)
    out.CopyInformation(hv)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("logs/eval-bench"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--crop-mm", type=float, nargs="+", default=[0.0, 40.0], help="0 = the whole annotation")
    ap.add_argument("--profile", default="bench")
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        trial = args.out / "trials" / f"seed_{seed:04d}"
        h_us = load_values(trial / "prefix" / "checkpoint")["h_us"]
        world = make_sim_rig(SimSettings(seed=seed, profile=args.profile), CancelScope(), None).world
        hv = hv_volume_from_labels(world.phantom.hv_label_image())
        conf_ct = apply(world.phantom.T_ct_from_phantom, np.asarray(world.phantom.confluence_mm))
        grid = np.loadtxt(trial / "targets.csv", delimiter=",")
        for crop in args.crop_mm:
            ct = hv if crop <= 0 else cropped(hv, float(conf_ct[2]), crop)
            r = register(h_us, ct, paper_settings(), R_base_from_ct_prior=np.asarray(SUPINE_FEET_PLUS_X))
            est, truth = apply(r.T(), grid), world.ct_to_base(grid)
            row = {
                "seed": seed, "crop_mm": crop, "dice_before": r.before.dice, "dice_after": r.after.dice,
                "tre_median_mm": float(np.median(np.linalg.norm(est - truth, axis=1))),
                "x_error_median_mm": float(np.median(np.abs(est[:, 0] - truth[:, 0]))),
            }
            rows.append(row)
            print(json.dumps(row))
    for crop in args.crop_mm:
        sel = [r for r in rows if r["crop_mm"] == crop]
        print(f"crop {crop:g} mm: median TRE {np.median([r['tre_median_mm'] for r in sel]):.1f} mm, "
              f"Dice {np.median([r['dice_before'] for r in sel]):.2f} -> {np.median([r['dice_after'] for r in sel]):.2f}")


if __name__ == "__main__":
    main()
