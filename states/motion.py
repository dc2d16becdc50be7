"""What every liver state does with the rig: probe-down moves in contact, frames, masks.

The paper keeps the probe pointing straight down, so a probe pose is a base-frame position
(and the phantom-independent orientation of :func:`liverfsm.geometry.probe_down_pose`).
Moves across the body hold the contact force (position-only moves let the authors' force
drift from 21.6 N to 14.6 N), and every frame is taken after the move has settled, so a
frame is never paired with a stale pose.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.context import Context
from liverfsm.drivers.base import ForceHold, Rig, UsFrame
from liverfsm.drivers.safety import MAX_CONTACT_FORCE_N, MAX_FREE_SPEED_MM_S, MAX_SPEED_IN_CONTACT_MM_S
from liverfsm.geometry import T_probe_from_image, probe_down_pose


class PressParams(BaseModel):
    """Touching down: descend until contact, then press to the target force."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    descend_speed_mm_s: float = Field(5.0, gt=0, le=MAX_SPEED_IN_CONTACT_MM_S, description="speed of the move until contact")
    contact_threshold_n: float = Field(2.0, gt=0, le=20, description="force that counts as touching")
    max_descend_mm: float = Field(120.0, gt=0, le=500, description="farthest the probe descends looking for the body")
    target_force_n: float = Field(20.0, gt=0, le=MAX_CONTACT_FORCE_N, description="contact force to press to (paper: 20 N)")
    tolerance_n: float = Field(0.5, gt=0, le=10, description="force band half-width (paper: 0.5 N)")
    step_mm: float = Field(0.5, gt=0, le=5, description="largest press step (paper: 0.5 mm)")
    speed_mm_s: float = Field(1.0, gt=0, le=20, description="press speed (paper: 0.001 m/s)")
    accel_mm_s2: float = Field(100.0, gt=0, le=1000)
    rule: Literal["fixed", "secant"] = Field(
        "secant", description="fixed: always step_mm (paper); secant: step by the force error over the measured stiffness"
    )
    max_steps: int = Field(100, ge=1, le=1000, description="give up after this many steps (paper: 100)")
    average_s: float = Field(0.2, gt=0, le=5, description="time a force reading is averaged over")


class MotionParams(BaseModel):
    """Speeds and the force band for moves with the probe on the body."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    speed_mm_s: float = Field(10.0, gt=0, le=MAX_SPEED_IN_CONTACT_MM_S, description="probe speed on the body (paper: 0.01 m/s)")
    accel_mm_s2: float = Field(100.0, gt=0, le=1000, description="acceleration on the body (paper: 0.1 m/s^2)")
    settle_s: float = Field(0.1, ge=0, le=5, description="hold still before a frame (paper: 0.1 s stop-and-shoot)")
    hold_force: bool = Field(True, description="hold the contact force while moving (False: position-only, as the authors)")
    force: ForceHold = Field(default_factory=ForceHold, description="the force band held while moving")
    max_slide_mm: float = Field(25.0, gt=0, le=500, description="longer moves lift off, travel in the air and touch down again")
    lift_mm: float = Field(20.0, gt=0, le=200, description="how far at least to lift for such a move")
    lift_per_mm: float = Field(
        0.5, ge=0, le=2, description="and this much per mm of travel, so a move from the body's flank clears its crown"
    )
    air_speed_mm_s: float = Field(30.0, gt=0, le=MAX_FREE_SPEED_MM_S, description="speed in the air")
    press: PressParams = Field(default_factory=PressParams, description="how to touch down again after a lift")


def rig_of(ctx: Context) -> Rig:
    rig = ctx.resources
    if not isinstance(rig, Rig):
        raise TypeError(f"this state needs a robot rig (drivers.backend sim or hardware), got {type(rig).__name__}")
    return rig


def probe_position(rig: Rig) -> np.ndarray:
    return rig.robot.tcp_pose()[:3, 3].copy()


def move_on_body(rig: Rig, x_mm: float, y_mm: float, motion: MotionParams) -> None:
    """Bring the probe to (x, y) on the body at the contact force.

    Short moves slide at the current height holding the force; a move longer than
    ``max_slide_mm`` (the surface may rise or fall more than the force loop can follow)
    lifts off, travels in the air, re-zeroes the force sensor and touches down again.
    """
    robot = rig.robot
    T = robot.tcp_pose()
    distance = float(np.hypot(x_mm - T[0, 3], y_mm - T[1, 3]))
    if distance <= motion.max_slide_mm:
        goal = probe_down_pose(np.array([x_mm, y_mm, T[2, 3]]))
        robot.move_linear(goal, motion.speed_mm_s, motion.accel_mm_s2, hold_force=motion.force if motion.hold_force else None)
        return
    z_air = T[2, 3] + max(motion.lift_mm, motion.lift_per_mm * distance)
    robot.move_linear(probe_down_pose(np.array([T[0, 3], T[1, 3], z_air])), motion.air_speed_mm_s, motion.accel_mm_s2)
    robot.move_linear(probe_down_pose(np.array([x_mm, y_mm, z_air])), motion.air_speed_mm_s, motion.accel_mm_s2)
    touch_down(rig, motion.press)


class ContactLost(RuntimeError):
    """The probe found no body below it, or could not reach the target force."""


def touch_down(rig: Rig, p: PressParams) -> tuple[float, int]:
    """Zero the sensor in the air, descend until contact, press to the target force.

    Returns the averaged force and the press steps taken; raises ContactLost.
    """
    robot = rig.robot
    robot.settle(p.average_s)
    robot.zero_force_sensor()
    if not robot.move_until_contact(np.array([0.0, 0.0, -1.0]), p.descend_speed_mm_s, p.contact_threshold_n, p.max_descend_mm):
        raise ContactLost(f"no contact within {p.max_descend_mm:g} mm below {np.round(probe_position(rig), 1).tolist()}")
    force, steps = press_to_force(rig, p)
    if abs(force - p.target_force_n) > p.tolerance_n:
        raise ContactLost(f"could not reach {p.target_force_n:g} N (last {force:.1f} N after {steps} steps)")
    return force, steps


def press_to_force(rig: Rig, p: PressParams) -> tuple[float, int]:
    """Step down (or up) until the averaged force is within the band; (force, steps)."""
    robot = rig.robot
    stiffness = 2.0  # N/mm, a first guess the secant rule refines
    last: tuple[float, float] | None = None
    force = average_force_n(rig, p.average_s)
    for step in range(1, p.max_steps + 1):
        error = p.target_force_n - force
        if abs(error) <= p.tolerance_n:
            return force, step - 1
        z = float(probe_position(rig)[2])
        if last is not None and abs(z - last[0]) > 1e-3:
            k = (force - last[1]) / (last[0] - z)
            if k > 0.05:
                stiffness = k
        last = (z, force)
        dz = p.step_mm if p.rule == "fixed" else min(p.step_mm, max(0.02, abs(error) / stiffness))
        T = robot.tcp_pose()
        T[2, 3] -= np.sign(error) * dz
        robot.move_linear(T, p.speed_mm_s, p.accel_mm_s2)
        force = average_force_n(rig, p.average_s)
    return force, p.max_steps


def settled_frame(rig: Rig, motion: MotionParams) -> UsFrame:
    """Hold still, then the first frame captured after the hold began."""
    t = rig.clock.now()
    if motion.settle_s > 0:
        rig.robot.settle(motion.settle_s)
    return rig.probe.frame(newer_than_s=t)


def column_direction(frame: UsFrame) -> np.ndarray:
    """Unit vector (base frame) along which the image's columns increase."""
    d = frame.T_base_from_probe[:3, :3] @ T_probe_from_image(frame.image.shape, frame.spacing_mm)[:3, 0]
    return d / np.linalg.norm(d)


def mask_centre_col(mask: np.ndarray) -> float | None:
    cols = np.nonzero(mask)[1]
    return float(cols.mean()) if cols.size else None


def true_probe_pose(rig: Rig) -> np.ndarray | None:
    """The twin's truth of where the probe really is (None on real hardware); for reporting only.

    The twin's probe renders from a truth source (the sim arm, or on a hardware-in-the-loop run
    the twin's view of the real arm), so it is asked, not the robot.
    """
    arm: Any = getattr(rig.probe, "arm", None)
    if rig.truth is None or arm is None:
        return None
    return np.asarray(arm.true_probe_pose(), dtype=float)


def average_force_n(rig: Rig, seconds: float, samples: int = 10) -> float:
    """Contact force along the probe axis (pressing down reads positive), averaged over ``seconds``."""
    total = 0.0
    for _ in range(samples):
        rig.robot.settle(seconds / samples)
        total += float(rig.robot.contact_force_n()[2])
    return total / samples
