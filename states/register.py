"""Register: map CT to the robot base by registering H_US to the CT's HV annotation
(paper Algorithm 4).

``method: paper`` is the authors' published registration (Mattes MI on binary volumes, 30
gradient steps, centroid start); ``method: best`` (the default) is the project's, chosen by
measurement in benchmarks/register.py. A quality check (the fraction of US vessel voxels that
land on CT vessel) routes a poor fit to ``poor_fit``; on a retry the next attempt starts from
other yaw angles. The CT's nominal orientation on the table is a declared param, not a
hard-coded axis flip. The CT's skin mapped by the result (``ct_skin``) joins the camera's
body surface for the moves after it.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import SimpleITK as sitk
from pydantic import Field

from liverfsm.context import Context
from liverfsm.geometry import apply, centroid_mm
from liverfsm.plugin import State, StateParams
from liverfsm.states.body_surface import DEFAULT_CELL_MM, SkinParams, ct_skin_surface
from liverfsm.states.recording import liver_recording
from liverfsm.vision.metrics import OverlapMetrics
from liverfsm.vision.register import RegistrationResult, RegistrationSettings, best_settings, overlap_under, paper_settings, register
from liverfsm.vision.volume import hv_volume_from_labels

# Patient supine with the feet towards +x: CT L -> base +y, P -> base -z, S -> base -x.
SUPINE_FEET_PLUS_X = ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0))


class RegisterParams(StateParams):
    method: Literal["best", "paper"] = Field("best", description="best: the project's measured winner; paper: the authors' settings")
    min_quality: float = Field(0.5, ge=0, le=1, description="fraction of US vessel voxels on CT vessel below which the fit is poor")
    R_base_from_ct: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] = Field(
        SUPINE_FEET_PLUS_X, description="nominal CT orientation on the table (rows of the 3x3 rotation)"
    )
    retry_yaw_offset_deg: float = Field(2.5, ge=0, le=45, description="each retry shifts the yaw starts by this much")
    skin: SkinParams = Field(default_factory=SkinParams, description="the CT skin mapped into the base frame for the moves between points")
    surface_cell_mm: float = Field(DEFAULT_CELL_MM, gt=0.5, le=50, description="cell of that map (as Contact's, so they combine)")


class Register(State[RegisterParams]):
    """Algorithm 4: resample and crop, centroid translation, rigid registration, composition."""

    outcomes = ("done", "poor_fit")
    reads = ("h_us", "hv_label", "ct")
    writes = ("T_base_from_ct", "registration", "ct_skin")
    description = "register H_US to the CT's HV annotation: T_base_from_ct (Algorithm 4)"

    def run(self, ctx: Context) -> str:
        p: RegisterParams = self.params
        rec = liver_recording(ctx)
        settings = best_settings() if p.method == "best" else paper_settings()
        if ctx.attempt > 1 and p.method == "best":
            shift = p.retry_yaw_offset_deg * (ctx.attempt - 1)
            settings = settings.model_copy(update={"yaw_starts_deg": [y + shift for y in settings.yaw_starts_deg], "seed": ctx.attempt})
        ctx.check()
        hv = hv_volume_from_labels(ctx.get("hv_label"))
        result: RegistrationResult = register(
            ctx.get("h_us"), hv, settings, R_base_from_ct_prior=np.asarray(p.R_base_from_ct), check=ctx.check
        )
        ctx.clock.account(result.wall_time_s)  # the patient waits for the computation too
        ctx.check()
        ctx.set("registration", result)
        ctx.log(
            f"registration ({result.method}): Dice {result.before.dice:.2f} -> {result.after.dice:.2f}, "
            f"quality {result.quality:.2f}, {result.wall_time_s:.1f} s"
        )
        section = report_registration(ctx, result, result.method, at_truth=_overlap_at_truth(ctx, hv, settings))
        targets = np.asarray(ctx.get("targets"), dtype=float) if "targets" in ctx else None
        rec.registration(result, hv, np.asarray(p.R_base_from_ct), targets, getattr(ctx.resources, "truth", None), section)
        if result.quality < p.min_quality:
            ctx.log(f"poor fit: quality {result.quality:.2f} < {p.min_quality}", level="WARN")
            return "poor_fit"
        ctx.set("T_base_from_ct", result.T())
        ctx.set("ct_skin", ct_skin_surface(ctx.get("ct"), result.T(), p.skin, p.surface_cell_mm))
        return "done"


def _overlap_at_truth(ctx: Context, hv: sitk.Image, settings: RegistrationSettings) -> OverlapMetrics | None:
    """On the twin: the overlap under the mapping the probe's images really obey (the Dice ceiling)."""
    truth = getattr(ctx.resources, "truth", None)
    if truth is None or not hasattr(truth, "T_seen_from_true"):
        return None
    h_us = ctx.get("h_us")
    T_seen = truth.T_seen_from_true(centroid_mm(h_us)) @ truth.T_base_from_ct
    return overlap_under(h_us, hv, T_seen, settings)


def report_registration(ctx: Context, result: Any, method: str, at_truth: OverlapMetrics | None = None, **extra: float) -> dict[str, Any]:
    """summary.json's ``registration`` (returned too): the paper's before/after overlap, and on the sim the TRE.

    ``result`` is any registration result with ``before``, ``after``, ``quality``,
    ``wall_time_s``, ``start_yaw_deg`` and ``T()`` (the vessel and the surface registrations).
    """
    section: dict[str, Any] = {
        "method": method,
        "attempt": ctx.attempt,
        "before": result.before.model_dump(),
        "after": result.after.model_dump(),
        "quality": result.quality,
        "wall_time_s": result.wall_time_s,
        "start_yaw_deg": result.start_yaw_deg,
        **extra,
    }
    if at_truth is not None:
        section["at_truth"] = at_truth.model_dump()
    truth = getattr(ctx.resources, "truth", None)
    if truth is not None and "targets" in ctx:
        targets = np.asarray(ctx.get("targets"), dtype=float)
        estimates = apply(result.T(), targets)
        true_mm = truth.ct_to_base(targets)
        section["tre_mm"] = _error_stats(np.linalg.norm(estimates - true_mm, axis=1))
        seen_by_probe = getattr(truth, "seen_by_probe", None)
        if seen_by_probe is not None:  # the registration's own error: the probe's calibration error left out
            seen = seen_by_probe(true_mm)
            section["tre_probe_mm"] = _error_stats(np.linalg.norm(estimates - seen, axis=1))
            section["calibration_error_mm"] = _error_stats(np.linalg.norm(seen - true_mm, axis=1))  # the TRE of a perfect registration
    if ctx.recorder is not None:
        ctx.recorder.set_section("registration", section)
    return section


def _error_stats(errors: np.ndarray) -> dict[str, Any]:
    return {
        "median": float(np.median(errors)),
        "p90": float(np.percentile(errors, 90)),
        "max": float(errors.max()),
        "per_target": errors.tolist(),
    }
