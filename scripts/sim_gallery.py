"""Write side-by-side PNGs of the digital twin: B-mode at the HV confluence with the CT and
labels on the same plane, more B-mode frames per profile, and the camera's RGB and depth.

Run: ``python scripts/sim_gallery.py --out docs/img [--seed 0]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import SimpleITK as sitk
from scipy.ndimage import map_coordinates

from liverfsm.drivers.base import Calibration
from liverfsm.drivers.sim.camera_render import CameraRenderer
from liverfsm.drivers.sim.profiles import camera_params_for
from liverfsm.drivers.sim.phantom import Phantom, Tissue, make_phantom
from liverfsm.drivers.sim.ultrasound import UltrasoundSim
from liverfsm.drivers.sim.profiles import ultrasound_params_for
from liverfsm.geometry import apply, image_T_physical_from_index, invert, make_T, probe_down_pose, rot_z

PALETTE = {
    Tissue.AIR: (0, 0, 0), Tissue.IVC: (40, 70, 255), Tissue.RHV: (255, 60, 60), Tissue.MHV: (60, 220, 60),
    Tissue.LHV: (250, 220, 40), Tissue.PORTAL: (230, 60, 230), Tissue.LIVER: (125, 70, 45),
    Tissue.BODY: (80, 80, 80), Tissue.FAT: (170, 160, 110), Tissue.VESSEL_WALL: (200, 200, 200),
    Tissue.PORTAL_WALL: (255, 190, 255), Tissue.BONE: (255, 255, 255), Tissue.AORTA: (255, 140, 0),
    Tissue.GEL: (20, 40, 60),
}


def colour_labels(labels: np.ndarray) -> np.ndarray:
    lut = np.zeros((256, 3), np.uint8)
    for t, c in PALETTE.items():
        lut[int(t)] = c
    return lut[labels]


def ct_on_plane(phantom: Phantom, points_phantom: np.ndarray) -> np.ndarray:
    """CT HU sampled (linear) at phantom points (rows, cols, 3), windowed to uint8."""
    ct = phantom.ct_image()
    arr = sitk.GetArrayViewFromImage(ct)
    T_index_from_phantom = np.linalg.inv(image_T_physical_from_index(ct)) @ phantom.T_ct_from_phantom  # scaled: not rigid
    ijk = apply(T_index_from_phantom, points_phantom.reshape(-1, 3))
    hu = map_coordinates(arr, ijk[:, ::-1].T, order=1, cval=-1000.0).reshape(points_phantom.shape[:2])
    return np.clip((hu + 120.0) / 370.0 * 255.0, 0, 255).astype(np.uint8)


def pose_on_body(phantom: Phantom, x: float, y: float, press_mm: float = 10.0) -> np.ndarray:
    top = float(phantom.surface_z_mm(np.array(x), np.array(y)))
    return probe_down_pose(np.array([x, y, top - press_mm]))


def caption(img: np.ndarray, text: str) -> np.ndarray:
    rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
    bar = np.full((18, rgb.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, rgb], axis=0)


def row(images: list[np.ndarray], gap: int = 4) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    out = []
    for im in images:
        im = np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)), constant_values=255)
        out += [im, np.full((h, gap, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], axis=1)


def upscale(img: np.ndarray, k: int = 2) -> np.ndarray:
    return cv2.resize(img, (img.shape[1] * k, img.shape[0] * k), interpolation=cv2.INTER_NEAREST)


def write(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {path} ({path.stat().st_size // 1024} KiB)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    ph = make_phantom(args.seed)
    c = ph.confluence_mm
    bench = UltrasoundSim(ph, ultrasound_params_for("bench"), seed=args.seed)

    # 1. B-mode at the confluence | CT on the same (undeformed) plane | labels of the frame
    T = pose_on_body(ph, c[0] + 4.0, c[1] + 8.0)
    img, lab = bench.render(T, 20.0, with_labels=True)
    ct = ct_on_plane(ph, bench.pixel_points_phantom_mm(T, 0.0))
    panel = row([caption(upscale(img), "B-mode, bench (Vscan Air CL), 20 N"), caption(upscale(ct), "CT, same plane"),
                 caption(upscale(colour_labels(lab)), "labels (deformed)")])
    write(args.out / "sim_us_confluence.png", panel)

    # 2. what else the probe sees, and the profiles
    views = [
        ("confluence, ideal", UltrasoundSim(ph, ultrasound_params_for("ideal"), args.seed), (c[0] + 4.0, c[1] + 8.0), 20.0),
        ("confluence, bench_linear (linear probe)", UltrasoundSim(ph, ultrasound_params_for("bench_linear"), args.seed), (c[0] + 4.0, c[1] + 8.0), 20.0),
        ("confluence, hard", UltrasoundSim(ph, ultrasound_params_for("hard"), args.seed), (c[0] + 4.0, c[1] + 8.0), 20.0),
        ("portal veins", bench, (c[0] + 48.0, c[1] + 20.0), 20.0),
        ("rib shadows", bench, (-75.0, -55.0), 20.0),
        ("weak contact, 2 N", bench, (c[0] + 4.0, c[1] + 8.0), 2.0),
    ]
    tiles = [caption(upscale(sim.render(pose_on_body(ph, x, y), f)[0]), name) for name, sim, (x, y), f in views]
    write(args.out / "sim_us_gallery.png", row(tiles))

    # 3. camera RGB and depth, hovering above the body as at the initial contact
    cam = CameraRenderer(ph, camera_params_for("bench"), seed=args.seed)
    T_bp = make_T(rot_z(0.05), np.array([480.0, 10.0, 0.0]))
    T_bc = probe_down_pose(np.array([470.0, 0.0, 420.0])) @ Calibration().T_tcp_from_camera()
    f = cam.render(T_bc, T_bp)
    d = f.depth_mm
    dn = np.where(d > 0, np.clip((d - 300.0) / 300.0, 0, 1) * 255, 0).astype(np.uint8)
    depth_rgb = cv2.cvtColor(cv2.applyColorMap(255 - dn, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    depth_rgb[d == 0] = 0
    write(args.out / "sim_camera.png", row([caption(f.rgb, "camera RGB (bench)"), caption(depth_rgb, "depth 300-600 mm, 0 = invalid")]))


if __name__ == "__main__":
    main()
