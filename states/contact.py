"""Contact: find the body with the camera and touch down at the target force (paper Sec. III-B).

From the camera pose, body pixels are the orange-brown ones (HSV thresholds in OpenCV's
0-179 hue scale, not the authors' mismatched 0-255); the largest region's centroid is the
point to contact, deprojected from the depth aligned to colour. The probe hovers above it,
descends until contact, then presses to the target force using a force averaged over time,
with the sensor zeroed off the body before contact. The body pixels' depths are kept as the
body's surface map (``body_surface``) that every later move between points clears.

``descent: mapped`` (the default) comes down as every later move between points does
(:class:`~liverfsm.states.motion.BodyMoves`): a guarded move at the air speed to
``approach_mm`` above the surface the camera just mapped, slowly from there, no contact within
``search_below_mm`` under the map being no contact. ``descent: hover`` is the paper's step 3
taken literally: the whole way from ``hover_mm`` at ``press.descend_speed_mm_s`` (12 of the
mission's first 27 s on bench for a 60 mm hover).
"""

from __future__ import annotations

import cv2
import numpy as np
from typing import Literal

from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.drivers.base import RgbdFrame, Rig
from liverfsm.drivers.safety import MAX_FREE_SPEED_MM_S
from liverfsm.geometry import apply, probe_down_pose
from liverfsm.plugin import State, StateParams
from liverfsm.states.body_surface import DEFAULT_CELL_MM, camera_surface
from liverfsm.states.motion import BodyMoves, ContactLost, MotionParams, PressParams, probe_position, touch_down
from liverfsm.states.recording import liver_recording

HSV = tuple[int, int, int]


class ContactParams(StateParams):
    camera_position_mm: tuple[float, float, float] = Field(
        (430.0, 0.0, 500.0), description="probe-tip position for the camera view (default pose), base frame"
    )
    approach_speed_mm_s: float = Field(30.0, gt=0, le=MAX_FREE_SPEED_MM_S, description="free-space speed (paper: 0.03 m/s)")
    approach_accel_mm_s2: float = Field(100.0, gt=0, le=1500, description="free-space acceleration (paper: 0.1 m/s^2)")
    hsv_low: HSV = Field((0, 80, 30), description="lowest body colour, OpenCV HSV (hue 0-179)")
    hsv_high: HSV = Field((25, 255, 255), description="highest body colour, OpenCV HSV (hue 0-179)")
    min_body_px: int = Field(2000, ge=1, description="fewest body pixels that count as a body")
    depth_window_px: int = Field(12, ge=1, le=100, description="radius around the centroid whose valid depths are averaged")
    hover_mm: float = Field(60.0, gt=0, le=500, description="hover height above the contact point before descending")
    surface_cell_mm: float = Field(DEFAULT_CELL_MM, gt=0.5, le=50, description="cell of the body surface map the moves between points clear")
    press: PressParams = Field(default_factory=PressParams, description="descend until contact, then press to the force")
    descent: Literal["mapped", "hover"] = Field(
        "mapped",
        description="mapped: from the hover fast to approach_mm above the camera's surface, slowly from there (as every move between "
        "points); hover: slowly the whole way from the hover, at most press.max_descend_mm (the paper's step 3)",
    )
    approach_mm: float = Field(8.0, gt=0, le=50, description="mapped descent: slow down this far above the camera's surface")
    search_below_mm: float = Field(25.0, gt=0, le=150, description="mapped descent: no contact this far under the camera's surface is no contact")


class ContactPoint(BaseModel):
    """Where the probe touched down and how hard it presses."""

    body_point_mm: list[float] = Field(description="centroid of the body pixels, deprojected, base frame")
    body_pixels: int
    pixel_uv: tuple[float, float]
    p0_mm: list[float] = Field(description="probe tip at the target force (the paper's p0)")
    surface_z_mm: float = Field(description="probe-tip height at the target force")
    force_n: float
    press_steps: int


def body_mask(rgb: np.ndarray, low: HSV, high: HSV) -> np.ndarray:
    """Largest connected region of body-coloured pixels (OpenCV HSV, hue 0-179)."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    mask = cv2.inRange(hsv, np.array(low, dtype=np.uint8), np.array(high, dtype=np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, dtype=bool)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == biggest


def contact_point(frame: RgbdFrame, mask: np.ndarray, window_px: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Base-frame 3D point at the mask centroid: mean of the valid depths around it, deprojected."""
    vs, us = np.nonzero(mask)
    u, v = float(us.mean()), float(vs.mean())
    h, w = mask.shape
    v0, v1 = max(0, int(v) - window_px), min(h, int(v) + window_px + 1)
    u0, u1 = max(0, int(u) - window_px), min(w, int(u) + window_px + 1)
    patch = frame.depth_mm[v0:v1, u0:u1]
    valid = patch[(patch > 0) & mask[v0:v1, u0:u1]]
    if valid.size == 0:
        raise ValueError("no valid depth around the body centroid")
    z = float(np.median(valid))
    k = frame.intrinsics
    p_cam = np.array([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])
    return apply(frame.T_base_from_camera, p_cam), (u, v)


class Contact(State[ContactParams]):
    """Camera view, body centroid, hover, descend until contact, press to the target force."""

    requires = ("rig",)
    outcomes = ("done", "no_body", "no_contact")
    writes = ("contact", "body_surface")
    description = "find the body with the camera and touch down at the target force"

    def run(self, ctx: Context) -> str:
        p: ContactParams = self.params
        rig = ctx.require(Rig)
        rec = liver_recording(ctx)
        robot = rig.robot
        fast = (p.approach_speed_mm_s, p.approach_accel_mm_s2)
        robot.move_linear(probe_down_pose(np.array(p.camera_position_mm)), *fast)
        frame = rig.camera.capture()
        mask = body_mask(frame.rgb, p.hsv_low, p.hsv_high)
        n_body = int(mask.sum())
        ctx.log(f"body pixels: {n_body}")
        rec.camera(frame, mask)
        if n_body < p.min_body_px:
            return "no_body"
        try:
            point, uv = contact_point(frame, mask, p.depth_window_px)
        except ValueError as exc:
            ctx.log(str(exc), level="WARN")
            return "no_body"
        rec.pick(frame, uv, point)
        ctx.set("body_surface", camera_surface(frame, mask, p.surface_cell_mm))
        hover = probe_down_pose(point + np.array([0.0, 0.0, p.hover_mm]))
        robot.move_linear(hover, *fast)
        try:
            force, steps = self._descend(ctx, point)
        except ContactLost as exc:
            ctx.log(str(exc), level="WARN")
            return "no_contact"
        surface_z = float(probe_position(rig)[2])
        ctx.set(
            "contact",
            ContactPoint(
                body_point_mm=point.tolist(),
                body_pixels=n_body,
                pixel_uv=uv,
                p0_mm=probe_position(rig).tolist(),
                surface_z_mm=surface_z,
                force_n=force,
                press_steps=steps,
            ),
        )
        rec.contact(probe_position(rig), force)
        ctx.log(f"contact at {np.round(probe_position(rig), 1).tolist()} with {force:.2f} N after {steps} steps")
        return "done"

    def _descend(self, ctx: Context, point: np.ndarray) -> tuple[float, int]:
        """From the hover down onto the body point and pressed to the force: (force, press steps) or ContactLost."""
        p: ContactParams = self.params
        rig = ctx.require(Rig)
        if p.descent == "hover":
            return touch_down(rig, p.press)
        motion = MotionParams(press=p.press, approach_mm=p.approach_mm, search_below_mm=p.search_below_mm)
        return BodyMoves(ctx, motion).land(float(point[0]), float(point[1]))
