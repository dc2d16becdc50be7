"""Registration benchmark: paper vs best settings on simulated acquisitions with known truth.

A hepatic-vein label (the digital twin's phantom when drivers.sim.phantom is importable, else
a procedural tube tree) is placed at a known rigid pose (translation tens of mm, yaw up to
10 deg). A 64-frame, 60 mm sweep of 80 mm x 150 mm frames at 0.5 mm/px is cut from it with
``ct_plane_mask`` at ``probe_down_pose`` waypoints around the confluence, corrupted with
segmentation noise (missed pixels, false blobs, portal-vein confusion, boundary jitter, a
smooth deformation strongest under the probe), stacked with ``stack_masks`` and registered.

    .venv/bin/python benchmarks/register.py --trials 10

prints, per method, Dice before/after (the paper: 0.29 -> 0.49), TRE at liver points (median,
p90) and the wall time per registration.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass

import numpy as np
import scipy.ndimage as ndi
import SimpleITK as sitk

from liverfsm.geometry import apply, invert, make_T, probe_down_pose, rot_z, translation
from liverfsm.vision.register import RegistrationSettings, best_settings, paper_settings, register
from liverfsm.vision.slice import ct_plane_mask
from liverfsm.vision.volume import hv_volume_from_labels, stack_masks

FRAME_SHAPE = (300, 160)  # 150 mm deep x 80 mm wide
FRAME_SPACING = (0.5, 0.5)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), t


def tube_tree_label(spacing_mm: float = 1.0) -> tuple[sitk.Image, np.ndarray]:
    """A procedural HV tree in a CT frame whose axes are the base axes at zero placement.

    x superior, y left-right, z up (anterior); skin at z = 0, confluence at (0, 0, -80).
    Returns the label (1 IVC, 2 RHV, 3 MHV, 4 LHV, 5 portal vein) and the confluence (mm).
    """
    lo = np.array([-110.0, -110.0, -170.0])
    hi = np.array([70.0, 110.0, 0.0])
    n = np.round((hi - lo) / spacing_mm).astype(int) + 1
    z, y, x = np.meshgrid(*(lo[::-1][i] + spacing_mm * np.arange(n[::-1][i]) for i in range(3)), indexing="ij")
    p = np.stack([x, y, z], axis=-1).astype(np.float32)
    conf = np.array([0.0, 0.0, -80.0])
    arr = np.zeros(p.shape[:3], dtype=np.uint8)
    # (label, start, end, radius at start, radius at end)
    tubes = [
        (1, conf + [-100, 0, -15], conf + [45, 0, 5], 11.0, 11.0),
        (2, conf + [2, -8, 2], conf + [-60, -75, 20], 6.0, 3.0),
        (2, conf + [-25, -30, 9], conf + [-45, -40, -25], 3.5, 2.0),
        (3, conf + [3, 4, 6], conf + [-65, 5, 45], 5.5, 3.0),
        (3, conf + [-30, 4, 25], conf + [-50, 30, 30], 3.0, 2.0),
        (4, conf + [4, 8, 4], conf + [-50, 70, 25], 5.0, 2.5),
        (5, conf + [-70, -10, -5], conf + [-60, 60, 10], 6.0, 4.0),
        (5, conf + [-65, 10, -2], conf + [-95, -60, 0], 5.0, 3.0),
    ]
    for lab, a, b, r0, r1 in tubes:
        d, t = _segment_distance(p, np.asarray(a, np.float32), np.asarray(b, np.float32))
        inside = d <= (r0 + (r1 - r0) * t)
        arr[inside & (arr == 0)] = lab
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing([spacing_mm] * 3)
    img.SetOrigin(lo.tolist())
    return img, conf


@dataclass
class Scene:
    """One simulated trial: the CT label, the truth, and what the robot acquired."""

    label: sitk.Image
    T_base_from_ct: np.ndarray
    masks: np.ndarray
    poses: list[np.ndarray]
    liver_points_ct: np.ndarray


def _smooth_field(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    f = ndi.gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return f / (f.std() + 1e-12)


def simulate_acquisition(
    label: sitk.Image,
    confluence_ct: np.ndarray,
    skin_ct: np.ndarray,
    R_nominal_from_ct: np.ndarray,
    rng: np.random.Generator,
    *,
    max_shift_mm: float = 30.0,
    max_yaw_deg: float = 10.0,
    n_frames: int = 64,
    length_mm: float = 60.0,
    noise: bool = True,
    deformation_mm: float = 3.0,
    liver_points_ct: np.ndarray | None = None,
) -> Scene:
    """Place the phantom, sweep the probe around the confluence, segment with realistic errors.

    ``R_nominal_from_ct`` turns CT axes into base axes for an unyawed placement; ``skin_ct``
    is the skin point above the confluence, which lands near (450, 0, 100) mm on the table.
    """
    yaw = np.radians(rng.uniform(-max_yaw_deg, max_yaw_deg))
    table = np.array([450.0, 0.0, 100.0]) + rng.uniform(-max_shift_mm, max_shift_mm, 3) * [1, 1, 0.3]
    T_nom = make_T(R_nominal_from_ct)
    T_true = translation(table) @ make_T(rot_z(yaw)) @ translation(-apply(T_nom, skin_ct)) @ T_nom
    conf_base = apply(T_true, confluence_ct)
    skin_base_z = apply(T_true, skin_ct)[2]
    centre = np.array([conf_base[0], conf_base[1], skin_base_z]) + np.append(rng.uniform(-4, 4, 2), 0.0)
    xs = centre[0] + np.linspace(-length_mm / 2, length_mm / 2, n_frames)
    poses = [probe_down_pose(np.array([x, centre[1], centre[2]])) for x in xs]
    T_ct_from_base = invert(T_true)
    labels = (1, 2, 3, 4, 5) if noise else (1, 2, 3, 4)
    raw = np.stack([ct_plane_mask(label, T_ct_from_base @ P, FRAME_SHAPE, FRAME_SPACING, labels=labels) for P in poses])
    masks = raw
    if noise:
        lab_hv = np.stack([ct_plane_mask(label, T_ct_from_base @ P, FRAME_SHAPE, FRAME_SPACING) for P in poses])
        pv = raw & ~lab_hv
        masks = _corrupt(lab_hv, pv, rng, deformation_mm)
    if liver_points_ct is None:
        liver_points_ct = confluence_ct + rng.uniform([-40, -60, -40], [25, 60, 35], size=(200, 3))
    liver = liver_points_ct
    return Scene(label=label, T_base_from_ct=T_true, masks=masks, poses=poses, liver_points_ct=liver)


def _corrupt(hv: np.ndarray, pv: np.ndarray, rng: np.random.Generator, deformation_mm: float) -> np.ndarray:
    """Segmentation errors of a full-vessel network on B-mode, frame by frame."""
    n, rows, cols = hv.shape
    # a smooth in-plane deformation, consistent across neighbouring frames, strongest near the probe
    coarse = (max(2, n // 8), rows // 30, cols // 30)
    depth_weight = np.exp(-np.arange(rows) * FRAME_SPACING[0] / 50.0)[:, None]
    disp = []
    for _ in range(2):
        f = ndi.zoom(rng.standard_normal(coarse), np.array((n, rows, cols)) / np.array(coarse), order=3)[:n, :rows, :cols]
        disp.append(f / (np.abs(f).max() + 1e-9) * deformation_mm / FRAME_SPACING[0] * depth_weight)
    compress = rng.uniform(1.0, 3.0) / FRAME_SPACING[0] * depth_weight  # probe pushes the tissue down
    r, c = np.mgrid[0:rows, 0:cols].astype(np.float32)
    out = np.zeros_like(hv)
    for i in range(n):
        m = hv[i].astype(np.float32)
        if rng.random() < 0.3:  # the network confuses a portal vein for a hepatic vein
            m = np.maximum(m, pv[i].astype(np.float32))
        m = ndi.map_coordinates(m, [r - disp[0][i] - compress, c - disp[1][i]], order=0, mode="constant")
        # boundary jitter: blur + smooth noise, re-threshold
        soft = ndi.gaussian_filter(m, 2.0) + 0.25 * _smooth_field(rng, (rows, cols), 4.0)
        m = soft > 0.5
        # missed pixels: smooth holes, worse with depth (attenuation)
        miss = _smooth_field(rng, (rows, cols), 10.0) > (1.3 - 1.2 * np.linspace(0, 1, rows)[:, None])
        m &= ~miss
        # false blobs
        for _ in range(rng.poisson(1.5)):
            cy, cx = rng.uniform(20, rows - 5), rng.uniform(5, cols - 5)
            ry, rx = rng.uniform(3, 10, 2)
            m |= ((r - cy) / ry) ** 2 + ((c - cx) / rx) ** 2 <= 1.0
        out[i] = m
    return out


def tre_mm(T_est: np.ndarray, T_true: np.ndarray, points_ct: np.ndarray) -> np.ndarray:
    return np.linalg.norm(apply(T_est, points_ct) - apply(T_true, points_ct), axis=1)


@dataclass
class Source:
    label: sitk.Image
    confluence_ct: np.ndarray
    skin_ct: np.ndarray
    R_nominal_from_ct: np.ndarray
    liver_points_ct: np.ndarray | None
    name: str


def load_source(source: str, seed: int = 0) -> Source:
    """The digital twin's phantom when available (``auto``), else the procedural tube tree."""
    if source in ("auto", "phantom"):
        try:
            from liverfsm.drivers.sim.phantom import make_phantom
        except ImportError:
            if source == "phantom":
                raise
        else:
            ph = make_phantom(seed)
            c = ph.confluence_mm
            top = float(ph.surface_z_mm(np.array([c[0]]), np.array([c[1]]))[0])
            T_ct_from_p = ph.T_ct_from_phantom
            liver = np.vstack([ph.target_grid_ct_mm(), ph.default_targets_ct_mm()])
            return Source(
                label=ph.hv_label_image(),
                confluence_ct=apply(T_ct_from_p, c),
                skin_ct=apply(T_ct_from_p, np.array([c[0], c[1], top])),
                R_nominal_from_ct=ph.T_phantom_from_ct[:3, :3],
                liver_points_ct=liver,
                name=f"phantom seed {seed}",
            )
    label, conf = tube_tree_label()
    return Source(label, conf, conf + [0.0, 0.0, 80.0], np.eye(3), None, "tubes")


def variants() -> dict[str, RegistrationSettings]:
    """The two presets and the ablations that chose the best one."""
    best = best_settings()
    return {
        "paper": paper_settings(),
        "best": best,
        # ablations of the best method
        "best_centroid_init": best.model_copy(update={"global_search": False, "yaw_starts_deg": [0.0]}),
        "best_one_yaw": best.model_copy(update={"yaw_starts_deg": [0.0], "refine_starts": 1}),
        "best_forward_only": best.model_copy(update={"symmetric": False}),
        "best_cap4_2000": best.model_copy(update={"robust_mm": 4.0, "max_points": 2000}),
        # intensity alternatives: smoothed masks, mean squares, a (4, 2, 1) pyramid, linear interpolation
        "intensity_ms_pyramid": RegistrationSettings(
            method="intensity", image="smoothed", smoothing_sigma_mm=2.0, metric="mean_squares", sampling="random",
            sampling_fraction=0.05, interpolator="linear", iterations=100, shrink_factors=[4, 2, 1],
            smoothing_sigmas_vox=[2.0, 1.0, 0.0],
        ),
        "intensity_mi_pyramid_yaw": paper_settings().model_copy(update={
            "sampling": "random", "sampling_fraction": 0.05, "iterations": 100, "shrink_factors": [4, 2, 1],
            "smoothing_sigmas_vox": [2.0, 1.0, 0.0], "yaw_starts_deg": [-10.0, 0.0, 10.0],
        }),
    }


def run(trials: int, methods: list[str], seed: int, source: str, noise: bool) -> dict:
    src = load_source(source)
    origin = src.name
    h_ct = hv_volume_from_labels(src.label)
    presets = variants()
    out: dict = {"source": origin, "trials": trials, "seed": seed, "noise": noise, "methods": {}}
    rows: dict[str, list[dict]] = {m: [] for m in methods}
    for t in range(trials):
        rng = np.random.default_rng(seed + t)
        scene = simulate_acquisition(
            src.label, src.confluence_ct, src.skin_ct, src.R_nominal_from_ct, rng, noise=noise, liver_points_ct=src.liver_points_ct
        )
        h_us = stack_masks(scene.masks, scene.poses, FRAME_SPACING)
        for m in methods:
            res = register(h_us, h_ct, presets[m], R_base_from_ct_prior=src.R_nominal_from_ct)
            tre = tre_mm(res.T(), scene.T_base_from_ct, scene.liver_points_ct)
            rows[m].append(
                {
                    "dice_before": res.before.dice,
                    "dice_after": res.after.dice,
                    "precision_after": res.after.precision,
                    "recall_after": res.after.recall,
                    "tre_median": float(np.median(tre)),
                    "tre_p90": float(np.percentile(tre, 90)),
                    "quality": res.quality,
                    "wall_s": res.wall_time_s,
                }
            )
            r = rows[m][-1]
            print(
                f"trial {t} {m:6s} dice {r['dice_before']:.3f} -> {r['dice_after']:.3f}  "
                f"TRE median {r['tre_median']:.2f} p90 {r['tre_p90']:.2f} mm  quality {r['quality']:.2f}  {r['wall_s']:.2f} s",
                flush=True,
            )
    for m in methods:
        agg = {k: float(np.median([r[k] for r in rows[m]])) for k in rows[m][0]}
        agg["dice_before_mean"] = float(np.mean([r["dice_before"] for r in rows[m]]))
        agg["dice_after_mean"] = float(np.mean([r["dice_after"] for r in rows[m]]))
        agg["tre_median_all"] = float(np.median([r["tre_median"] for r in rows[m]]))
        agg["tre_p90_all"] = float(np.percentile([r["tre_p90"] for r in rows[m]], 90))
        out["methods"][m] = {"median": agg, "trials": rows[m]}
        print(
            f"{m:6s} ({origin}, {trials} trials): Dice mean {agg['dice_before_mean']:.3f} -> {agg['dice_after_mean']:.3f}; "
            f"TRE median of medians {agg['tre_median']:.2f} mm, median p90 {agg['tre_p90']:.2f} mm; "
            f"wall median {agg['wall_s']:.2f} s"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--methods", default="paper,best", help=f"comma-separated, from: {','.join(variants())}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--source", choices=["auto", "phantom", "tubes"], default="auto")
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--json", default="", help="write the figures here (e.g. logs/register_bench.json)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    out = run(args.trials, args.methods.split(","), args.seed, args.source, not args.no_noise)
    print(f"total {time.perf_counter() - t0:.1f} s on {os.cpu_count()} cores")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
