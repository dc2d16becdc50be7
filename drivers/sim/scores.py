"""What the twin's truth observer adds to a run's summary: the scored sections, and how they are scored.

The models extend the states' own reports (``RegistrationReport``, ``TargetResult``,
``RetractReport``, ``AutoLabelSummary``) with the errors against the truth; the evaluation reads summary.json back
as these models. The scoring functions take a :class:`~liverfsm.drivers.base.Truth` and what
the observer saw (:class:`FrameTruth` per delivered frame); the observer itself is
:mod:`liverfsm.drivers.sim.truth_observer`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.drivers.base import Truth
from liverfsm.fan import FanGeometry
from liverfsm.geometry import apply, centroid_mm, invert
from liverfsm.states.auto_label import AutoLabelSummary
from liverfsm.states.image import TargetResult
from liverfsm.states.register import RegistrationReport
from liverfsm.states.safe_retract import RetractReport
from liverfsm.vision.metrics import OverlapMetrics

FOUND_WITHIN_MM = 0.5


def plane_distance_mm(
    T_base_from_probe: np.ndarray, point: np.ndarray, shape: tuple[int, int], spacing: tuple[float, float], fan: FanGeometry | None = None
) -> tuple[float, bool]:
    """Distance from ``point`` to the image plane, and whether it projects inside the image (and its fan)."""
    p = apply(invert(T_base_from_probe), point)  # probe frame: x = plane normal, y lateral, z depth
    rows, cols = shape
    half_width = cols * spacing[1] / 2.0
    inside = abs(p[1]) <= half_width and 0.0 <= p[2] <= rows * spacing[0]
    if fan is not None:
        inside = inside and bool(fan.contains_probe_yz(p[1], p[2]))
    return abs(float(p[0])), bool(inside)


class ErrorStats(BaseModel):
    median: float
    p90: float
    max: float
    per_target: list[float]


def error_stats(errors: np.ndarray) -> ErrorStats:
    return ErrorStats(median=float(np.median(errors)), p90=float(np.percentile(errors, 90)), max=float(errors.max()), per_target=errors.tolist())


class ScoredRegistration(RegistrationReport):
    """A registration's report with its errors against the twin's truth."""

    at_truth: OverlapMetrics | None = Field(None, description="overlap under the mapping the probe's images obey: the ceiling")
    tre_mm: ErrorStats | None = None
    tre_probe_mm: ErrorStats | None = Field(None, description="against where the calibrated probe sees the targets (the registration's own error)")
    calibration_error_mm: ErrorStats | None = Field(None, description="the TRE of a perfect registration")


class ScoredTarget(TargetResult):
    """A target's result with its errors against the twin's truth."""

    truth_mm: list[float] | None = None
    error_mm: float | None = None
    plane_error_mm: float | None = Field(None, description="|r_x - p_x|")
    registration_error_mm: float | None = Field(None, description="|g_hat - p| (the registration alone)")
    registration_error_probe_mm: float | None = Field(
        None, description="|g_hat - p as the calibrated probe sees it|: without the probe's calibration error, which imaging cancels"
    )
    true_plane_distance_mm: list[float] = Field(default_factory=list, description="per image (frame_t_s order): its true plane's distance from the target")
    true_in_view: list[bool] = Field(default_factory=list, description="per image (frame_t_s order): the target projects inside the image and its fan")
    best_plane_distance_mm: float | None = None
    found: bool | None = Field(None, description=f"an image plane within {FOUND_WITHIN_MM} mm of the target, target in view")


class ScoredAutoLabels(AutoLabelSummary):
    """AutoLabel's summary with its labels' pooled full-vessel overlap with the twin's truth."""

    truth: OverlapMetrics | None = Field(None, description="pooled full-vessel overlap of the auto-labels with the truth labels of the frames")


class ScoredRetract(RetractReport):
    """The retract's report with where the tip truly ended."""

    true_tip_mm: list[float] | None = None
    clearance_mm: float | None = Field(None, description="true tip above the body under it (the table off the body)")


@dataclass(frozen=True, slots=True)
class FrameTruth:
    """The truth at one delivered frame: the probe's true pose, the mission time, the frame's geometry."""

    T_true: np.ndarray
    now_s: float
    shape: tuple[int, int]
    spacing_mm: tuple[float, float]
    fan: FanGeometry | None


def score_registration(truth: Truth, report: RegistrationReport, result: Any, targets_ct: np.ndarray | None, h_us: Any = None, hv_label: Any = None) -> ScoredRegistration:
    """The TRE of ``result`` (anything with ``T()``) at the targets, against the truth and against
    where the calibrated probe sees them; with ``h_us`` and ``hv_label`` (a vessel registration)
    the overlap under the mapping the probe's images really obey, with Register's crops."""
    from liverfsm.vision.register import best_settings, overlap_under, paper_settings
    from liverfsm.vision.volume import hv_volume_from_labels

    scored = ScoredRegistration(**dict(report))
    if h_us is not None and hv_label is not None:
        settings = paper_settings() if report.method == paper_settings().method else best_settings()
        T_seen = truth.T_seen_from_true(centroid_mm(h_us)) @ truth.T_base_from_ct
        scored.at_truth = overlap_under(h_us, hv_volume_from_labels(hv_label), T_seen, settings)
    if result is not None and targets_ct is not None:
        estimates = apply(result.T(), targets_ct)
        true_mm = truth.ct_to_base(targets_ct)
        scored.tre_mm = error_stats(np.linalg.norm(estimates - true_mm, axis=1))
        seen = truth.seen_by_probe(true_mm)  # the registration's own error: the probe's calibration error left out
        scored.tre_probe_mm = error_stats(np.linalg.norm(estimates - seen, axis=1))
        scored.calibration_error_mm = error_stats(np.linalg.norm(seen - true_mm, axis=1))
    return scored


def score_target(truth: Truth, target: TargetResult, frames: list[FrameTruth]) -> ScoredTarget:
    """One target against its true position when the state turned to it, each image (``frames``,
    in ``target.frame_t_s`` order) against its true plane; the probe's view of the target as the
    state left it (after its last image)."""
    truth_mm = np.asarray(truth.ct_to_base(np.asarray(target.ct_mm)[None], at_s=target.started_s))[0]
    r, g_hat = np.asarray(target.estimate_mm), np.asarray(target.g_hat_mm)
    seen = truth.seen_by_probe(truth_mm[None], at_s=frames[-1].now_s if frames else target.started_s)[0]
    distances, in_view = [], []
    for f in frames:
        d, inside = plane_distance_mm(f.T_true, truth_mm, f.shape, f.spacing_mm, f.fan)
        distances.append(d)
        in_view.append(inside)
    found = any(d <= FOUND_WITHIN_MM and inside for d, inside in zip(distances, in_view))
    return ScoredTarget(
        **dict(target),
        truth_mm=truth_mm.tolist(),
        error_mm=float(np.linalg.norm(r - truth_mm)),
        plane_error_mm=float(abs(r[0] - truth_mm[0])),
        registration_error_mm=float(np.linalg.norm(g_hat - truth_mm)),
        registration_error_probe_mm=float(np.linalg.norm(g_hat - seen)),
        true_plane_distance_mm=distances,
        true_in_view=in_view,
        best_plane_distance_mm=min(distances) if distances else None,
        found=found,
    )


def score_auto_labels(report: AutoLabelSummary, dataset_dir: Any) -> ScoredAutoLabels:
    """The auto-labels in the grid dataset's shards against the truth labels the observer stored
    beside them (pooled full-vessel overlap); no truth labels, no overlap."""
    from liverfsm.vision.dataset import HV_LABELS, read_manifest
    from liverfsm.vision.metrics import overlap_metrics
    from liverfsm.vision.rig_dataset import load_shard

    pred, truth = [], []
    for shard in read_manifest(dataset_dir).shards:
        arrays = load_shard(dataset_dir, shard)
        if "truth_labels" in arrays:
            pred.append(arrays["full"])
            truth.append(np.isin(arrays["truth_labels"], HV_LABELS))
    overlap = overlap_metrics(np.concatenate(pred), np.concatenate(truth)) if pred else None
    return ScoredAutoLabels(**dict(report), truth=overlap)


def score_retract(truth: Truth, report: RetractReport) -> ScoredRetract:
    """Where the tip truly ended and its clearance above the body under it (the table off the body)."""
    x, y, z = (float(v) for v in truth.true_probe_pose()[:3, 3])
    top = truth.surface_z_mm(x, y)
    ground = top if np.isfinite(top) else truth.table_z_mm
    return ScoredRetract(**dict(report), true_tip_mm=[round(x, 3), round(y, 3), round(z, 3)], clearance_mm=round(z - ground, 3))
