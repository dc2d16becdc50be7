"""Image: take N frames over [r_x - eps, r_x + eps] per target and save each with its pose
(paper Section III-F), then report per-target results in summary.json.

The targets are visited in the order of :func:`liverfsm.states.path_order.visit_order`
(short transfers, most of them sliding in contact), not the list's; results keep the list's.

The state reports its estimates only, with the mission time it turned to each target and its
frames' capture times. On the sim the run's observer adds the truth to the summary: the
target's true position, the estimate's error, the target-plane error |r_x - p_x|, and whether
any image's true plane passed within 0.5 mm of the target with the target inside the field of
view (:mod:`liverfsm.drivers.sim.truth_observer`, the evaluation's success criterion).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.base import Rig, UsFrame
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import BodyMoves, ContactLost, MotionParams, probe_position, settled_frame
from liverfsm.states.path_order import visit_order
from liverfsm.states.recording import LiverRecording, liver_recording


class ImageParams(StateParams):
    eps_mm: float = Field(5.0, ge=0, le=30, description="epsilon: scan range either side of r_x")
    step_mm: float = Field(1.0, gt=0, le=10, description="spacing of the images (1 mm in the paper's evaluation)")
    save_png: bool = Field(True, description="write each image as a PNG in the run directory")
    motion: MotionParams = Field(default_factory=MotionParams)


class TargetResult(BaseModel):
    """One target's estimates and images (summary.json ``targets``)."""

    index: int
    ct_mm: list[float]
    estimate_mm: list[float]
    g_hat_mm: list[float]
    images: int
    started_s: float = Field(0.0, description="mission time the state turned to this target (before moving to it)")
    frame_t_s: list[float] = Field(default_factory=list, description="capture time of each image, in poses.json order")
    unreached: str = Field("", description="why the probe found no skin to press on at the target's point (its remaining images not taken); empty when reached")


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
        moves = BodyMoves(ctx, p.motion)
        estimates = list(ctx.get("target_estimates"))
        order = visit_order(probe_position(rig)[:2], np.array([e.r_mm[:2] for e in estimates]).reshape(-1, 2), p.motion.max_slide_mm)
        results = [self._image_target(ctx, moves, est) for est in (estimates[i] for i in order)]
        results.sort(key=lambda t: t.index)
        ctx.set("target_results", results)
        ctx.report("targets", results)
        return "done"

    def _image_target(self, ctx: Context, moves: BodyMoves, est: Any) -> TargetResult:
        """The frames of one target over r_x +- eps, each saved (PNG) with its pose (poses.json)."""
        p: ImageParams = self.params
        rig = ctx.require(Rig)
        rec = liver_recording(ctx)
        run_dir = ctx.recorder.run_dir if ctx.recorder is not None else None
        n = int(round(2 * p.eps_mm / p.step_mm)) + 1
        result = TargetResult(index=est.index, ct_mm=est.ct_mm, estimate_mm=est.r_mm, g_hat_mm=est.g_hat_mm, images=n, started_s=rig.clock.now())
        folder = run_dir / "images" / f"target_{est.index:03d}" if run_dir is not None and p.save_png else None
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)
        r = np.asarray(est.r_mm)
        poses = []
        for k in range(n):
            offset = -p.eps_mm + k * p.step_mm
            try:
                moves.to(r[0] + offset, r[1])
            except ContactLost as exc:  # no skin where the map puts it (the body's edge): this target is missed, the mission goes on
                result.unreached = str(exc)
                ctx.log(f"target {est.index}: not reached: {exc}", level="WARN")
                break
            frame = settled_frame(rig, p.motion)
            poses.append(_keep_frame(rec, folder, k, offset, frame))
            result.frame_t_s.append(frame.t_s)
        if folder is not None:
            (folder / "poses.json").write_text(json.dumps(poses, indent=1))
        return result


def _keep_frame(rec: LiverRecording, folder: Path | None, k: int, offset_mm: float, frame: UsFrame) -> dict[str, Any]:
    """Record one image (and write its PNG into ``folder``); its poses.json entry."""
    rec.us_frame(frame, None)  # imaged, not segmented
    entry: dict[str, Any] = {"k": k, "offset_mm": offset_mm, "t_s": frame.t_s, "T_base_from_probe": frame.T_base_from_probe.tolist(), "force_n": frame.force_n}
    if folder is not None:
        name = f"{k:02d}_{offset_mm:+05.1f}mm.png"
        cv2.imwrite(str(folder / name), frame.image)
        entry["png"] = name
    return entry
