"""SlipCheck: before imaging, look at the confluence again and follow the phantom if it slipped.

Not in the paper (issue 15 point 2). Between Register and Image the probe presses and slides
for a minute or more, and a gel phantom on a table can slide under it: every target is then
imaged where the phantom was, not where it is. The confluence is the one landmark whose look
the mission knows from the body itself: Acquire swept it and stacked its full-vessel masks
into H_US, in the base frame. SlipCheck sweeps a short stretch through p_branch again
(``n_waypoints`` stops on the line y = p_branch y, from the end nearer the probe), segments each frame and matches the sweep
against H_US resampled on the probe's planes at every candidate offset along x
(:func:`liverfsm.vision.sweep_match.sweep_offset`, as SliceMatch matches against the CT). A
frame at x that looks like H_US's plane at x + d means the anatomy moved by -d along x; the
sweep's shared in-plane shift is its move across (its lateral part; the depth part is the
press, not a slip). A move along x counts only where the score curve is a peak
(:func:`liverfsm.states.slice_match.accept_offset`, SliceMatch's gate), a lateral one where
the sweep matches H_US at all (``min_score``); a move of at least ``min_move_mm`` is applied to
T_base_from_ct and to every target's g_hat and r, smaller ones are left alone. The summary's
``slip_check`` section says what was measured and whether it was applied.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.geometry import T_probe_from_image, make_T
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import BodyMoves, MotionParams, probe_position
from liverfsm.states.slice_match import OffsetEvidence, TargetEstimate, accept_offset, offset_evidence, shoot_waypoint, sweep_planes
from liverfsm.vision.segment import make_segmenter
from liverfsm.vision.sweep_match import sweep_offset


class SlipCheckParams(StateParams):
    enabled: bool = Field(True, description="False: pass the estimates through unchanged (the paper had no such check)")
    length_mm: float = Field(12.0, gt=0, le=40, description="length of the sweep through p_branch")
    n_waypoints: int = Field(7, ge=2, le=41, description="stops over length_mm (7 over 12 mm: 2 mm apart)")
    max_offset_mm: float = Field(6.0, gt=0, le=20, description="largest slip along x looked for")
    max_shift_mm: float = Field(6.0, gt=0, le=20, description="largest slip across (the sweep's in-plane shift) looked for")
    min_move_mm: float = Field(1.0, ge=0, le=10, description="a measured move smaller than this is noise: nothing is changed")
    min_score: float = Field(0.3, ge=0, le=1, description="below this best score the sweep does not show what Acquire saw: nothing is changed")
    min_gain: float = Field(0.02, ge=0, le=1, description="along x: the best offset must score this much above offset 0 (SliceMatch's gate)")
    min_gain_per_mm: float = Field(0.005, ge=0, le=1, description="along x: and this much per mm of the offset")
    min_peak_drop: float = Field(0.25, ge=0, le=1, description="along x: and fall by this fraction of the gain within peak_side_mm on both sides")
    peak_side_mm: float = Field(2.0, gt=0, le=10)
    segmenter: Literal["unet", "classical"] = Field("unet")
    motion: MotionParams = Field(default_factory=MotionParams)


class SlipCheckReport(BaseModel):
    """What the re-check of the confluence measured (mm, base frame)."""

    measured_x_mm: float = Field(description="the phantom's move along x the sweep's best offset says (-offset)")
    measured_y_mm: float = Field(description="its move along y the sweep's in-plane shift says")
    best_score: float
    evidence: OffsetEvidence
    x_accepted: bool = Field(description="the offset passed the gate (a peak, clear of offset 0 and of the search's edge)")
    applied_mm: list[float] = Field(description="the translation applied to T_base_from_ct and the estimates ([0, 0, 0]: none)")
    sweep_x_mm: list[float]
    scores: list[float]
    offsets_mm: list[float]


class SlipCheck(State[SlipCheckParams]):
    """Re-sweep the confluence, match it against H_US, shift the registration by the phantom's slip."""

    requires = ("rig",)
    outcomes = ("done",)
    reads = ("p_branch", "h_us", "T_base_from_ct", "target_estimates", "body_surface", "ct_skin")
    writes = ("T_base_from_ct", "target_estimates", "slip_check")
    description = "re-check the confluence against Acquire's H_US before imaging; follow a slipped phantom"

    def run(self, ctx: Context) -> str:
        p: SlipCheckParams = self.params
        if not p.enabled:
            return "done"
        rig = ctx.require(Rig)
        p_branch = np.asarray(ctx.get("p_branch"), dtype=float)
        segmenter = make_segmenter(p.segmenter, "full")
        moves = BodyMoves(ctx, p.motion)
        xs = p_branch[0] + np.linspace(-p.length_mm / 2, p.length_mm / 2, p.n_waypoints)
        # from the end nearer the probe (SliceMatch leaves it at its last sweep's end, often past
        # max_slide_mm from the far end: a lift and a press, ~9 s); matched in increasing x
        order = range(len(xs)) if abs(probe_position(rig)[0] - xs[0]) <= abs(probe_position(rig)[0] - xs[-1]) else range(len(xs) - 1, -1, -1)
        shot: dict[int, tuple[Any, np.ndarray]] = {}
        for i in order:
            shot[i] = shoot_waypoint(ctx, moves, segmenter, float(xs[i]), float(p_branch[1]), p.motion)
        frames = [shot[i][0] for i in range(len(xs))]
        masks = np.stack([shot[i][1] for i in range(len(xs))])
        report = self._measure(ctx.get("h_us"), xs, float(p_branch[1]), frames, masks)
        applied = np.array(report.applied_mm)
        if np.any(applied != 0.0):
            shift = make_T(np.eye(3), applied)
            ctx.set("T_base_from_ct", shift @ np.asarray(ctx.get("T_base_from_ct"), dtype=float))
            ctx.set("target_estimates", [_moved(e, applied) for e in ctx.get("target_estimates")])
        ctx.set("slip_check", report)
        ctx.report("slip_check", report)
        ctx.log(
            f"confluence moved {report.measured_x_mm:+.1f} mm along x ({'a peak' if report.x_accepted else 'no clear peak'}), "
            f"{report.measured_y_mm:+.1f} mm along y (best score {report.best_score:.2f}): "
            + ("applied " + str(np.round(applied, 2).tolist()) if np.any(applied != 0.0) else "nothing changed")
        )
        return "done"

    def _measure(self, h_us: Any, xs: np.ndarray, y_mm: float, frames: list, masks: np.ndarray) -> SlipCheckReport:
        """The sweep against H_US's planes every 1 mm, ``max_offset_mm`` either side; the move it says."""
        p: SlipCheckParams = self.params
        frame = frames[0]
        step = float(xs[1] - xs[0])
        stride = max(1, int(round(step)))  # planes ~1 mm apart, a whole number of them per stop
        plane_step = step / stride
        planes = sweep_planes(h_us, np.eye(4), xs, y_mm, frames, plane_step, p.max_offset_mm)  # H_US is in the base frame
        shift = int(round(p.max_shift_mm / frame.spacing_mm[1]))
        match = sweep_offset(masks, planes, plane_step, max_shift_px=(shift, shift), frame_stride=stride)
        evidence = offset_evidence(match, p.peak_side_mm)
        x_ok = accept_offset(match, p.min_gain, p.min_gain_per_mm, p.min_peak_drop, p.peak_side_mm)
        # the best in-plane shift maps a frame's pixel to its H_US counterpart: the anatomy moved the other way
        dr, dc = match.best_shift_px
        T_base_from_image = frames[len(frames) // 2].T_base_from_probe @ T_probe_from_image(frame.image.shape, frame.spacing_mm)
        across = T_base_from_image[:3, :3] @ np.array([-dc, -dr, 0.0])
        moved = np.array([-match.best_offset_mm, float(across[1]), 0.0])
        best = max(match.scores)
        trusted = np.array([x_ok, True, False]) & (best >= p.min_score) & (np.abs(moved) >= p.min_move_mm)
        applied = np.where(trusted, moved, 0.0)
        return SlipCheckReport(
            measured_x_mm=float(moved[0]), measured_y_mm=float(moved[1]), best_score=float(best), evidence=evidence,
            x_accepted=bool(x_ok), applied_mm=[float(v) for v in applied], sweep_x_mm=[float(x) for x in xs],
            scores=list(match.scores), offsets_mm=list(match.offsets_mm),
        )


def _moved(e: TargetEstimate, d: np.ndarray) -> TargetEstimate:
    """The estimate after the phantom moved by ``d`` (mm, base frame)."""
    return e.model_copy(update={"g_hat_mm": (np.asarray(e.g_hat_mm) + d).tolist(), "r_mm": (np.asarray(e.r_mm) + d).tolist()})
