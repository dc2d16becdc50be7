"""The twin's evaluation observer: scores a run against the truth, beside the states, never in them.

Registered as ``twin_truth`` in the entry-point group ``liverfsm.observers``; it takes part in
every run whose rig has a :class:`~liverfsm.drivers.base.Truth` (the sim, and a
hardware-in-the-loop run whose body is the twin's). What it adds to the run directory:

- summary.json ``registration``: the TRE (``tre_mm``), the error against where the calibrated
  probe sees the targets (``tre_probe_mm``), the calibration error, and for a vessel
  registration the overlap under the mapping the probe's images really obey (``at_truth``);
- summary.json ``targets``: per target its true position at the time the state turned to it,
  the estimate's errors, per frame the true distance of the image plane from the target
  (``true_plane_distance_mm``), the best of them and ``found`` (an image plane within
  :data:`FOUND_WITHIN_MM` of the target, the target in view: the paper's success criterion);
- summary.json ``retract``: the true tip and its clearance above the body (or the table);
- ``truth/<state>.npz`` for an Acquire state when the twin keeps acquisition masks (the
  segmentation experiment): the full-vessel and branching-point masks of each kept frame;
- a GridScan's shards: the truth label of each frame (``truth_labels``), for scoring auto-labels.

Each frame's truth is taken when the probe delivers it (the frame tap); a target's true
position is the truth of the moment the state turned to it (``TargetResult.started_s``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.base import Rig, Truth, UsFrame
from liverfsm.fan import FanGeometry
from liverfsm.geometry import apply, centroid_mm, invert
from liverfsm.observe import Observer, StateVisit
from liverfsm.states.acquire import Acquire
from liverfsm.states.grid_scan import GridScan
from liverfsm.states.image import TargetResult
from liverfsm.states.recording import liver_recording
from liverfsm.states.register import RegistrationReport
from liverfsm.states.safe_retract import RetractReport
from liverfsm.vision.metrics import OverlapMetrics

FOUND_WITHIN_MM = 0.5
BRANCH_RADIUS_MM = 25.0  # as the training data's branching-point masks (dataset.CollectParams)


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
    best_plane_distance_mm: float | None = None
    found: bool | None = Field(None, description=f"an image plane within {FOUND_WITHIN_MM} mm of the target, target in view")


class ScoredRetract(RetractReport):
    """The retract's report with where the tip truly ended."""

    true_tip_mm: list[float] | None = None
    clearance_mm: float | None = Field(None, description="true tip above the body under it (the table off the body)")


class _FrameSeen:
    """The truth at one delivered frame: the probe's true pose, the mission time, the frame's geometry."""

    __slots__ = ("T_true", "now_s", "shape", "spacing_mm", "fan")

    def __init__(self, T_true: np.ndarray, now_s: float, frame: UsFrame) -> None:
        self.T_true = T_true
        self.now_s = now_s
        self.shape = frame.image.shape
        self.spacing_mm = frame.spacing_mm
        self.fan = frame.fan


class TruthObserver(Observer):
    """Adds the twin's truth to what the states report (see the module's docstring)."""

    wants_frames = True

    def __init__(self, truth: Truth) -> None:
        self.truth = truth
        self._plugin: type | None = None
        self._frames: dict[float, _FrameSeen] = {}
        self._masks: dict[float, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._labels: dict[float, np.ndarray] = {}

    @classmethod
    def attach(cls, resources: Any) -> "TruthObserver | None":
        if isinstance(resources, Rig) and resources.truth is not None:
            return cls(resources.truth)
        return None

    # -- hooks ------------------------------------------------------------------------------
    def state_entered(self, ctx: Context, visit: StateVisit) -> None:
        self._plugin = visit.plugin
        self._frames, self._masks, self._labels = {}, {}, {}

    def frame(self, ctx: Context, frame: Any) -> None:
        self._frames[frame.t_s] = _FrameSeen(self.truth.true_probe_pose(), ctx.clock.now(), frame)
        if self._is(Acquire) and self.truth.label_acquisitions:
            self._masks.setdefault(frame.t_s, []).append(self.truth.hv_masks(BRANCH_RADIUS_MM))
        if self._is(GridScan):
            self._labels[frame.t_s] = self.truth.label_image()

    def report(self, ctx: Context, key: str, section: Any) -> Any:
        if key == "registration" and isinstance(section, RegistrationReport):
            return self._score_registration(ctx, section)
        if key == "targets" and isinstance(section, list) and all(isinstance(t, TargetResult) for t in section):
            return self._score_targets(ctx, section)
        if key == "retract" and isinstance(section, RetractReport) and section.arm_reachable:
            return self._score_retract(section)
        return section

    def state_exited(self, ctx: Context, visit: StateVisit) -> None:
        if self._is(Acquire) and self.truth.label_acquisitions and "acquisition" in ctx and ctx.recorder is not None:
            self._write_acquisition_masks(ctx.recorder.run_dir / "truth" / f"{visit.name}.npz", ctx.get("acquisition").frame_t_s)
        if self._is(GridScan) and "grid_dataset" in ctx:
            from liverfsm.vision.rig_dataset import add_truth_labels

            add_truth_labels(ctx.get("grid_dataset"), self._labels)
        self._plugin = None
        self._frames, self._masks, self._labels = {}, {}, {}

    def _is(self, plugin: type) -> bool:
        return self._plugin is not None and issubclass(self._plugin, plugin)

    # -- scoring ----------------------------------------------------------------------------
    def _score_registration(self, ctx: Context, report: RegistrationReport) -> ScoredRegistration:
        from liverfsm.vision.register import RegistrationResult, best_settings, overlap_under, paper_settings
        from liverfsm.vision.volume import hv_volume_from_labels

        scored = ScoredRegistration(**dict(report))
        result = ctx.get("registration", None)
        if isinstance(result, RegistrationResult) and "h_us" in ctx and "hv_label" in ctx:
            # the ceiling: the overlap under the mapping the probe's images really obey (Register's crops)
            settings = paper_settings() if report.method == paper_settings().method else best_settings()
            h_us = ctx.get("h_us")
            T_seen = self.truth.T_seen_from_true(centroid_mm(h_us)) @ self.truth.T_base_from_ct
            scored.at_truth = overlap_under(h_us, hv_volume_from_labels(ctx.get("hv_label")), T_seen, settings)
        if result is not None and "targets" in ctx:
            targets = np.asarray(ctx.get("targets"), dtype=float)
            estimates = apply(result.T(), targets)
            true_mm = self.truth.ct_to_base(targets)
            scored.tre_mm = error_stats(np.linalg.norm(estimates - true_mm, axis=1))
            seen = self.truth.seen_by_probe(true_mm)  # the registration's own error: the probe's calibration error left out
            scored.tre_probe_mm = error_stats(np.linalg.norm(estimates - seen, axis=1))
            scored.calibration_error_mm = error_stats(np.linalg.norm(seen - true_mm, axis=1))
            liver_recording(ctx).true_targets(true_mm)
        return scored

    def _score_targets(self, ctx: Context, targets: list[TargetResult]) -> list[ScoredTarget]:
        scored = [self._score_target(t) for t in targets]
        if scored:
            ctx.log(f"targets found within {FOUND_WITHIN_MM} mm: {sum(bool(t.found) for t in scored)} of {len(scored)}")
        return scored

    def _score_target(self, target: TargetResult) -> ScoredTarget:
        """One target against its true position when the state turned to it, each image against its
        true plane; the probe's view of the target as the state left it (after its last image)."""
        truth_mm = np.asarray(self.truth.ct_to_base(np.asarray(target.ct_mm)[None], at_s=target.started_s))[0]
        r, g_hat = np.asarray(target.estimate_mm), np.asarray(target.g_hat_mm)
        frames = [self._frames[t_s] for t_s in target.frame_t_s]
        seen = self.truth.seen_by_probe(truth_mm[None], at_s=frames[-1].now_s if frames else target.started_s)[0]
        distances, found = [], False
        for f in frames:
            d, inside = plane_distance_mm(f.T_true, truth_mm, f.shape, f.spacing_mm, f.fan)
            distances.append(d)
            found = found or (d <= FOUND_WITHIN_MM and inside)
        return ScoredTarget(
            **dict(target),
            truth_mm=truth_mm.tolist(),
            error_mm=float(np.linalg.norm(r - truth_mm)),
            plane_error_mm=float(abs(r[0] - truth_mm[0])),
            registration_error_mm=float(np.linalg.norm(g_hat - truth_mm)),
            registration_error_probe_mm=float(np.linalg.norm(g_hat - seen)),
            true_plane_distance_mm=distances,
            best_plane_distance_mm=min(distances) if distances else None,
            found=found,
        )

    def _score_retract(self, report: RetractReport) -> ScoredRetract:
        x, y, z = (float(v) for v in self.truth.true_probe_pose()[:3, 3])
        top = self.truth.surface_z_mm(x, y)
        ground = top if np.isfinite(top) else self.truth.table_z_mm
        return ScoredRetract(**dict(report), true_tip_mm=[round(x, 3), round(y, 3), round(z, 3)], clearance_mm=round(z - ground, 3))

    # -- per-frame truth files --------------------------------------------------------------
    def _write_acquisition_masks(self, path: Path, kept_t_s: list[float]) -> None:
        """The masks of each kept frame, in the acquisition's order (its frames' capture times)."""
        full, branch = [], []
        for t_s in kept_t_s:
            taken = self._masks.get(t_s)
            if not taken:
                raise RuntimeError(f"matched {len(full)} of {len(kept_t_s)} acquired frames to their masks")
            f, b = taken.pop(0)
            full.append(f)
            branch.append(b)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, full=np.stack(full), branch=np.stack(branch), t_s=np.asarray(kept_t_s, dtype=float))
