"""Every choice of the registration (paper Algorithm 4), so the paper's and ours are two values of one model.

``paper_settings()`` is the authors' registration; ``best_settings()`` the project's, chosen by
measurement (benchmarks/register.py, benchmarks/register_peer.py).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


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
    itk_threads: int | None = Field(
        1,
        ge=1,
        le=256,
        description="ITK threads of the intensity registration. 1: the same transform, bit for bit, on every run and machine "
        "(ITK 5.4's Mattes MI merges its threads' sums in the order they finish); None: ITK's default (every core), faster "
        "where many cores are free, its results differing in the last digits run to run (up to ~1e-7 mm measured)",
    )
    shrink_factors: list[int] = [1]
    smoothing_sigmas_vox: list[float] = [0.0]
    # shared by both methods
    yaw_starts_deg: list[float] = Field([0.0], description="starts about base z (phantom yaw on the table)")
    global_search: bool = Field(False, description="FFT search over all translations at each yaw start")
    global_spacing_mm: float = 2.0
    max_points: int = Field(2000, description="vessel points used by the chamfer refinement")
    refine_starts: int = Field(2, ge=1, description="best coarse starts that get the chamfer refinement")
    optimizer: Literal["powell", "gauss_newton"] = Field("powell", description="chamfer refinement: derivative-free Powell or Gauss-Newton on the distance maps' gradients")
    focus_margin_mm: float | None = Field(
        25.0, gt=0, description="the CT distance map covers the US vessels at the refined starts, plus this (None: the whole CT)"
    )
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
        # on the 10 bench acquisitions of an evaluation (TRE at the trial's grid targets against
        # the twin's truth, one core): Powell 4.1-6.2 s CPU per registration, Gauss-Newton
        # 1.1-1.5 s, medians of the per-trial median TRE within 0.1 mm of each other
        optimizer="gauss_newton",
    )
