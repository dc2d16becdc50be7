"""Acquire: sweep n frames over L along inferior-superior and stack the full-vessel masks into
H_US (paper Algorithm 3).

The sweep runs from one end to the other through p_branch, stop-and-shoot, holding the
contact force. A side stops early when the probe leaves the body (the image goes dark, or
the next point has no skin under it to press on) or, if asked, when the HV area collapses. The volume's geometry comes from the sweep's poses
(slice spacing L/(n-1), origin half the image width to the side of w0), built by
:func:`liverfsm.vision.volume.stack_masks`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np
from pydantic import BaseModel, Field, model_validator

from liverfsm.context import Context
from liverfsm.drivers.base import Rig, UsFrame
from liverfsm.fan import FanGeometry
from liverfsm.geometry import probe_down_pose
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import BodyMoves, ContactLost, MotionParams, settled_frame
from liverfsm.states.recording import liver_recording
from liverfsm.vision.segment import make_segmenter, segment_frame
from liverfsm.vision.volume import stack_masks


class AcquireParams(StateParams):
    n_frames: int = Field(64, ge=4, le=400, description="n: frames over the sweep (paper: 64)")
    length_mm: float = Field(60.0, gt=0, le=200, description="L: sweep length along inferior-superior (paper: 60 mm)")
    min_frames: int = Field(32, ge=2, description="fewer frames than this is 'too_few'")
    dark_level: float = Field(8.0, ge=0, le=255, description="mean intensity below which the probe is off the body")
    collapse_area_px: int = Field(0, ge=0, description="stop a side when the HV area falls below this after being seen (0: off)")
    segmenter: Literal["unet", "classical"] = Field("unet", description="full-vessel model or the classical baseline")
    motion: MotionParams = Field(default_factory=MotionParams)

    @model_validator(mode="after")
    def _min_le_n(self) -> "AcquireParams":
        if self.min_frames > self.n_frames:
            raise ValueError(f"min_frames ({self.min_frames}) cannot exceed n_frames ({self.n_frames})")
        return self


class Acquisition(BaseModel):
    frames: int
    planned: int
    x_range_mm: tuple[float, float]
    spacing_mm: float
    stopped_early: list[str] = Field(default_factory=list)
    mean_force_n: float
    force_range_n: tuple[float, float]
    frame_t_s: list[float] = Field(default_factory=list, description="capture time of each kept frame (the slices of H_US, in order)")


class Acquire(State[AcquireParams]):
    """Sweep through p_branch, segment each frame with the full-vessel model, stack into H_US."""

    requires = ("rig",)
    outcomes = ("done", "too_few")
    reads = ("p_branch", "body_surface")
    writes: ClassVar[tuple[str, ...]] = ("h_us", "acquired_slices", "acquisition", "acquired_frames")
    description = "sweep the HV and stack the masks into the 3D image H_US (Algorithm 3)"

    def run(self, ctx: Context) -> str:
        p: AcquireParams = self.params
        rec = liver_recording(ctx)
        centre = np.asarray(ctx.get("p_branch"), dtype=float)
        xs = centre[0] + np.linspace(-p.length_mm / 2, p.length_mm / 2, p.n_frames)
        sweep = self._sweep(ctx, centre, xs)
        ctx.set("acquired_slices", len(sweep.masks))
        if len(sweep.masks) < p.min_frames:
            ctx.log(f"only {len(sweep.masks)} frames on the body (need {p.min_frames})", level="WARN")
            return "too_few"
        z = float(np.mean(sweep.heights))
        poses = [probe_down_pose(np.array([x, centre[1], z])) for x in sweep.kept_x]
        h_us = stack_masks(np.stack(sweep.masks), poses, sweep.spacing_mm, fan=sweep.fan)
        ctx.set("h_us", h_us)
        rec.h_us(h_us)
        ctx.set("acquired_frames", np.stack(sweep.images))
        forces = sweep.forces
        ctx.set(
            "acquisition",
            Acquisition(
                frames=len(sweep.masks),
                planned=p.n_frames,
                x_range_mm=(sweep.kept_x[0], sweep.kept_x[-1]),
                spacing_mm=float(xs[1] - xs[0]),
                stopped_early=sweep.stopped,
                mean_force_n=float(np.mean(forces)),
                force_range_n=(float(np.min(forces)), float(np.max(forces))),
                frame_t_s=sweep.times_s,
            ),
        )
        ctx.log(f"acquired {len(sweep.masks)} frames, force {np.min(forces):.1f}-{np.max(forces):.1f} N")
        return "done"

    def _sweep(self, ctx: Context, centre: np.ndarray, xs: np.ndarray) -> "_Sweep":
        """Algorithm 3's loop: stop and shoot at each x, keep the frames on the body, segmented."""
        p: AcquireParams = self.params
        rig = ctx.require(Rig)
        rec = liver_recording(ctx)
        segmenter = make_segmenter(p.segmenter, "full")
        out = _Sweep()
        seen_hv = False
        moves = BodyMoves(ctx, p.motion)
        for x in xs:
            try:
                moves.to(x, centre[1])
            except ContactLost as exc:  # past the body's edge: no skin under the probe to press on
                ctx.log(f"no contact at x {x - centre[0]:+.1f} mm: {exc}", level="DEBUG")
                if out.kept_x:
                    out.stopped.append(f"+x side at {x - centre[0]:+.1f} mm (no contact: off the body)")
                    break
                continue
            frame = settled_frame(rig, p.motion)
            dark = float(frame.image[frame.signal_mask()].mean()) < p.dark_level
            mask = segment_frame(segmenter, frame)
            area = int(mask.sum())
            collapsed = p.collapse_area_px > 0 and seen_hv and area < p.collapse_area_px
            if dark or collapsed:
                ctx.log(f"frame at x {x - centre[0]:+.1f} mm not kept ({'dark' if dark else 'HV collapsed'})", level="DEBUG")
                if out.kept_x:  # the far side: stop here
                    out.stopped.append(f"+x side at {x - centre[0]:+.1f} mm ({'off the body' if dark else 'HV collapsed'})")
                    break
                continue  # the near side: not on the body yet
            seen_hv = seen_hv or area >= max(1, p.collapse_area_px)
            rec.us_frame(frame, mask)  # one frame and one mask per slice of H_US
            out.keep(frame, mask, float(x))
        if len(out.kept_x) and out.kept_x[0] > xs[0] + 1e-6:
            out.stopped.insert(0, f"-x side at {out.kept_x[0] - centre[0]:+.1f} mm (off the body)")
        return out


@dataclass
class _Sweep:
    """What a sweep kept: per slice its mask, image, x, height, force and capture time."""

    masks: list[np.ndarray] = field(default_factory=list)
    images: list[np.ndarray] = field(default_factory=list)
    kept_x: list[float] = field(default_factory=list)
    heights: list[float] = field(default_factory=list)
    forces: list[float] = field(default_factory=list)
    times_s: list[float] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    spacing_mm: tuple[float, float] = (0.0, 0.0)
    fan: FanGeometry | None = None

    def keep(self, frame: UsFrame, mask: np.ndarray, x_mm: float) -> None:
        self.masks.append(mask)
        self.images.append(frame.image)
        self.kept_x.append(x_mm)
        self.heights.append(float(frame.T_base_from_probe[2, 3]))
        self.forces.append(frame.force_n)
        self.times_s.append(frame.t_s)
        self.spacing_mm, self.fan = frame.spacing_mm, frame.fan
