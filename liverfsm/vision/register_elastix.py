"""A peer registration set up as an elastix user would: rigid, on capped distance maps, multi-resolution.

Both vessel masks become distance maps to their vessels, capped at ``cap_mm`` (a robust,
smooth cost landscape a few millimetres wide). The fixed image is H_US's (base frame): its
samples are drawn only near the US vessels inside the field of view (a mask of the vessels
dilated by the cap), so the CT vessels the probe never saw cost nothing. The moving image is
H_CT's map. elastix's rigid (Euler) transform maps fixed points to moving points, which is
``T_ct_from_base``; the start is folded into the moving image's geometry (no resampling), so
the optimiser starts from the identity. Advanced mean squares, adaptive stochastic gradient
descent, a 3-level pyramid: elastix's default rigid map with the metric and the
initialisation changed.

itk-elastix is an optional dependency (``pip install -e ".[peer]"``): benchmarks and the
robustness experiment use it, no mission does.
"""

from __future__ import annotations

import time

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.geometry import T_from_sitk_transform, apply, image_T_physical_from_index, invert


class ElastixSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    cap_mm: float = Field(4.0, gt=0, le=20, description="distance maps are capped here")
    spacing_mm: float = Field(1.0, gt=0, description="both maps are resampled to this isotropic spacing")
    resolutions: int = Field(3, ge=1, le=6)
    iterations: int = Field(300, ge=10, le=5000, description="per resolution")
    spatial_samples: int = Field(4000, ge=100, le=100000, description="random samples per iteration, inside the fixed mask")
    margin_mm: float = Field(40.0, ge=0, le=200, description="the CT map covers H_US's box under the start plus this")
    threads: int = Field(1, ge=1, le=64)


class ElastixResult(BaseModel):
    T_ct_from_base: list[list[float]]
    wall_time_s: float

    def T_base_from_ct(self) -> np.ndarray:
        return invert(np.asarray(self.T_ct_from_base, dtype=float))


def _corners_mm(image: sitk.Image) -> np.ndarray:
    n = np.asarray(image.GetSize(), dtype=float) - 1
    idx = np.array([[i, j, k] for i in (0, n[0]) for j in (0, n[1]) for k in (0, n[2])])
    return apply(image_T_physical_from_index(image), idx)


def _capped_distance(mask: sitk.Image, spacing_mm: float, cap_mm: float, box_mm: tuple[np.ndarray, np.ndarray] | None = None) -> sitk.Image:
    """Distance (mm) to the mask's vessels, capped, on an axis-aligned grid of ``spacing_mm``.

    The grid covers ``box_mm`` (lo, hi in the mask's physical frame), else the mask's own box.
    """
    binary = sitk.Cast(mask > 0, sitk.sitkUInt8)
    if box_mm is None:
        corners = _corners_mm(binary)
        box_mm = (corners.min(axis=0), corners.max(axis=0))
    lo, hi = box_mm
    ref = sitk.Image([int(np.ceil(v / spacing_mm)) + 1 for v in hi - lo], sitk.sitkUInt8)
    ref.SetSpacing([spacing_mm] * 3)
    ref.SetOrigin(tuple(float(v) for v in lo))
    on_grid = sitk.Resample(binary, ref, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    d = sitk.SignedMaurerDistanceMap(on_grid, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    return sitk.Clamp(sitk.Cast(d, sitk.sitkFloat32), sitk.sitkFloat32, 0.0, cap_mm)


def _to_itk(image: sitk.Image, T_turn: np.ndarray | None = None):  # noqa: ANN202 - an itk.Image
    """The same voxels as an itk image; with ``T_turn`` (new coordinates -> old), re-expressed as x' = T_turn^-1 x."""
    import itk

    arr = sitk.GetArrayFromImage(image)
    out = itk.image_from_array(np.ascontiguousarray(arr))
    D = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    o = np.asarray(image.GetOrigin(), dtype=float)
    if T_turn is not None:
        inv = invert(T_turn)
        D, o = inv[:3, :3] @ D, inv[:3, :3] @ o + inv[:3, 3]
    out.SetOrigin(o.tolist())
    out.SetSpacing(list(image.GetSpacing()))
    out.SetDirection(itk.matrix_from_array(D))
    return out


def elastix_register(
    h_us: sitk.Image, h_ct: sitk.Image, T_ct_from_base_start: np.ndarray, settings: ElastixSettings | None = None
) -> ElastixResult:
    """Rigid elastix registration of H_US (fixed, base frame) to H_CT (moving) from ``T_ct_from_base_start``."""
    import itk

    s = settings or ElastixSettings()
    t0 = time.perf_counter()
    fixed_map = _capped_distance(h_us, s.spacing_mm, s.cap_mm)
    near_us = sitk.Cast(fixed_map < s.cap_mm, sitk.sitkUInt8)  # samples only near the US vessels
    # the CT's map only where H_US lands from the start, plus a margin (the moving pyramid is the cost)
    landed = apply(np.asarray(T_ct_from_base_start, dtype=float), _corners_mm(h_us))
    moving_map = _capped_distance(h_ct, s.spacing_mm, s.cap_mm, (landed.min(axis=0) - s.margin_mm, landed.max(axis=0) + s.margin_mm))
    fixed = _to_itk(fixed_map)
    mask = _to_itk(near_us)
    moving = _to_itk(moving_map, T_turn=np.asarray(T_ct_from_base_start, dtype=float))

    po = itk.ParameterObject.New()
    pm = po.GetDefaultParameterMap("rigid", s.resolutions)
    pm["Metric"] = ["AdvancedMeanSquares"]
    pm["AutomaticTransformInitialization"] = ["false"]
    pm["MaximumNumberOfIterations"] = [str(s.iterations)]
    pm["NumberOfSpatialSamples"] = [str(s.spatial_samples)]
    pm["ImageSampler"] = ["RandomCoordinate"]
    pm["ErodeMask"] = ["false"]
    pm["DefaultPixelValue"] = [str(s.cap_mm)]
    pm["WriteResultImage"] = ["false"]
    po.AddParameterMap(pm)
    method = itk.ElastixRegistrationMethod.New(fixed, moving)
    method.SetParameterObject(po)
    method.SetFixedMask(mask)
    method.SetLogToConsole(False)
    method.SetNumberOfThreads(s.threads)
    method.UpdateLargestPossibleRegion()
    tp = method.GetTransformParameterObject()
    params = [float(v) for v in tp.GetParameter(0, "TransformParameters")]
    centre = [float(v) for v in tp.GetParameter(0, "CenterOfRotationPoint")]
    euler = sitk.Euler3DTransform()
    euler.SetCenter(centre)
    euler.SetRotation(*params[:3])
    euler.SetTranslation(params[3:6])
    T_turned_from_base = T_from_sitk_transform(euler)  # fixed (base) point -> moving (turned) point
    T = np.asarray(T_ct_from_base_start, dtype=float) @ T_turned_from_base
    return ElastixResult(T_ct_from_base=T.tolist(), wall_time_s=time.perf_counter() - t0)

