"""Image: take N frames over [r_x - eps, r_x + eps] per target and save each with its pose
(paper Section III-F), then report per-target results in summary.json.

The targets are visited in the order of :func:`liverfsm.states.path_order.visit_order`
(short transfers, most of them sliding in contact), not the list's; results keep the list's.

On the sim the summary also gets the truth: the target's true position, the estimate's error,
the target-plane error |r_x - p_x|, and whether any image's true plane passed within 0.5 mm of
the target with the target inside the field of view (the evaluation's success criterion).
"""

from __future__ import annotations

import json
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.fan import FanGeometry
from liverfsm.geometry import T_probe_from_image, apply, invert
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import BodyMoves, MotionParams, probe_position, settled_frame, true_probe_pose
from liverfsm.states.path_order import visit_order
from liverfsm.states.recording import liver_recording

FOUND_WITHIN_MM = 0.5


class ImageParams(StateParams):
    eps_mm: float = Field(5.0, ge=0, le=30, description="epsilon: scan range either side of r_x")
    step_mm: float = Field(1.0, gt=0, le=10, description="spacing of the images (1 mm in the paper's evaluation)")
    save_png: bool = Field(True, description="write each image as a PNG in the run directory")
    motion: MotionParams = Field(default_factory=MotionParams)


class TargetResult(BaseModel):
    index: int
    ct_mm: list[float]
    estimate_mm: list[float]
    g_hat_mm: list[float]
    images: int
    truth_mm: list[float] | None = None
    error_mm: float | None = None
    plane_error_mm: float | None = Field(None, description="|r_x - p_x|")
    registration_error_mm: float | None = Field(None, description="|g_hat - p| (the registration alone)")
    registration_error_probe_mm: float | None = Field(
        None, description="|g_hat - p as the calibrated probe sees it|: without the probe's calibration error, which imaging cancels"
    )
    best_plane_distance_mm: float | None = None
    found: bool | None = Field(None, description=f"an image plane within {FOUND_WITHIN_MM} mm of the target, target in view")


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


class Image(State[ImageParams]):
    """Frames every step_mm over r_x +- eps, saved with poses; per-target results to the summary."""

    requires = ("rig",)
    outcomes = ("done",)
    reads = ("target_estimates", "body_surface", "ct_skin")
    writes = ("target_results",)
    description = "image each target over its scan range and report the results"

    def run(self, ctx: Context) -> str:
        p: ImageParams = self.params
        rig = ctx.require(Rig)
        rec = liver_recording(ctx)
        truth: Any = rig.truth  # the sim's oracle (None on the bench): scoring only
        run_dir = ctx.recorder.run_dir if ctx.recorder is not None else None
        n = int(round(2 * p.eps_mm / p.step_mm)) + 1
        results: list[TargetResult] = []
        moves = BodyMoves(ctx, p.motion)
        estimates = list(ctx.get("target_estimates"))
        order = visit_order(probe_position(rig)[:2], np.array([e.r_mm[:2] for e in estimates]).reshape(-1, 2), p.motion.max_slide_mm)
        for est in (estimates[i] for i in order):
            r = np.asarray(est.r_mm)
            truth_mm = np.asarray(truth.ct_to_base(np.asarray(est.ct_mm)[None]))[0] if truth is not None else None
            best_d, found = None, False
            poses = []
            folder = run_dir / "images" / f"target_{est.index:03d}" if run_dir is not None and p.save_png else None
            if folder is not None:
                folder.mkdir(parents=True, exist_ok=True)
            for k in range(n):
                offset = -p.eps_mm + k * p.step_mm
                moves.to(r[0] + offset, r[1])
                frame = settled_frame(rig, p.motion)
                rec.us_frame(frame, None)  # imaged, not segmented
                entry = {"k": k, "offset_mm": offset, "t_s": frame.t_s, "T_base_from_probe": frame.T_base_from_probe.tolist(), "force_n": frame.force_n}
                if folder is not None:
                    name = f"{k:02d}_{offset:+05.1f}mm.png"
                    cv2.imwrite(str(folder / name), frame.image)
                    entry["png"] = name
                true_pose = true_probe_pose(rig)
                if truth_mm is not None and true_pose is not None:
                    d, inside = plane_distance_mm(true_pose, truth_mm, frame.image.shape, frame.spacing_mm, frame.fan)
                    entry["true_plane_distance_mm"] = d
                    best_d = d if best_d is None else min(best_d, d)
                    found = found or (d <= FOUND_WITHIN_MM and inside)
                poses.append(entry)
            if folder is not None:
                (folder / "poses.json").write_text(json.dumps(poses, indent=1))
            result = TargetResult(index=est.index, ct_mm=est.ct_mm, estimate_mm=est.r_mm, g_hat_mm=est.g_hat_mm, images=n)
            if truth_mm is not None:
                result.truth_mm = truth_mm.tolist()
                result.error_mm = float(np.linalg.norm(r - truth_mm))
                result.plane_error_mm = float(abs(r[0] - truth_mm[0]))
                result.registration_error_mm = float(np.linalg.norm(np.asarray(est.g_hat_mm) - truth_mm))
                seen_by_probe = getattr(truth, "seen_by_probe", None)
                if seen_by_probe is not None:
                    seen = seen_by_probe(truth_mm[None])[0]
                    result.registration_error_probe_mm = float(np.linalg.norm(np.asarray(est.g_hat_mm) - seen))
                result.best_plane_distance_mm = best_d
                result.found = found
            results.append(result)
        results.sort(key=lambda t: t.index)
        ctx.set("target_results", results)
        if ctx.recorder is not None:
            ctx.recorder.set_section("targets", [r.model_dump() for r in results])
        if results and results[0].found is not None:
            ctx.log(f"targets found within {FOUND_WITHIN_MM} mm: {sum(bool(r.found) for r in results)} of {len(results)}")
        return "done"
