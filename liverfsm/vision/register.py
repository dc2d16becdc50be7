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
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
import scipy.fft
import scipy.ndimage as ndi
import scipy.optimize
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.geometry import (
    T_from_sitk_transform,
    apply,
    centroid_mm,
    image_T_physical_from_index,
    invert,
    make_T,
    matrix_from_rotvec,
    rot_z,
    rotvec_from_matrix,
    translation,
)
from liverfsm.vision.metrics import OverlapMetrics, overlap_metrics
from liverfsm.vision.volume import fan_of, fov_mask_ji


class RegistrationSettings(BaseModel):
    """Every choice of the registration, so the paper's and ours are two values of one model."""

    model_config = ConfigDict(extra="forbid")

    method: Literal["intensity", "chamfer"] = "intensity"
    spacing_mm: float = Field(1.0, gt=0, description="isotropic resample spacing (Algorithm 4 line 2)")
    crop_size: int = Field(150, gt=8, description="cube side in voxels, centred on each centroid")
    # the SimpleITK intensity registration (the paper's MI_OPT)
    initializer: Literal["geometry", "none"] = "geometry"
    image: Literal["binary", "smoothed", "distance"] = "binary"
    smoothing_sigma_mm: float = 2.0
    metric: Literal["mattes_mi", "mean_squares", "correlation"] = "mattes_mi"
    histogram_bins: int = 20
    sampling: Literal["regular", "random", "none"] = "regular"
    sampling_fraction: float = Field(0.2, gt=0, le=1)
    interpolator: Literal["nearest", "linear"] = "nearest"
    learning_rate: float = 1.0
    iterations: int = 30
    shrink_factors: list[int] = [1]
    smoothing_sigmas_vox: list[float] = [0.0]
    # shared by both methods
    yaw_starts_deg: list[float] = Field([0.0], description="starts about base z (phantom yaw on the table)")
    global_search: bool = Field(False, description="FFT search over all translations at each yaw start")
    global_spacing_mm: float = 2.0
    max_points: int = Field(2000, description="vessel points used by the chamfer refinement")
    refine_starts: int = Field(2, ge=1, description="best coarse starts that get the chamfer refinement")
    max_evaluations: int = Field(400, description="cost evaluations per refinement stage")
    symmetric: bool = Field(True, description="add the reverse term: CT vessel inside the FOV must be seen in US")
    robust_mm: float = Field(4.0, description="chamfer distances are capped here (outliers, partial view)")
    quality_tolerance_mm: float = Field(2.0, description="a US vessel voxel 'fits' within this of CT vessel")
    seed: int = 0


def paper_settings() -> RegistrationSettings:
    """The authors' published/reference-code registration (notes/reference-code.md)."""
    return RegistrationSettings(
        method="intensity",
        spacing_mm=1.0,
        crop_size=150,
        initializer="geometry",
        image="binary",
        metric="mattes_mi",
        histogram_bins=20,
        sampling="regular",
        sampling_fraction=0.2,
        # reference-code.md lists nearest-neighbour interpolation; as the *registration*
        # interpolator it gives an exactly zero Mattes gradient on binary masks in SimpleITK
        # 2.5 (measured: the transform never moves), so it is read as the resampling
        # interpolator (always nearest here) and the metric interpolates linearly.
        interpolator="linear",
        learning_rate=1.0,
        iterations=30,
        shrink_factors=[1],
        smoothing_sigmas_vox=[0.0],
        yaw_starts_deg=[0.0],
        global_search=False,
    )


def best_settings() -> RegistrationSettings:
    """The project's default, chosen by measurement in benchmarks/register.py."""
    return RegistrationSettings(
        method="chamfer",
        spacing_mm=1.0,
        crop_size=150,
        yaw_starts_deg=[-10.0, -5.0, 0.0, 5.0, 10.0],
        global_search=True,
        global_spacing_mm=3.0,
        # measured on the evaluation's bench acquisitions (9 trials, registration error at the
        # grid targets in the probe's frame, median / p90): robust 4 mm with 2000 points
        # 0.98 / 1.87 mm; 2 mm with 8000 points 0.84 / 1.23 mm (the paper's 1.37 / 1.96 mm)
        max_points=8000,
        robust_mm=2.0,
    )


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
# the paper's MI_OPT and its intensity variants (SimpleITK)


def _as_float(image: sitk.Image, kind: str, sigma_mm: float) -> sitk.Image:
    f = sitk.Cast(image > 0, sitk.sitkFloat32)
    if kind == "binary":
        return f
    if kind == "smoothed":
        return sitk.SmoothingRecursiveGaussian(f, sigma_mm)
    # signed distance to the vessel surface, capped: a smooth cost landscape for mean squares
    d = sitk.SignedMaurerDistanceMap(image > 0, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    return sitk.Clamp(sitk.Cast(d, sitk.sitkFloat32), sitk.sitkFloat32, -10.0, 10.0)


def _turned(image: sitk.Image, R: np.ndarray, centre: np.ndarray) -> sitk.Image:
    """The same voxels re-expressed in coordinates x'' = R^T (x - centre) + centre (no resampling)."""
    out = sitk.Image(image)
    D = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    o = np.asarray(image.GetOrigin(), dtype=float)
    out.SetOrigin(tuple(float(v) for v in R.T @ (o - centre) + centre))
    out.SetDirection(tuple(float(v) for v in (R.T @ D).ravel()))
    return out


def _intensity_register(fixed: sitk.Image, moving: sitk.Image, s: RegistrationSettings, R_start: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, float, int]:
    """SimpleITK rigid registration of fixed (CT) and moving (H'); returns (uT_c, metric, iterations).

    A start rotation R_start (the orientation prior, yawed) is folded into the moving image's
    geometry rather than into the Euler angles: a 90-degree axis permutation sits in Euler3D's
    gimbal lock, so the optimiser starts from the identity in the turned coordinates.
    """
    T_turn = make_T(R_start, centre - R_start @ centre)  # turned coordinates -> H'
    f = _as_float(fixed, s.image, s.smoothing_sigma_mm)
    m = _as_float(_turned(moving, R_start, centre), s.image, s.smoothing_sigma_mm)
    if s.initializer == "geometry":
        init = sitk.CenteredTransformInitializer(f, m, sitk.Euler3DTransform(), sitk.CenteredTransformInitializerFilter.GEOMETRY)
        tx = sitk.Euler3DTransform(init)
    else:
        tx = sitk.Euler3DTransform()
        tx.SetCenter(tuple(float(v) for v in centre))

    reg = sitk.ImageRegistrationMethod()
    if s.metric == "mattes_mi":
        reg.SetMetricAsMattesMutualInformation(numberOfHistogramBins=s.histogram_bins)
    elif s.metric == "mean_squares":
        reg.SetMetricAsMeanSquares()
    else:
        reg.SetMetricAsCorrelation()
    if s.sampling == "none":
        reg.SetMetricSamplingStrategy(reg.NONE)
    else:
        reg.SetMetricSamplingStrategy(reg.REGULAR if s.sampling == "regular" else reg.RANDOM)
        reg.SetMetricSamplingPercentage(s.sampling_fraction, seed=s.seed + 1)
    reg.SetInterpolator(sitk.sitkNearestNeighbor if s.interpolator == "nearest" else sitk.sitkLinear)
    reg.SetOptimizerAsGradientDescent(learningRate=s.learning_rate, numberOfIterations=s.iterations)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetShrinkFactorsPerLevel(s.shrink_factors)
    reg.SetSmoothingSigmasPerLevel(s.smoothing_sigmas_vox)
    reg.SetInitialTransform(tx, inPlace=True)
    reg.Execute(f, m)
    return T_turn @ T_from_sitk_transform(tx), float(reg.GetMetricValue()), int(reg.GetOptimizerIteration())


# ---------------------------------------------------------------------------------------
# the project's method: global FFT translation search + robust symmetric chamfer


@dataclass(frozen=True)
class _Grid:
    """An axis-aligned 3D grid: index (k, j, i) array order, origin at voxel (0, 0, 0)."""

    origin: np.ndarray
    spacing: float
    shape: tuple[int, int, int]  # (nk, nj, ni)

    def index_of(self, pts: np.ndarray) -> np.ndarray:
        """(n, 3) physical -> (n, 3) continuous (k, j, i) indices."""
        return ((pts - self.origin) / self.spacing)[:, ::-1]


def _grid_from_points(pts: np.ndarray, spacing: float, margin: float) -> _Grid:
    lo = pts.min(axis=0) - margin
    hi = pts.max(axis=0) + margin
    n = np.ceil((hi - lo) / spacing).astype(int) + 1
    return _Grid(origin=lo, spacing=spacing, shape=(int(n[2]), int(n[1]), int(n[0])))


def _rasterise(grid: _Grid, pts: np.ndarray) -> np.ndarray:
    vol = np.zeros(grid.shape, dtype=bool)
    idx = np.rint(grid.index_of(pts)).astype(int)
    ok = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=1)
    idx = idx[ok]
    vol[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return vol


def _voxel_points(image: sitk.Image) -> np.ndarray:
    idx = np.argwhere(sitk.GetArrayViewFromImage(image) > 0)[:, ::-1].astype(float)
    return apply(image_T_physical_from_index(image), idx)


def _fov_points(image: sitk.Image, step_mm: float, fov_ji: np.ndarray | None = None) -> np.ndarray:
    """Points filling the image's field of view every ~step_mm, in physical mm.

    The field of view is the image's extent, or within it the (j, i) plane mask ``fov_ji``
    that every slice shares (a convex probe's fan swept along the sweep).
    """
    size = np.asarray(image.GetSize(), dtype=float)
    axes = [np.arange(0.0, n - 0.5, max(step_mm / sp, 1.0)) for n, sp in zip(size, image.GetSpacing())]
    ii, jj, kk = np.meshgrid(*axes, indexing="ij")
    idx = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
    if fov_ji is not None:
        idx = idx[fov_ji[np.rint(idx[:, 1]).astype(int), np.rint(idx[:, 0]).astype(int)]]
    return apply(image_T_physical_from_index(image), idx)


def _shrunk_fov_ji(h_us: sitk.Image, small: sitk.Image) -> np.ndarray | None:
    """H_US's fan mask on the (j, i) plane of its downsampled copy (a small pixel counts if wholly inside)."""
    if fan_of(h_us) is None:
        return None
    full = fov_mask_ji(h_us)
    cols, rows = small.GetSize()[:2]
    fi, fj = full.shape[1] // cols, full.shape[0] // rows
    return np.asarray(full[: rows * fj, : cols * fi].reshape(rows, fj, cols, fi).all(axis=(1, 3)))


def _distance_map(mask: np.ndarray, spacing_kji: tuple[float, float, float]) -> np.ndarray:
    """Unsigned distance (mm) to the nearest True voxel; SimpleITK's Maurer map is linear-time and threaded."""
    img = sitk.GetImageFromArray(mask.astype(np.uint8))
    img.SetSpacing(tuple(float(v) for v in spacing_kji[::-1]))
    d = sitk.SignedMaurerDistanceMap(img, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    return np.maximum(sitk.GetArrayFromImage(d), 0.0).astype(np.float32)


def _downsampled_mask(image: sitk.Image, target_mm: float) -> sitk.Image:
    """H_US at about ``target_mm`` in-plane (max-pooled, so thin vessels survive)."""
    sp = np.asarray(image.GetSpacing())
    f = [max(1, int(round(target_mm / v))) for v in sp]
    if all(v == 1 for v in f):
        return image
    return sitk.BinShrink(sitk.Cast(image > 0, sitk.sitkFloat32), f) > 0


class _Chamfer:
    """Robust symmetric chamfer cost between US vessel points and the CT vessels in the FOV.

    Forward: US vessel points should lie on CT vessel (distance map of H_CT). Reverse: the
    CT vessel points that fall inside the US field of view should lie on US vessel
    (distance map of H_US); without it, a partial view slides into the thick IVC.
    """

    def __init__(self, h_us: sitk.Image, h_ct: sitk.Image, s: RegistrationSettings, rng: np.random.Generator) -> None:
        self.cap = s.robust_mm
        self.symmetric = s.symmetric
        us_small = _downsampled_mask(h_us, s.spacing_mm)
        us_pts = _voxel_points(us_small)
        ct_pts = _voxel_points(h_ct)
        if len(us_pts) == 0 or len(ct_pts) == 0:
            raise ValueError("H_US and H_CT need vessel voxels to register")
        self.us_pts_all = us_pts
        self.us_pts = us_pts[rng.choice(len(us_pts), min(s.max_points, len(us_pts)), replace=False)]
        self.ct_pts_all = ct_pts
        self.ct_pts = ct_pts[rng.choice(len(ct_pts), min(2 * s.max_points, len(ct_pts)), replace=False)]
        sp = s.spacing_mm
        self.ct_grid = _grid_from_points(ct_pts, sp, 3 * self.cap)
        self.ct_dist = _distance_map(_rasterise(self.ct_grid, ct_pts), (sp, sp, sp))
        # US distance map on H_US's own (downsampled) grid, so the FOV test is a box test
        us_arr = sitk.GetArrayViewFromImage(us_small) > 0
        self.us_dist = _distance_map(us_arr, tuple(np.asarray(us_small.GetSpacing())[::-1]))
        self.us_index_from_phys = np.linalg.inv(image_T_physical_from_index(us_small))
        self.us_shape = np.asarray(us_arr.shape)
        self.fov_image = us_small
        self.fov_ji = _shrunk_fov_ji(h_us, us_small)  # None: the whole box is field of view

    def _sample(self, vol: np.ndarray, idx_kji: np.ndarray) -> np.ndarray:
        return ndi.map_coordinates(vol, idx_kji.T, order=1, mode="nearest", prefilter=False)

    def forward(self, T_ct_from_base: np.ndarray) -> np.ndarray:
        p = apply(T_ct_from_base, self.us_pts)
        return np.minimum(self._sample(self.ct_dist, self.ct_grid.index_of(p)), self.cap)

    def reverse(self, T_ct_from_base: np.ndarray) -> np.ndarray:
        q = apply(self.us_index_from_phys @ invert(T_ct_from_base), self.ct_pts)[:, ::-1]
        inside = np.all((q >= -0.5) & (q <= self.us_shape - 0.5), axis=1)
        if self.fov_ji is not None and np.any(inside):
            j, i = np.rint(q[inside, 1]).astype(int), np.rint(q[inside, 2]).astype(int)
            inside[inside] = self.fov_ji[np.clip(j, 0, self.fov_ji.shape[0] - 1), np.clip(i, 0, self.fov_ji.shape[1] - 1)]
        if not np.any(inside):
            return np.zeros(0)
        return np.minimum(self._sample(self.us_dist, q[inside]), self.cap)

    def cost(self, T_ct_from_base: np.ndarray) -> float:
        f = self.forward(T_ct_from_base)
        if not self.symmetric:
            return float(np.mean(f**2))
        r = self.reverse(T_ct_from_base)
        # an empty FOV must not look perfect: count missing reverse points as capped
        r_mean = float(np.mean(r**2)) if r.size else self.cap**2
        return float(np.mean(f**2)) + r_mean

    def near_fraction(self, T_ct_from_base: np.ndarray, tolerance_mm: float) -> float:
        """Fraction of (all) US vessel voxels within ``tolerance_mm`` of CT vessel."""
        p = apply(T_ct_from_base, self.us_pts_all)
        d = ndi.map_coordinates(self.ct_dist, self.ct_grid.index_of(p).T, order=1, mode="constant", cval=1e9, prefilter=False)
        return float(np.mean(d <= tolerance_mm))


def _params_to_T(x: np.ndarray, centre: np.ndarray, T0: np.ndarray) -> np.ndarray:
    """Small rigid update (rotvec rad, translation mm) about ``centre`` applied after T0."""
    R = matrix_from_rotvec(x[:3])
    dT = make_T(R, centre - R @ centre + x[3:])
    return dT @ T0


class _CtRaster:
    """H_CT rasterised once at the coarse spacing, with its spectrum cache per FFT shape."""

    def __init__(self, ct_pts: np.ndarray, spacing: float) -> None:
        self.grid = _grid_from_points(ct_pts, spacing, spacing)
        self.vol = _rasterise(self.grid, ct_pts).astype(np.float64)
        self._spectra: dict[tuple[int, ...], np.ndarray] = {}

    def spectrum(self, shape: tuple[int, ...]) -> np.ndarray:
        if shape not in self._spectra:
            self._spectra[shape] = scipy.fft.rfftn(self.vol, s=shape, workers=2)
        return self._spectra[shape]


def _global_translation(us_pts: np.ndarray, fov_pts: np.ndarray, ct: _CtRaster, R_ct_from_base: np.ndarray) -> tuple[np.ndarray, float]:
    """Translation t maximising the FOV Dice of R p + t (US) against CT, by FFT correlation.

    Dice(t) = 2 |U_t ∩ C| / (|U| + |FOV_t ∩ C|), with U the rotated US vessel points, FOV the
    rotated field of view and C the CT vessels, all rasterised at the coarse spacing.
    """
    spacing = ct.grid.spacing
    u = us_pts @ R_ct_from_base.T
    f = fov_pts @ R_ct_from_base.T
    g_u = _grid_from_points(f, spacing, spacing)
    U = _rasterise(g_u, u).astype(np.float64)
    F = _rasterise(g_u, f).astype(np.float64)
    C = ct.vol
    full = tuple(a + b - 1 for a, b in zip(C.shape, U.shape))
    shape = tuple(scipy.fft.next_fast_len(n, real=True) for n in full)
    Cs = ct.spectrum(shape)
    corr_u = scipy.fft.irfftn(Cs * scipy.fft.rfftn(U[::-1, ::-1, ::-1], s=shape, workers=2), s=shape, workers=2)
    corr_f = scipy.fft.irfftn(Cs * scipy.fft.rfftn(F[::-1, ::-1, ::-1], s=shape, workers=2), s=shape, workers=2)
    sl = tuple(slice(0, n) for n in full)
    corr_u, corr_f = np.rint(corr_u[sl]), np.rint(corr_f[sl])
    dice = 2.0 * corr_u / (U.sum() + np.maximum(corr_f, 0.0))
    k = np.unravel_index(int(np.argmax(dice)), dice.shape)
    # corr index k: U voxel v lands on C voxel v + k - (shape_U - 1)
    shift_vox = np.asarray(k) - (np.asarray(U.shape) - 1)
    t = ct.grid.origin + shift_vox[::-1] * spacing - g_u.origin
    return t, float(dice[k])


def _chamfer_register(
    h_us: sitk.Image,
    h_ct: sitk.Image,
    s: RegistrationSettings,
    R_prior: np.ndarray,
    g_us: np.ndarray,
    g_ct: np.ndarray,
    check: Callable[[], None] = lambda: None,
) -> tuple[np.ndarray, float, int, float, _Chamfer]:
    """Returns (T_ct_from_us, cost, evaluations, start yaw deg, the cost model)."""
    rng = np.random.default_rng(s.seed)
    cham = _Chamfer(h_us, h_ct, s, rng)
    starts: list[tuple[float, np.ndarray, float]] = []
    if s.global_search:
        fov = _fov_points(cham.fov_image, s.global_spacing_mm / 2.0, cham.fov_ji)
        ct_raster = _CtRaster(cham.ct_pts_all, s.global_spacing_mm)
    for yaw in s.yaw_starts_deg:
        check()
        R_ct_from_base = (rot_z(np.radians(yaw)) @ R_prior).T
        if s.global_search:
            t, dice = _global_translation(cham.us_pts_all, fov, ct_raster, R_ct_from_base)
            starts.append((-dice, make_T(R_ct_from_base, t), yaw))
        else:
            T0 = make_T(R_ct_from_base, g_ct - R_ct_from_base @ g_us)
            starts.append((cham.cost(T0), T0, yaw))
    starts.sort(key=lambda st: st[0])
    best: tuple[float, np.ndarray, int, float] | None = None
    n_eval = 0
    for _, T0, yaw in starts[: max(1, s.refine_starts)]:
        T = T0
        for cap in (2.0 * s.robust_mm, s.robust_mm):
            cham.cap = cap
            centre = apply(T, g_us)
            def cost(x: np.ndarray, centre: np.ndarray = centre, T: np.ndarray = T) -> float:
                check()  # a cancelled state stops within one cost evaluation
                return cham.cost(_params_to_T(x, centre, T))

            res = scipy.optimize.minimize(
                cost,
                np.zeros(6),
                method="Powell",
                options={"xtol": 1e-2, "ftol": 1e-5, "maxfev": s.max_evaluations},
            )
            T = _params_to_T(res.x, centre, T)
            n_eval += int(res.nfev)
        c = cham.cost(T)
        if best is None or c < best[0]:
            best = (c, T, n_eval, yaw)
    assert best is not None
    return best[1], best[0], best[2], best[3], cham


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
        best: tuple[float, np.ndarray, int, float] | None = None
        for yaw in s.yaw_starts_deg:
            check()
            R = rot_z(np.radians(yaw)) @ R_prior
            T_uc, value, iters = _intensity_register(ct_c, h_prime, s, R, g_ct)
            if best is None or value < best[0]:
                best = (value, T_uc, iters, yaw)
        assert best is not None
        metric_value, T_uc, iterations, yaw0 = best
    else:
        T_ct_from_base, metric_value, iterations, yaw0, cham = _chamfer_register(h_us, h_ct, s, R_prior, g_us, g_ct, check)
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
