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
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.plugin import State, StateParams
from liverfsm.states.body_surface import DEFAULT_CELL_MM, SkinParams, ct_skin_surface
from liverfsm.states.recording import liver_recording
from liverfsm.vision.metrics import OverlapMetrics
from liverfsm.vision.register import RegistrationResult, best_settings, paper_settings, register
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


class Register(State):
    """Algorithm 4: resample and crop, centroid translation, rigid registration, composition."""

    Params = RegisterParams
    outcomes = ("done", "poor_fit")
    reads = ("h_us", "hv_label", "ct")
    writes = ("T_base_from_ct", "registration", "ct_skin")
    description = "register H_US to the CT's HV annotation: T_base_from_ct (Algorithm 4)"

    def run(self, ctx: Context) -> str:
        p: RegisterParams = self.params  # type: ignore[assignment]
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
        report = ctx.report("registration", registration_report(ctx, result))
        targets = np.asarray(ctx.get("targets"), dtype=float) if "targets" in ctx else None
        rec.registration(result, hv, np.asarray(p.R_base_from_ct), targets, report)
        if result.quality < p.min_quality:
            ctx.log(f"poor fit: quality {result.quality:.2f} < {p.min_quality}", level="WARN")
            return "poor_fit"
        ctx.set("T_base_from_ct", result.T())
        ctx.set("ct_skin", ct_skin_surface(ctx.get("ct"), result.T(), p.skin, p.surface_cell_mm))
        return "done"


class RegistrationReport(BaseModel):
    """summary.json's ``registration``: the paper's before/after overlap of one registration.

    Written by Register and SurfaceRegister; on the twin the run's observer extends it with the
    errors against the truth (:class:`liverfsm.drivers.sim.scores.ScoredRegistration`).
    """

    method: str = Field(description="the registration's method (its metric, or 'surface')")
    attempt: int = Field(description="the state's attempt that made it (1: the first)")
    before: OverlapMetrics
    after: OverlapMetrics
    quality: float
    wall_time_s: float
    start_yaw_deg: float
    rms_mm: float | None = Field(None, description="surface registration: the ICP's RMS distance")


def registration_report(ctx: Context, result: Any, method: str | None = None, rms_mm: float | None = None) -> RegistrationReport:
    """The report of ``result``: any registration result with ``before``, ``after``, ``quality``,
    ``wall_time_s``, ``start_yaw_deg`` and ``method`` (the vessel and the surface registrations)."""
    return RegistrationReport(
        method=method or result.method,
        attempt=ctx.attempt,
        before=result.before,
        after=result.after,
        quality=result.quality,
        wall_time_s=result.wall_time_s,
        start_yaw_deg=result.start_yaw_deg,
        rms_mm=rms_mm,
    )
