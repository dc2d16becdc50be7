"""Cross-simulator segmentation benchmark (issue 16, point 1): the shipped U-Nets and the
classical baseline on held-out phantoms rendered by pymust (:mod:`liverfsm.eval.xsim`).

  .venv/bin/python benchmarks/segment_xsim.py --render 24    # render missing frames into the cache
  .venv/bin/python benchmarks/segment_xsim.py                # score what the cache holds

The frame set is fixed: held-out phantoms 100-103 (unseen by training: seeds 0-7), round
robin over (phantom, force, yaw, offset) so the first k frames cover every phantom; rendering
is deterministic per frame. Rendered frames go to ``data/xsim`` (ignored by git, never
committed; never training data). Scores are pooled over the labels visible inside the fan;
the gain (+-10 dB) x dynamic range (40-70 dB) sweep re-displays the cached envelopes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from liverfsm.eval.xsim import XsimParams, display, liver_reference, ray_visible, render_xsim

CACHE = Path("data/xsim")
SEEDS = (100, 101, 102, 103)
_O0, _O1 = (0.0, 0.0), (4.0, -3.0)  # grid offsets from above the confluence, mm
# (force N, yaw rad, offset): 12 settings x 4 phantoms; the first 24 frames hold both forces and all three yaws
SETTINGS = (
    (15.0, 0.0, _O0), (15.0, 0.0, _O1), (15.0, 0.06, _O0), (15.0, 0.06, _O1),
    (25.0, 0.0, _O0), (25.0, -0.06, _O1),
    (25.0, 0.06, _O0), (25.0, -0.06, _O0), (15.0, -0.06, _O0), (15.0, -0.06, _O1), (25.0, 0.0, _O1), (25.0, 0.06, _O1),
)
GAINS_DB = (-10.0, -5.0, 0.0, 5.0, 10.0)
DYNAMIC_RANGES_DB = (40.0, 50.0, 60.0, 70.0)


def frame_plan() -> list[tuple[int, float, float, tuple[float, float]]]:
    """The fixed frame list: phantom varies fastest, so any prefix covers every phantom."""
    return [(seed, f, y, o) for (f, y, o) in SETTINGS for seed in SEEDS]


def twin_plane(seed: int, force: float, yaw: float, offset_mm: tuple[float, float], phantoms: dict[int, object]) -> dict[str, np.ndarray]:
    """The twin's side of a frame: tissue codes of the plane, the HV and branching-point labels
    (not yet cut by any shadow), and the twin's own B-mode frame for comparison."""
    from liverfsm.drivers.sim.collect import pressed_probe_pose
    from liverfsm.drivers.sim.phantom import make_phantom
    from liverfsm.drivers.sim.ultrasound import UltrasoundSim
    from liverfsm.drivers.sim.profiles import ultrasound_params_for
    from liverfsm.vision.dataset import BRANCH_LABELS, HV_LABELS, branch_mask

    if seed not in phantoms:
        phantoms[seed] = make_phantom(seed)
    ph = phantoms[seed]
    # the cached frames' planes: the linear thin plane, whatever probe ``bench`` images with
    sim = UltrasoundSim(ph, ultrasound_params_for("bench_linear"), seed=seed)  # type: ignore[arg-type]
    c = np.asarray(ph.confluence_mm, float)  # type: ignore[attr-defined]
    T = pressed_probe_pose(ph, c[0] + offset_mm[0], c[1] + offset_mm[1], yaw, force, sim.params.deformation)  # type: ignore[arg-type]
    stages = sim.render_stages(T, force)
    return {
        "labels": stages.labels,
        "hv": np.isin(stages.labels, HV_LABELS),
        "branch_hv": branch_mask(stages.labels, sim.pixel_points_phantom_mm(T, force), c, BRANCH_LABELS, 25.0),
        "twin_image": stages.image,
        "spacing_mm": np.asarray(sim.spacing_mm),
    }


def render(n_frames: int, params: XsimParams) -> None:
    CACHE.mkdir(parents=True, exist_ok=True)
    phantoms: dict[int, object] = {}
    for k, (seed, force, yaw, (dx, dy)) in enumerate(frame_plan()[:n_frames]):
        path = CACHE / f"frame{k:03d}_seed{seed}.npz"
        if path.is_file():
            continue
        plane = twin_plane(seed, force, yaw, (dx, dy), phantoms)
        t0 = time.perf_counter()
        fr = render_xsim(plane["labels"], tuple(plane["spacing_mm"]), np.random.default_rng([seed, k]), params)  # type: ignore[arg-type]
        np.savez_compressed(path, envelope=fr.envelope, fan=fr.fan, seed=seed, force_n=force, yaw_rad=yaw, offset_mm=(dx, dy),
                            n_scatterers=fr.n_scatterers, params=params.model_dump_json(), **plane)
        sys.stderr.write(f"frame {k} (phantom {seed}, {force:g} N, yaw {yaw:+.2f}): {fr.n_scatterers} scatterers, {time.perf_counter() - t0:.0f} s\n")


def load_frame(path: Path, phantoms: dict[int, object]) -> dict[str, np.ndarray]:
    """A cached frame with its truth: labels inside the fan that no bone or air hides along the rays."""
    fr = dict(np.load(path))
    if "hv" not in fr:  # cached before the truth was stored: recompute the twin's side (no pymust)
        fr.update(twin_plane(int(fr["seed"]), float(fr["force_n"]), float(fr["yaw_rad"]), tuple(fr["offset_mm"]), phantoms))  # type: ignore[arg-type]
    seen = fr["fan"] & ray_visible(fr["labels"], tuple(fr["spacing_mm"]))  # type: ignore[arg-type]
    fr["full"], fr["branch"] = fr["hv"] & seen, fr["branch_hv"] & seen
    return fr


def _pooled(pred: list[np.ndarray], truth: list[np.ndarray]) -> dict[str, float]:
    from liverfsm.vision.metrics import overlap_metrics

    m = overlap_metrics(np.stack(pred), np.stack(truth))
    return {"dice": round(m.dice, 3), "precision": round(m.precision, 3), "recall": round(m.recall, 3)}


def unet(model: str, weights_dir: Path | None) -> object:
    """The package's U-Net, or the one in ``weights_dir`` (``<model>.pt`` + ``.json``, e.g. earlier weights)."""
    from liverfsm.vision.segment import UNetSegmenter

    if weights_dir is None:
        return UNetSegmenter.from_package(model)  # type: ignore[arg-type]
    return UNetSegmenter.from_files(weights_dir / f"{model}.pt", weights_dir / f"{model}.json")


def score(out_json: Path | None, weights_dir: Path | None = None) -> dict[str, object]:
    from liverfsm.drivers.sim.phantom import Tissue
    from liverfsm.vision.segment import ClassicalSegmenter, largest_component

    files = sorted(CACHE.glob("frame*.npz"))
    if not files:
        raise SystemExit(f"no rendered frames in {CACHE}; run with --render N first")
    phantoms: dict[int, object] = {}
    frames = [load_frame(f, phantoms) for f in files]
    models = {
        "full": (unet("full", weights_dir), "full", False),
        "branch": (unet("branch", weights_dir), "branch", True),  # largest component, as HVSearch uses it
        "classical_full": (ClassicalSegmenter(), "full", False),
        "classical_branch": (ClassicalSegmenter(largest_only=True), "branch", False),
    }

    def shown(fr: dict, gain: float, dr: float) -> np.ndarray:
        ref = liver_reference(fr["envelope"], fr["labels"], fr["fan"], dynamic_range_db=dr)
        return display(fr["envelope"], fr["fan"], ref, gain, dr)

    images = np.stack([shown(fr, 0.0, 60.0) for fr in frames])
    result: dict[str, object] = {"n_frames": len(frames), "phantoms": sorted({int(fr["seed"]) for fr in frames}), "models": {},
                                 "weights": {k: m[0].identity().model_dump() for k, m in models.items() if not k.startswith("classical")}}
    lumen_db = []
    for fr, img in zip(frames, images):
        liver = (fr["labels"] == Tissue.LIVER) & fr["fan"]
        if fr["full"].any() and liver.any():
            lumen_db.append(20 * np.log10(np.median(fr["envelope"][fr["full"]]) / np.median(fr["envelope"][liver])))
    result["lumen_minus_liver_db_median"] = round(float(np.median(lumen_db)), 1) if lumen_db else None
    result["lumen_grey_median"] = int(np.median(np.concatenate([img[fr["full"]] for fr, img in zip(frames, images)]))) if lumen_db else None
    for name, (seg, target, lcc) in models.items():
        pred = seg.segment(images)
        if lcc:
            pred = largest_component(pred)
        pred = pred & np.stack([fr["fan"] for fr in frames])
        truth = [fr[target] for fr in frames]
        per_phantom = {}
        for s in result["phantoms"]:  # type: ignore[union-attr]
            idx = [i for i, fr in enumerate(frames) if int(fr["seed"]) == s]
            per_phantom[str(s)] = _pooled([pred[i] for i in idx], [truth[i] for i in idx])["dice"]
        result["models"][name] = {"pooled": _pooled(list(pred), truth), "per_phantom_dice": per_phantom}  # type: ignore[index]
    sweep = {}
    full_seg = models["full"][0]
    for g, dr in itertools.product(GAINS_DB, DYNAMIC_RANGES_DB):
        imgs = np.stack([shown(fr, g, dr) for fr in frames])
        pred = full_seg.segment(imgs) & np.stack([fr["fan"] for fr in frames])
        sweep[f"gain {g:+.0f} dB, DR {dr:.0f} dB"] = _pooled(list(pred), [fr["full"] for fr in frames])["dice"]
    result["sweep_full_dice"] = sweep
    if out_json is not None:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(result, indent=1))
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--render", type=int, default=0, help="render the first N frames of the fixed set (missing ones only)")
    ap.add_argument("--density", type=float, default=XsimParams().density_per_mm2, help="scatterers per mm^2")
    ap.add_argument("--out", default="logs/xsim/results.json")
    ap.add_argument("--weights", type=Path, default=None, help="score the U-Nets in this folder (full/branch .pt + .json) instead of the package's")
    args = ap.parse_args()
    if args.render:
        render(args.render, XsimParams(density_per_mm2=args.density))
    result = score(Path(args.out), args.weights)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
