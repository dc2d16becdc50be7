"""The paper's MI_OPT (Algorithm 4 line 9) and its intensity variants: SimpleITK rigid registration.

Determinism: ITK 5.4's Mattes mutual information, the paper's metric, merges its threads'
joint-PDF derivative buffers into shared storage in the order the threads take a mutex, so
with more than one thread the transform differs in its last digits from run to run (an open
ITK pull request, #6622, orders the merge; measured here: the evaluation's paper target errors
differing by 1e-8 to 1.3e-7 mm between two runs of one seed). A fixed count above one would
still tie the numbers to that count. ``ImageRegistrationMethod.SetNumberOfThreads(1)`` alone
leaves it irreproducible (measured): the metric's own threader takes ITK's global default when
the registration builds it. So the registration runs inside :func:`itk_global_threads`
(``RegistrationSettings.itk_threads``, 1 by default), which sets that default and restores it.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Callable, Iterator

import numpy as np
import SimpleITK as sitk

from liverfsm.geometry import T_from_sitk_transform, make_T, rot_z
from liverfsm.vision.register_settings import RegistrationSettings


# ITK's default thread count is one per process: concurrent users of itk_global_threads take turns,
# so each restores what it found (an RLock: a registration inside another's context does not block)
_ITK_THREADS_LOCK = threading.RLock()


@contextmanager
def itk_global_threads(threads: int | None) -> Iterator[None]:
    """ITK's global default number of threads set to ``threads`` inside the block, restored after it
    (None: left as it is). Other ITK work in the process during the block also gets that many threads."""
    if threads is None:
        yield
        return
    with _ITK_THREADS_LOCK:
        before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(threads)
        try:
            yield
        finally:
            sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(before)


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


def intensity_register(fixed: sitk.Image, moving: sitk.Image, s: RegistrationSettings, R_start: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, float, int]:
    """SimpleITK rigid registration of fixed (CT) and moving (H'); returns (uT_c, metric, iterations).

    A start rotation R_start (the orientation prior, yawed) is folded into the moving image's
    geometry rather than into the Euler angles: a 90-degree axis permutation sits in Euler3D's
    gimbal lock, so the optimiser starts from the identity in the turned coordinates.
    Runs on ``s.itk_threads`` ITK threads (1: bit-identical run to run; see the module's docstring).
    """
    with itk_global_threads(s.itk_threads):
        return _intensity_register(fixed, moving, s, R_start, centre)


def _intensity_register(fixed: sitk.Image, moving: sitk.Image, s: RegistrationSettings, R_start: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, float, int]:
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


def intensity_register_starts(
    fixed: sitk.Image, moving: sitk.Image, s: RegistrationSettings, R_prior: np.ndarray, centre: np.ndarray, check: Callable[[], None]
) -> tuple[np.ndarray, float, int, float]:
    """:func:`intensity_register` from every yaw start about base z; the lowest metric's (uT_c, metric, iterations, yaw deg)."""
    best: tuple[np.ndarray, float, int, float] | None = None
    for yaw in s.yaw_starts_deg:
        check()
        T_uc, value, iters = intensity_register(fixed, moving, s, rot_z(np.radians(yaw)) @ R_prior, centre)
        if best is None or value < best[1]:
            best = (T_uc, value, iters, yaw)
    assert best is not None
    return best
