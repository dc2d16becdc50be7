"""OMIA speed: median milliseconds per score at the US frame's size and at the paper's 1 mm/px sizes.

    .venv/bin/python benchmarks/omia.py

Cases: a 300 x 160 US mask against a same-size CT plane mask (this project's default,
``ct_plane_mask``), the same with a +-20 px shift window and a cached CT spectrum
(``OmiaMatcher``, what a slice-matching sweep uses), and the paper's reference: the US mask
at 1 mm/px (150 x 80) against a whole CT axial slice at 1 mm/px (e.g. 230 x 270). Also the
cost of building the CT reference with ``ct_plane_mask``.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np
import SimpleITK as sitk

from liverfsm.geometry import probe_down_pose
from liverfsm.vision.omia import OmiaMatcher, omia, resample_mask
from liverfsm.vision.slice import ct_axial_slice_mask, ct_plane_mask


def median_ms(fn: Callable[[], object], repeats: int = 30) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times)


def blobs(shape: tuple[int, int], n: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    r, c = np.mgrid[0 : shape[0], 0 : shape[1]]
    m = np.zeros(shape, dtype=bool)
    for _ in range(n):
        y, x = rng.uniform(0, shape[0]), rng.uniform(0, shape[1])
        m |= (r - y) ** 2 + (c - x) ** 2 < radius**2
    return m


def main() -> None:
    rng = np.random.default_rng(0)
    us = blobs((300, 160), 6, 12, rng)
    ct = blobs((300, 160), 6, 12, rng)
    matcher = OmiaMatcher(ct, us.shape, max_shift_px=20)
    us_1mm = resample_mask(us, (0.5, 0.5), 1.0)
    ct_axial = blobs((230, 270), 12, 7, rng)
    axial_matcher = OmiaMatcher(ct_axial, us_1mm.shape)
    print(f"omia 300x160 vs 300x160 (full search):          {median_ms(lambda: omia(us, ct)):.2f} ms")
    print(f"OmiaMatcher 300x160, +-20 px, cached CT FFT:     {median_ms(lambda: matcher.match(us, 20, True)):.2f} ms")
    print(f"omia paper 1 mm/px: 150x80 vs axial 230x270:     {median_ms(lambda: omia(us_1mm, ct_axial)):.2f} ms")
    print(f"OmiaMatcher paper 1 mm/px, cached CT FFT:        {median_ms(lambda: axial_matcher.match(us_1mm)):.2f} ms")
    print(f"resample_mask 300x160 at 0.5 -> 1 mm/px:         {median_ms(lambda: resample_mask(us, (0.5, 0.5), 1.0)):.2f} ms")
    try:
        from liverfsm.drivers.sim.phantom import make_phantom

        ph = make_phantom(0)
        label = ph.hv_label_image()
        T_ct_from_phantom = ph.T_ct_from_phantom
        c = ph.confluence_mm
        top = float(ph.surface_z_mm(np.array([c[0]]), np.array([c[1]]))[0])
        # the phantom frame as the base frame (no placement): the probe above the confluence
        pose = T_ct_from_phantom @ probe_down_pose(np.array([c[0], c[1], top]))
        target = (T_ct_from_phantom @ np.append(c, 1.0))[:3]
        name = "phantom seed 0"
        T_base_from_ct = ph.T_phantom_from_ct
    except ImportError:
        label = sitk.GetImageFromArray(rng.integers(0, 6, (300, 230, 340)).astype(np.uint8))
        label.SetSpacing((0.8, 0.8, 0.8))
        pose = probe_down_pose(np.array([100.0, 90.0, 200.0]))
        target = np.array([100.0, 90.0, 150.0])
        name = "random label"
        T_base_from_ct = np.eye(4)
    print(f"ct_plane_mask 300x160 ({name}):           {median_ms(lambda: ct_plane_mask(label, pose, (300, 160), (0.5, 0.5))):.2f} ms")
    print(f"ct_axial_slice_mask 1 mm/px ({name}):     {median_ms(lambda: ct_axial_slice_mask(label, target, T_base_from_ct)):.2f} ms")


if __name__ == "__main__":
    main()
