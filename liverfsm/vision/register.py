"""3D vessel registration and the CT-to-robot mapping (paper Algorithm 4).

``register(h_us, h_ct, settings)`` follows the algorithm's three steps and its composition
exactly:

1. resample and crop both volumes to one spacing and shape, centred on their centroids
   (each keeps its own coordinate system: H_US in the robot base frame, H_CT in CT LPS);
2. H' = H_US translated by g_CT - g_US;
3. uT_c = registration of H_CT (fixed) and H' (moving): it maps CT points into H';
   then ``T_base_from_ct = T_base_from_us @ Translation(g_US - g_CT) @ uT_c``.

``paper_settings()`` is the authors' registration (Mattes MI on binary masks, one level, 30
gradient-descent steps). ``best_settings()`` is this project's method, chosen by measurement
(benchmarks/register.py): a global FFT search over translation at each yaw start, scored by
the Dice of the US vessels against the CT vessels inside the US field of view, then a
symmetric robust chamfer refinement on distance maps. Neither hard-codes any axis flip: the
only orientation prior is ``R_base_from_ct_prior`` (how the patient lies on the table),
identity unless the caller knows better.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, Field

from liverfsm.geometry import apply, centroid_mm, invert, make_T, translation
from liverfsm.vision.metrics import OverlapMetrics, overlap_metrics
from liverfsm.vision.register_chamfer import _distance_map, _grid_from_points, _rasterise, _voxel_points, chamfer_register
from liverfsm.vision.register_intensity import intensity_register_starts
from liverfsm.vision.register_settings import RegistrationSettings, best_settings, paper_settings

__all__ = ["RegistrationResult", "RegistrationSettings", "best_settings", "compose_mapping", "fit_quality", "overlap_under", "paper_settings", "register", "resample_crop"]


class RegistrationResult(BaseModel):
    """The mapping and how well it fits, with the paper's before/after overlap figures."""

    T_base_from_ct: list[list[float]]
    T_u_from_c: list[list[float]]
    g_us_mm: list[float]
    g_ct_mm: list[float]
    metric_value: float
    iterations: int
    wall_time_s: float
    before: OverlapMetrics
    after: OverlapMetrics
    quality: float = Field(description="fraction of US vessel voxels within tolerance of CT vessel after registration")
    method: str
    start_yaw_deg: float

    def T(self) -> np.ndarray:
        return np.asarray(self.T_base_from_ct, dtype=float)


def compose_mapping(T_base_from_us: np.ndarray, g_us: np.ndarray, g_ct: np.ndarray, T_u_from_c: np.ndarray) -> np.ndarray:
    """Algorithm 4 line 10: ^pT_c = ^pT_u o Translation(g_US - g_CT) o ^uT_c."""
    return np.asarray(T_base_from_us, dtype=float) @ translation(np.asarray(g_us) - np.asarray(g_ct)) @ np.asarray(T_u_from_c, dtype=float)


# ---------------------------------------------------------------------------------------
# step 1: resample and crop


def resample_crop(image: sitk.Image, centre_mm: np.ndarray, spacing_mm: float, size: int, interpolator: int = sitk.sitkNearestNeighbor) -> sitk.Image:
    """A size^3 axis-aligned grid of spacing_mm centred on ``centre_mm`` in the image's own frame."""
    half = (size - 1) / 2.0 * spacing_mm
    ref = sitk.Image([size] * 3, image.GetPixelID())
    ref.SetSpacing([spacing_mm] * 3)
    ref.SetOrigin(tuple(float(c - half) for c in centre_mm))
    ref.SetDirection(tuple(np.eye(3).ravel().tolist()))
    return sitk.Resample(image, ref, sitk.Transform(), interpolator, 0.0, image.GetPixelID())


def _translated(image: sitk.Image, t: np.ndarray) -> sitk.Image:
    out = sitk.Image(image)
    out.SetOrigin(tuple(float(o + d) for o, d in zip(image.GetOrigin(), t)))
    return out


def _moved_onto(moving: sitk.Image, reference: sitk.Image, T_moving_from_ref: np.ndarray) -> np.ndarray:
    """Array of ``moving`` pulled onto ``reference``'s grid through T (ref point -> moving point)."""
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(T_moving_from_ref[:3, :3].ravel().tolist())
    tx.SetTranslation(T_moving_from_ref[:3, 3].tolist())
    out = sitk.Resample(moving, reference, tx, sitk.sitkNearestNeighbor, 0.0, sitk.sitkUInt8)
    return sitk.GetArrayFromImage(out) > 0


# ---------------------------------------------------------------------------------------


def register(
    h_us: sitk.Image,
    h_ct: sitk.Image,
    settings: RegistrationSettings | None = None,
    *,
    T_base_from_us: np.ndarray | None = None,
    R_base_from_ct_prior: np.ndarray | None = None,
    check: Callable[[], None] = lambda: None,
) -> RegistrationResult:
    """Algorithm 4: the mapping ``T_base_from_ct`` from H_US (base frame) and H_CT (CT frame).

    ``T_base_from_us`` is the paper's ^pT_u, identity when H_US was built by
    :func:`liverfsm.vision.volume.stack_masks` (its physical space is the base frame).
    ``R_base_from_ct_prior`` is the nominal orientation of the CT on the table (identity:
    CT axes along base axes); the yaw starts perturb it about base z. ``check`` is called
    between starts and cost evaluations (a state passes its cancel check, so a timeout or a
    signal stops the registration instead of waiting for it).
    """
    s = settings or best_settings()
    t0 = time.perf_counter()
    T_pu = np.eye(4) if T_base_from_us is None else np.asarray(T_base_from_us, dtype=float)
    R_prior = np.eye(3) if R_base_from_ct_prior is None else np.asarray(R_base_from_ct_prior, dtype=float)[:3, :3]

    # 1. resample and crop (coordinate systems unchanged); 2. H' = H_US moved by g_CT - g_US
    _, ct_c, g_us, g_ct, h_prime = _crops(h_us, h_ct, s)
    # "before": H' against H_CT with the orientation prior only (rotation about g_CT)
    T_before = make_T(R_prior, g_ct - R_prior @ g_ct)
    before = overlap_metrics(_moved_onto(h_prime, ct_c, T_before), sitk.GetArrayViewFromImage(ct_c) > 0)

    # 3. registration: uT_c maps CT points into H'
    if s.method == "intensity":
        T_uc, metric_value, iterations, yaw0 = intensity_register_starts(ct_c, h_prime, s, R_prior, g_ct, check)
    else:
        T_ct_from_base, metric_value, iterations, yaw0, cham = chamfer_register(h_us, h_ct, s, R_prior, g_us, g_ct, check)
        # H' = H_US + (g_CT - g_US), so uT_c = Translation(g_CT - g_US) o T_base_from_ct
        T_uc = translation(g_ct - g_us) @ invert(T_ct_from_base)

    T_base_from_ct = compose_mapping(T_pu, g_us, g_ct, T_uc)
    after = overlap_metrics(_moved_onto(h_prime, ct_c, T_uc), sitk.GetArrayViewFromImage(ct_c) > 0)
    if s.method == "chamfer":
        quality = cham.near_fraction(invert(T_base_from_ct) @ T_pu, s.quality_tolerance_mm)
    else:
        quality = fit_quality(h_us, h_ct, invert(T_base_from_ct) @ T_pu, s.quality_tolerance_mm)
    return RegistrationResult(
        T_base_from_ct=T_base_from_ct.tolist(),
        T_u_from_c=T_uc.tolist(),
        g_us_mm=g_us.tolist(),
        g_ct_mm=g_ct.tolist(),
        metric_value=metric_value,
        iterations=iterations,
        wall_time_s=time.perf_counter() - t0,
        before=before,
        after=after,
        quality=quality,
        method=s.method,
        start_yaw_deg=yaw0,
    )


def _crops(h_us: sitk.Image, h_ct: sitk.Image, s: RegistrationSettings) -> tuple[sitk.Image, sitk.Image, np.ndarray, np.ndarray, sitk.Image]:
    """Algorithm 4 lines 1-4: both crops, the crops' centroids g_US and g_CT, and H'."""
    us_c = resample_crop(sitk.Cast(h_us > 0, sitk.sitkUInt8), centroid_mm(h_us), s.spacing_mm, s.crop_size)
    ct_c = resample_crop(sitk.Cast(h_ct > 0, sitk.sitkUInt8), centroid_mm(h_ct), s.spacing_mm, s.crop_size)
    g_us = centroid_mm(us_c)
    g_ct = centroid_mm(ct_c)
    return us_c, ct_c, g_us, g_ct, _translated(us_c, g_ct - g_us)


def overlap_under(h_us: sitk.Image, h_ct: sitk.Image, T_base_from_ct: np.ndarray, settings: RegistrationSettings | None = None) -> OverlapMetrics:
    """The "after" overlap of :func:`register` for any mapping (H_US in the base frame).

    On the twin, the mapping the probe's images really obey gives the Dice a perfect rigid
    registration would report: the ceiling of these volumes (deformation and segmentation
    keep it below 1).
    """
    s = settings or best_settings()
    _, ct_c, g_us, g_ct, h_prime = _crops(h_us, h_ct, s)
    T_uc = translation(g_ct - g_us) @ np.asarray(T_base_from_ct, dtype=float)  # compose_mapping solved for uT_c
    return overlap_metrics(_moved_onto(h_prime, ct_c, T_uc), sitk.GetArrayViewFromImage(ct_c) > 0)


def fit_quality(h_us: sitk.Image, h_ct: sitk.Image, T_ct_from_us: np.ndarray, tolerance_mm: float = 2.0) -> float:
    """Fraction of US vessel voxels that land within ``tolerance_mm`` of a CT vessel voxel.

    The state thresholds this to route a poor fit to a retry; unlike Dice it does not punish
    the CT vessels the probe never saw.
    """
    pts = _voxel_points(h_us)
    if len(pts) == 0:
        return 0.0
    ct_pts = _voxel_points(h_ct)
    sp = float(min(h_ct.GetSpacing()))
    grid = _grid_from_points(ct_pts, sp, tolerance_mm + 2 * sp)
    near = _distance_map(_rasterise(grid, ct_pts), (sp, sp, sp)) <= tolerance_mm + 0.5 * sp
    idx = np.rint(grid.index_of(apply(T_ct_from_us, pts))).astype(int)
    ok = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=1)
    hit = np.zeros(len(pts), dtype=bool)
    hit[ok] = near[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    return float(hit.mean())
