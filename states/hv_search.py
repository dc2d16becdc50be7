"""HVSearch: step through waypoints around the contact point until the branching point shows
(paper Algorithm 2, lines 1-11).

At each waypoint the branching-point model segments the frame, the largest connected component
is kept (line 5), and the HV counts as found when its area reaches epsilon_0 (the paper's 4000 px
at 1080 x 500 px of 0.18 mm is about 130 mm^2: 520 px at our 0.5 mm pixels).

``start: ct_surface`` (the default) first tries where the CT says the confluence lies: the
camera's body surface (Contact's map) is fitted to the CT's skin (SurfaceRegister's ICP), the
annotation's MHV-IVC confluence is mapped through that coarse fit, and a small spiral around
it is searched; the authors' waypoints around the contact point follow when it misses or the
fit is poor. ``start: contact`` is the authors' search alone.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.geometry import apply, invert
from liverfsm.plugin import State, StateParams
from liverfsm.states.body_surface import BodySurface
from liverfsm.states.motion import BodyMoves, MotionParams, probe_position, rig_of, settled_frame
from liverfsm.states.recording import liver_recording
from liverfsm.states.surface_register import SurfaceFitParams, fit_surface
from liverfsm.vision.autolabel import ct_confluence_mm
from liverfsm.vision.segment import largest_component, make_segmenter, segment_frame


class HVSearchParams(StateParams):
    pattern: Literal["line", "grid", "spiral"] = Field(
        "line", description="line: left-right then inferior-superior (the authors'); grid; spiral outwards"
    )
    step_mm: float = Field(10.0, gt=0, le=50, description="spacing of the waypoints")
    extent_lr_mm: float = Field(30.0, ge=0, le=100, description="half-width of the search, left-right (paper: 30 mm)")
    extent_is_mm: float = Field(50.0, ge=0, le=100, description="half-length of the search, inferior-superior (paper: 50 mm)")
    is_lines_lr_mm: list[float] = Field(
        [0.0], min_length=1, description="line pattern: left-right offsets of the inferior-superior line(s) (the authors': one, at 0)"
    )
    area_threshold_px: int = Field(520, gt=0, description="epsilon_0: HV area that counts as found (paper 4000 px at 0.18 mm pixels)")
    segmenter: Literal["unet", "classical"] = Field("unet", description="branching-point model or the classical baseline")
    start: Literal["ct_surface", "contact"] = Field(
        "ct_surface", description="ct_surface: first around the confluence the CT predicts through a body-surface fit; contact: the authors' waypoints only"
    )
    predicted_step_mm: float = Field(10.0, gt=0, le=50, description="ct_surface: spacing of the spiral around the predicted confluence")
    predicted_extent_mm: float = Field(10.0, ge=0, le=50, description="ct_surface: half-width of that spiral (the fit's error is ~6 mm median)")
    surface: SurfaceFitParams = Field(default_factory=SurfaceFitParams, description="ct_surface: the body-surface to CT-skin fit")
    motion: MotionParams = Field(default_factory=MotionParams)


class HVHit(BaseModel):
    position_mm: list[float]
    area_px: int
    waypoint: int
    waypoints_tried: int
    predicted_mm: list[float] | None = Field(None, description="ct_surface: the confluence (x, y) the CT predicted, base frame")


def search_offsets(pattern: str, step: float, lr: float, is_: float, is_lines_lr: tuple[float, ...] = (0.0,)) -> np.ndarray:
    """(dx, dy) offsets in mm: x inferior-superior, y left-right.

    ``line`` starts at (0, 0) (unless it has no left-right line and no inferior-superior line
    through 0), goes left-right, then inferior-superior along each line of ``is_lines_lr``,
    nearest rows first. The image is about 80 mm wide, so lines 35 mm either side of the
    first reach a confluence 40-75 mm to the side that the authors' single line misses.
    """
    ys = np.arange(-lr, lr + 1e-9, step) if lr > 0 else np.zeros(1)
    xs = np.arange(-is_, is_ + 1e-9, step) if is_ > 0 else np.zeros(1)
    if pattern == "line":
        pts = [(0.0, 0.0)] if lr > 0 or 0.0 in is_lines_lr else []
        pts += [(0.0, y) for y in sorted(ys, key=abs) if y != 0]
        pts += [(x, y) for x in sorted(xs, key=abs) for y in is_lines_lr if (x, y) not in pts]
    elif pattern == "grid":
        pts = sorted(((x, y) for x in xs for y in ys), key=lambda p: (np.hypot(*p), p))
    else:  # spiral: square rings outwards, clipped to the extents
        pts = [(0.0, 0.0)]
        ring = 1
        while ring * step <= max(lr, is_) + 1e-9:
            r = ring * step
            ring_pts = []
            for k in range(-ring, ring + 1):
                ring_pts += [(k * step, -r), (r, k * step), (-k * step, r), (-r, -k * step)]
            for x, y in ring_pts:
                if abs(x) <= is_ + 1e-9 and abs(y) <= lr + 1e-9 and (x, y) not in pts:
                    pts.append((x, y))
            ring += 1
    return np.asarray(pts, dtype=float)


class HVSearch(State):
    """Waypoints around p0; the branching-point mask's largest component against epsilon_0."""

    Params = HVSearchParams
    outcomes = ("found", "not_found")
    reads = ("contact", "body_surface", "ct", "hv_label")
    writes = ("hv_hit",)
    description = "find the hepatic-vein branching point near the contact point (Algorithm 2, lines 1-11)"

    def run(self, ctx: Context) -> str:
        p: HVSearchParams = self.params  # type: ignore[assignment]
        rig = rig_of(ctx)
        rec = liver_recording(ctx)
        segmenter = make_segmenter(p.segmenter, "branch")
        p0 = np.asarray(ctx.get("contact").p0_mm)
        offsets = search_offsets(p.pattern, p.step_mm, p.extent_lr_mm, p.extent_is_mm, tuple(p.is_lines_lr_mm))
        points = [p0[:2] + d for d in offsets]
        predicted = self._predicted_confluence(ctx, p) if p.start == "ct_surface" else None
        if predicted is not None:
            near = search_offsets("spiral", p.predicted_step_mm, p.predicted_extent_mm, p.predicted_extent_mm)
            points = [predicted + d for d in near] + points
        moves = BodyMoves(ctx, p.motion)
        for i, (x, y) in enumerate(points):
            moves.to(x, y)
            frame = settled_frame(rig, p.motion)
            mask = largest_component(segment_frame(segmenter, frame))
            area = int(mask.sum())
            rec.us_frame(frame, mask)
            rec.hv_area(area, p.area_threshold_px)
            ctx.log(f"waypoint {i} ({x - p0[0]:+.0f}, {y - p0[1]:+.0f}) mm from p0: HV area {area} px (epsilon_0 {p.area_threshold_px})", level="DEBUG")
            if area >= p.area_threshold_px:
                ctx.set("hv_hit", HVHit(
                    position_mm=probe_position(rig).tolist(), area_px=area, waypoint=i, waypoints_tried=i + 1,
                    predicted_mm=None if predicted is None else predicted.tolist(),
                ))
                ctx.log(f"HV found at waypoint {i} with {area} px")
                return "found"
        return "not_found"

    @staticmethod
    def _predicted_confluence(ctx: Context, p: HVSearchParams) -> np.ndarray | None:
        """(x, y) of the CT's confluence through a fit of the camera's body surface to the CT skin; None if the fit is poor."""
        t0 = time.perf_counter()
        surface: BodySurface = ctx.get("body_surface")
        cloud = surface_points_mm(surface)
        if len(cloud) < 100:
            ctx.log(f"CT-informed start: only {len(cloud)} body-surface points, searching from the contact point", level="WARN")
            return None
        fit = fit_surface(cloud, ctx.get("ct"), p.surface, check=ctx.check)
        confluence = apply(invert(fit.T_ct_from_base), ct_confluence_mm(ctx.get("hv_label")))
        ctx.clock.account(time.perf_counter() - t0)  # the patient waits for the computation too
        if fit.quality < p.surface.min_quality:
            ctx.log(f"CT-informed start: poor surface fit (quality {fit.quality:.2f}), searching from the contact point", level="WARN")
            return None
        ctx.log(f"CT-informed start: confluence predicted at ({confluence[0]:.0f}, {confluence[1]:.0f}) mm (surface fit RMS {fit.rms_mm:.1f} mm)")
        return confluence[:2]


def surface_points_mm(surface: BodySurface) -> np.ndarray:
    """The body surface map's seen cells as base-frame points (cell centres at their heights)."""
    z = surface.grid()
    i, j = np.nonzero(np.isfinite(z))
    c = surface.cell_mm
    return np.stack([(surface.ix0 + i + 0.5) * c, (surface.iy0 + j + 0.5) * c, z[i, j]], axis=1)
