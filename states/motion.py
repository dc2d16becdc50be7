"""What every liver state does with the rig: probe-down moves in contact, frames, masks.

The paper keeps the probe pointing straight down, so a probe pose is a base-frame position
(and the phantom-independent orientation of :func:`liverfsm.geometry.probe_down_pose`).
Moves across the body hold the contact force (position-only moves let the authors' force
drift from 21.6 N to 14.6 N), and every frame is taken after the move has settled, so a
frame is never paired with a stale pose.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.context import Context
from liverfsm.drivers.base import ForceHold, Rig, UsFrame
from liverfsm.drivers.safety import MAX_CONTACT_FORCE_N, MAX_FREE_SPEED_MM_S, MAX_SPEED_IN_CONTACT_MM_S
from liverfsm.geometry import T_probe_from_image, probe_down_pose
from liverfsm.states.body_surface import BodySurface
from liverfsm.states.transfer_log import TransferStats, transfer_log

DOWN = np.array([0.0, 0.0, -1.0])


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
    """Speeds and the force band for moves with the probe on the body, and how moves between points clear it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    speed_mm_s: float = Field(10.0, gt=0, le=MAX_SPEED_IN_CONTACT_MM_S, description="probe speed on the body (paper: 0.01 m/s)")
    accel_mm_s2: float = Field(100.0, gt=0, le=1000, description="acceleration on the body (paper: 0.1 m/s^2)")
    settle_s: float = Field(0.1, ge=0, le=5, description="hold still before a frame (paper: 0.1 s stop-and-shoot)")
    hold_force: bool = Field(True, description="hold the contact force while moving (False: position-only, as the authors)")
    force: ForceHold = Field(default_factory=ForceHold, description="the force band held while moving")
    max_slide_mm: float = Field(
        25.0, gt=0, le=500, description="points closer than this are reached sliding in contact; farther ones lift off, travel and touch down"
    )
    band_mm: float = Field(
        8.0, gt=0, le=15,
        description="a slide stays in contact only while the body's surface along it lies within this of the straight line between its ends "
        "(the force hold corrects at most force.max_correction_mm)",
    )
    clearance_mm: float = Field(20.0, gt=0, le=200, description="height above the body's surface, along the whole path, of a move in the air")
    footprint_mm: float = Field(15.0, ge=0, le=60, description="radius around the probe tip over which the surface must be cleared")
    air_speed_mm_s: float = Field(
        30.0, gt=0, le=MAX_SPEED_IN_CONTACT_MM_S, description="speed in the air (a guarded move: it stops on touching, so at most the in-contact cap)"
    )
    approach_mm: float = Field(8.0, gt=0, le=50, description="the descent slows to press.descend_speed_mm_s this far above the mapped surface")
    search_below_mm: float = Field(25.0, gt=0, le=150, description="no contact this far below the mapped surface: the body is not where the map says")
    max_rises: int = Field(3, ge=0, le=10, description="an unexpected touch in the air rises by clearance_mm and goes on, at most this often")
    press: PressParams = Field(default_factory=PressParams, description="how to press to the force after touching down")


def probe_position(rig: Rig) -> np.ndarray:
    return rig.robot.tcp_pose()[:3, 3].copy()


class ContactLost(RuntimeError):
    """The probe found no body below it, or could not reach the target force."""


def touch_down(rig: Rig, p: PressParams) -> tuple[float, int]:
    """Zero the sensor in the air, descend until contact, press to the target force.

    Returns the averaged force and the press steps taken; raises ContactLost.
    """
    robot = rig.robot
    robot.settle(p.average_s)
    robot.zero_force_sensor()
    if not robot.move_until_contact(DOWN, p.descend_speed_mm_s, p.contact_threshold_n, p.max_descend_mm):
        raise ContactLost(f"no contact within {p.max_descend_mm:g} mm below {np.round(probe_position(rig), 1).tolist()}")
    return pressed(rig, p)


def pressed(rig: Rig, p: PressParams) -> tuple[float, int]:
    """After touching: press to the target force; (force, steps) or ContactLost."""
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


def known_surface(ctx: Context) -> BodySurface | None:
    """The body's top as known now: the camera's (Contact) and, once registered, the CT skin, the higher per cell."""
    camera, ct = ctx.get("body_surface", None), ctx.get("ct_skin", None)
    return ct if camera is None else camera.higher(ct)


class BodyMoves:
    """One state's moves between points on the body (paper: the probe stays pointing down).

    :meth:`to` is the transfer every liver state moves by. A point closer than
    ``max_slide_mm`` is reached sliding in contact with the force held, following the mapped
    surface's rise, as long as the surface along the straight path stays within ``band_mm``
    of the line between its ends and on the body, and the probe is where the map puts the body
    (not ``search_below_mm`` under it). Any other move lifts straight up to
    ``clearance_mm`` above the highest mapped surface under the probe's footprint along the
    whole path, zeroes the force sensor in the air, travels as a guarded move (a touch stops
    it: it rises by ``clearance_mm`` and goes on), descends fast to ``approach_mm`` above the
    mapped surface at the goal and slowly from there until contact (a touch on the fast part
    is checked: it backs off, zeroes the sensor and comes down slowly; touched again, it is an
    early contact, else the sensor's drift read as force and the descent goes on), and presses
    to the force. No contact within ``search_below_mm`` below the map raises :class:`ContactLost`.
    """

    def __init__(self, ctx: Context, motion: MotionParams) -> None:
        self.rig = ctx.require(Rig)
        self.motion = motion
        self.surface = known_surface(ctx)
        self.log = transfer_log(ctx)
        self.state = ctx.state_name or "-"

    def to(self, x_mm: float, y_mm: float) -> None:
        """Bring the probe to (x, y) on the body at the contact force."""
        m = self.motion
        robot = self.rig.robot
        start = probe_position(self.rig)
        goal = np.array([x_mm, y_mm], dtype=float)
        touching = float(np.linalg.norm(robot.contact_force_n())) > m.press.contact_threshold_n
        if touching and float(np.hypot(*(goal - start[:2]))) <= m.max_slide_mm and self._where_mapped(start):
            rise = slide_rise_mm(self.surface, start[:2], goal, m.band_mm)
            if rise is not None:
                with self.log.measure(self.state, "slide"):
                    goal_pose = probe_down_pose(np.array([x_mm, y_mm, start[2] + rise]))
                    robot.move_linear(goal_pose, m.speed_mm_s, m.accel_mm_s2, hold_force=m.force if m.hold_force else None)
                return
        self.land(x_mm, y_mm)

    def land(self, x_mm: float, y_mm: float) -> tuple[float, int]:
        """Lift, travel and come down onto (x, y) by the map (the lifted move of :meth:`to`); the pressed (force, steps)."""
        if self.surface is None:
            raise ContactLost("no body surface to clear (Contact maps it with the camera): refusing to move in the air")
        with self.log.measure(self.state, "lift") as stats:
            return self._lift_travel_press(probe_position(self.rig), np.array([x_mm, y_mm], dtype=float), stats)

    def _where_mapped(self, here: np.ndarray) -> bool:
        """The probe in contact is not ``search_below_mm`` under the mapped surface at its position.

        Where it is, the map is wrong: the body moved since it was mapped (on the hard profile's wet
        table seed 6202's phantom slipped 24 mm under the presses on a steep flank, and the probe,
        following the flank down, stood 50 mm under the map with its tip against the side). A slide
        that follows the map's rise back towards the crown then pushes sideways into the body
        (36.7 N there): such a move lifts and comes down instead.
        """
        if self.surface is None:
            return True
        mapped = float(self.surface.heights_at_mm(here[:2])[0])
        return not np.isfinite(mapped) or float(here[2]) >= mapped - self.motion.search_below_mm

    def clear_body(self) -> None:
        """Lift straight up to ``clearance_mm`` above the mapped body's crown: any straight move from there clears it."""
        if self.surface is None:
            raise ContactLost("no body surface to clear (Contact maps it with the camera)")
        here = probe_position(self.rig)
        z = max(self.surface.top_mm() + self.motion.clearance_mm, float(here[2]))
        self.rig.robot.move_linear(probe_down_pose(np.array([here[0], here[1], z])), self.motion.air_speed_mm_s, self.motion.accel_mm_s2)

    def _lift_travel_press(self, start: np.ndarray, goal: np.ndarray, stats: "TransferStats") -> tuple[float, int]:
        m, p, surface = self.motion, self.motion.press, self.surface
        assert surface is not None
        robot = self.rig.robot
        air = (m.air_speed_mm_s, m.accel_mm_s2)
        under = surface.path_heights_mm(start[:2], goal, m.footprint_mm)
        top = float(np.nanmax(under)) if np.isfinite(under).any() else surface.top_mm()
        z_air = max(top + m.clearance_mm, float(start[2]))
        robot.move_linear(probe_down_pose(np.array([start[0], start[1], z_air])), *air)
        robot.settle(p.average_s)
        robot.zero_force_sensor()
        for _ in range(m.max_rises + 1):
            here = probe_position(self.rig)
            left = goal - here[:2]
            distance = float(np.hypot(*left))
            touched = distance > 0.05 and robot.move_until_contact(np.array([*(left / distance), 0.0]), m.air_speed_mm_s, p.contact_threshold_n, distance)
            quiet = float(np.linalg.norm(robot.contact_force_n())) <= p.contact_threshold_n
            if not touched and (quiet or average_force_n(self.rig, p.average_s) <= p.contact_threshold_n):
                break  # one sample over the threshold is the sensor's noise (0.8 N per axis on hard) unless the average agrees
            stats.air_touches += 1  # the body is higher than mapped here: rise and go on
            z_air = probe_position(self.rig)[2] + m.clearance_mm
            robot.move_linear(probe_down_pose(np.array([*probe_position(self.rig)[:2], z_air])), *air)
            robot.settle(p.average_s)
            robot.zero_force_sensor()
        else:
            raise ContactLost(f"touched the body {m.max_rises + 1} times in the air on the way to {np.round(goal, 1).tolist()}")
        robot.move_linear(probe_down_pose(np.array([goal[0], goal[1], z_air])), *air)
        self._descend(goal, z_air, stats)
        return pressed(self.rig, p)

    def _descend(self, goal: np.ndarray, z_air: float, stats: "TransferStats") -> None:
        """From the travel height over ``goal`` down to contact: fast to ``approach_mm`` above the mapped surface, slowly from there.

        A touch on the fast part is checked before anything presses from it (:meth:`_touch_confirmed`):
        the sensor was zeroed before the travel, and on a long way down (SurfaceRegister's, from the
        camera view 300 mm above the body) its drift and noise can add up to the touch-down threshold in
        the air (the hard profile's seed 6200 stopped 247 mm above the body and pressed 100 steps into air).
        """
        m, p = self.motion, self.motion.press
        assert self.surface is not None
        robot = self.rig.robot
        mapped = float(self.surface.heights_at_mm(goal)[0])
        if not np.isfinite(mapped):
            mapped = z_air - m.clearance_mm  # off the map: search from clearance_mm below the travel height
        z_from = z_air
        for _ in range(m.max_rises + 1):
            fast = z_from - (mapped + m.approach_mm)
            if not (fast > 0.5 and robot.move_until_contact(DOWN, m.air_speed_mm_s, p.contact_threshold_n, fast)):
                break
            if self._touch_confirmed():
                stats.early_contacts += 1  # the body is above where the map says: pressed from where it was touched again
                return
            stats.false_touches += 1  # nothing there: on down from here, on the fresh zero
            z_from = float(probe_position(self.rig)[2])
        else:
            raise ContactLost(f"{m.max_rises + 1} touches on the way down to {np.round(goal, 1).tolist()} that the slow approach did not find again")
        slow = probe_position(self.rig)[2] - (mapped - m.search_below_mm)
        if not robot.move_until_contact(DOWN, p.descend_speed_mm_s, p.contact_threshold_n, slow):
            stats.missed_contacts += 1
            raise ContactLost(f"no contact within {m.search_below_mm:g} mm below the mapped surface ({mapped:.1f} mm) at {np.round(goal, 1).tolist()}")

    def _touch_confirmed(self) -> bool:
        """After a touch on the fast part: back off ``approach_mm``, zero the sensor there, come down slowly over twice that.

        A touch at the threshold is at most a few mm deep (2 N is 1.9 mm into the hard profile's
        softest tissue), so the back-off leaves the body and the zero is taken in the air. True:
        touched again (the body is there; the probe stops at the threshold, as after the slow part).
        False: no body where the fast part stopped; the probe is in the air on a fresh zero.
        """
        m, p = self.motion, self.motion.press
        robot = self.rig.robot
        robot.move_linear(probe_down_pose(probe_position(self.rig) + np.array([0.0, 0.0, m.approach_mm])), m.air_speed_mm_s, m.accel_mm_s2)
        robot.settle(p.average_s)
        robot.zero_force_sensor()
        return robot.move_until_contact(DOWN, p.descend_speed_mm_s, p.contact_threshold_n, 2.0 * m.approach_mm)


def slide_rise_mm(surface: BodySurface | None, a_xy: np.ndarray, b_xy: np.ndarray, band_mm: float) -> float | None:
    """How much the surface rises from a to b if a slide can follow it; None if the path leaves the body's band.

    Without a map the slide keeps its height (the force hold follows the surface).
    """
    if surface is None:
        return 0.0
    h = surface.path_heights_mm(a_xy, b_xy, 0.0)
    if not np.isfinite(h).all():
        return None  # off the body (or unseen) somewhere along the path
    line = np.linspace(h[0], h[-1], len(h))
    if float(np.max(np.abs(h - line))) > band_mm:
        return None
    return float(h[-1] - h[0])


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


def average_force_n(rig: Rig, seconds: float, samples: int = 10) -> float:
    """Norm of the zeroed contact force, averaged over ``seconds``.

    The norm, not the axial component: on a sloped flank the body pushes along its normal, and
    the norm is what the tissue feels, what the force hold holds and what the force watchdog
    limits (pressing 20 N along the probe axis on a 60 degree flank is a 40 N push).
    """
    total = 0.0
    for _ in range(samples):
        rig.robot.settle(seconds / samples)
        total += float(np.linalg.norm(rig.robot.contact_force_n()))
    return total / samples
