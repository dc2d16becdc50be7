"""A small rig whose geometry is known in closed form, for running the real states on it.

The robot is the twin's real arm (:class:`SimArm` under :class:`SimRobot`, noise-free so the
numbers are exact) over a flat elliptic slab of tissue; the camera and the probe are stubs
that render that geometry analytically from the arm's pose:

* :class:`EllipseCamera`: an RGB-D frame of the slab's top (a body-coloured ellipse at a
  known height) over a grey table, seen from the camera on the probe;
* :class:`VesselProbe`: a B-mode frame of uniform tissue with one anechoic vessel, a straight
  cylinder at a known base-frame position, cut by the probe's image plane; black while the
  probe is not pressed on the body (no coupling).

Nothing here is the thing under test: the states, the arm, the segmenter and the volume
stacking are the real ones. The rig carries no truth (``Rig.truth`` is None), as on hardware.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.context import Context
from liverfsm.drivers.base import Calibration, CameraIntrinsics, RgbdFrame, Rig, UsFrame
from liverfsm.drivers.monitors import ForceLimit, ForceLimitParams
from liverfsm.drivers.sim.arm import ArmParams, SimArm
from liverfsm.drivers.sim.camera_render import CameraRenderParams
from liverfsm.drivers.sim.robot import SimRobot
from liverfsm.geometry import T_probe_from_image, apply, probe_down_pose
from liverfsm.plugin import State
from liverfsm.states.body_surface import BodySurface
from liverfsm.states.motion import PressParams, touch_down
from liverfsm.watchdog import Watchdogs

# the twin's arm without sensor noise, bias, drift or repeatability: every number is exact
QUIET = ArmParams(force_noise_n=0.0, torque_noise_nmm=0.0, force_bias_n=0.0, force_drift_n_per_sqrt_s=0.0, repeatability_mm=0.0)
TABLE_Z_MM = 0.0


@dataclass(frozen=True)
class EllipticSlab:
    """A block of tissue with a flat top at ``top_mm`` over an ellipse (axes along base x and y); table elsewhere."""

    top_mm: float = 100.0
    centre_xy_mm: tuple[float, float] = (460.0, 40.0)
    semi_axes_mm: tuple[float, float] = (120.0, 80.0)

    def inside(self, x_mm: Any, y_mm: Any) -> Any:
        (cx, cy), (a, b) = self.centre_xy_mm, self.semi_axes_mm
        return ((np.asarray(x_mm, dtype=float) - cx) / a) ** 2 + ((np.asarray(y_mm, dtype=float) - cy) / b) ** 2 < 1.0

    def surface_z_mm(self, x_mm: Any, y_mm: Any) -> Any:
        return np.where(self.inside(x_mm, y_mm), self.top_mm, np.nan)

    def map(self, cell_mm: float = 5.0) -> BodySurface:
        """The slab's top as a body-surface map (what Contact's camera would give), sampled every millimetre."""
        (cx, cy), (a, b) = self.centre_xy_mm, self.semi_axes_mm
        x, y = np.meshgrid(np.arange(cx - a, cx + a, 1.0), np.arange(cy - b, cy + b, 1.0), indexing="ij")
        on = self.inside(x, y)
        points = np.stack([x[on], y[on], np.full(int(on.sum()), self.top_mm)], axis=1)
        return BodySurface.from_points(points, "test", cell_mm)


class EllipseCamera:
    """The RGB-D camera on the probe, looking at slabs' tops (none: the bare table).

    Every pixel's ray is cast from the camera's pose (the arm's TCP and the calibration) to
    the plane of each slab's top, the highest first: inside its ellipse it is body-coloured
    at that depth, otherwise it goes on to the next and at last to the grey table. Colours
    and intrinsics are the twin's camera's.
    """

    def __init__(self, robot: SimRobot, calibration: Calibration, bodies: Sequence[EllipticSlab]) -> None:
        self.robot, self.calibration = robot, calibration
        self.bodies = sorted(bodies, key=lambda b: -b.top_mm)
        params = CameraRenderParams()
        self.intrinsics: CameraIntrinsics = params.intrinsics()
        self.body_rgb, self.table_rgb = params.body_rgb, params.table_rgb
        self.frames: list[RgbdFrame] = []  # every frame captured, in order

    def pose(self) -> np.ndarray:
        """T_base_from_camera now."""
        return self.robot.tcp_pose() @ self.calibration.T_tcp_from_camera()

    def capture(self) -> RgbdFrame:
        k = self.intrinsics
        T = self.pose()
        v, u = np.mgrid[0 : k.height, 0 : k.width].astype(float)
        rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)  # per unit camera depth
        d = rays @ T[:3, :3].T  # base frame
        o = T[:3, 3]
        rgb = np.empty((k.height, k.width, 3), np.uint8)
        rgb[...] = self.table_rgb
        depth = (TABLE_Z_MM - o[2]) / d[..., 2]  # camera depth of the table along each ray
        free = np.ones(depth.shape, bool)  # rays that hit no higher slab
        for body in self.bodies:
            t_top = (body.top_mm - o[2]) / d[..., 2]
            hit = o + t_top[..., None] * d
            on = free & body.inside(hit[..., 0], hit[..., 1])
            rgb[on] = self.body_rgb
            depth = np.where(on, t_top, depth)
            free &= ~on
        frame = RgbdFrame(rgb=rgb, depth_mm=depth.astype(np.float32), intrinsics=k, t_s=self.robot.clock.now(), T_base_from_camera=T)
        self.frames.append(frame)
        return frame


@dataclass(frozen=True)
class Vessel:
    """A straight anechoic cylinder through ``point_mm`` along ``direction`` (base frame)."""

    point_mm: tuple[float, float, float]
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    radius_mm: float = 5.0

    def axis(self) -> np.ndarray:
        a = np.asarray(self.direction, dtype=float)
        return a / np.linalg.norm(a)

    def distance_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """Distance of base-frame points (..., 3) from the vessel's axis."""
        r = np.asarray(points_mm, dtype=float) - np.asarray(self.point_mm)
        return np.linalg.norm(r - (r @ self.axis())[..., None] * self.axis(), axis=-1)


@dataclass
class VesselProbe:
    """A linear probe at 20 Hz on the mission clock: tissue grey with the vessel's cross-section black.

    Rendered at the arm's true probe pose; black while the true contact force is below
    ``coupling_n`` (the face is not coupled to the skin). Each frame is stamped with the
    reported pose and the zeroed force norm, as the drivers do; ``poses`` keeps the reported
    pose of every frame delivered.
    """

    robot: SimRobot
    vessel: Vessel
    others: tuple[Vessel, ...] = ()  # more vessels in the same tissue
    shape: tuple[int, int] = (120, 128)  # rows x cols at 0.5 mm: 60 mm deep, 64 mm wide
    spacing_mm: tuple[float, float] = (0.5, 0.5)
    tissue_level: int = 120
    lumen_level: int = 12
    coupling_n: float = 1.0
    period_s: float = 0.05
    poses: list[np.ndarray] = field(default_factory=list)

    def pixel_points_mm(self, T_base_from_probe: np.ndarray) -> np.ndarray:
        """(rows, cols, 3) base-frame position of every pixel centre of a frame taken at that pose."""
        rows, cols = self.shape
        r, c = np.mgrid[0:rows, 0:cols].astype(float)
        idx = np.stack([c, r, np.zeros_like(c)], axis=-1)
        return apply(T_base_from_probe @ T_probe_from_image(self.shape, self.spacing_mm), idx)

    def frame(self, newer_than_s: float | None = None) -> UsFrame:
        clock = self.robot.clock
        t_cap = np.floor(clock.now() / self.period_s + 1e-9) * self.period_s
        if newer_than_s is not None and t_cap <= newer_than_s:
            t_cap = (np.floor(newer_than_s / self.period_s + 1e-9) + 1) * self.period_s
            clock.sleep(max(0.0, t_cap - clock.now()))
        arm = self.robot.arm
        image = np.zeros(self.shape, np.uint8)
        if arm.contact_force_n() >= self.coupling_n:
            points = self.pixel_points_mm(arm.true_probe_pose())
            lumen = np.zeros(self.shape, bool)
            for vessel in (self.vessel, *self.others):
                lumen |= vessel.distance_mm(points) <= vessel.radius_mm
            image[...] = self.tissue_level
            image[lumen] = self.lumen_level
        T = self.robot.tcp_pose()
        self.poses.append(T)
        force = float(np.linalg.norm(self.robot.contact_force_n()))
        return UsFrame(image=image, spacing_mm=self.spacing_mm, t_s=float(t_cap), T_base_from_probe=T, force_n=force)


class BareTable:
    """No body anywhere: the table is the only thing to touch."""

    def surface_z_mm(self, x_mm: Any, y_mm: Any) -> Any:
        return np.full(np.broadcast(np.asarray(x_mm), np.asarray(y_mm)).shape, np.nan)


@dataclass
class StubRig:
    rig: Rig
    arm: SimArm
    camera: EllipseCamera
    probe: VesselProbe
    scope: CancelScope


def stub_rig(
    body: EllipticSlab | None,
    start_mm: tuple[float, float, float],
    camera_bodies: Sequence[EllipticSlab] | None = None,
    vessel: Vessel | Sequence[Vessel] | None = None,
) -> StubRig:
    """The twin's arm over ``body`` (None: the bare table) with the probe at ``start_mm``, pointing down.

    The camera shows ``camera_bodies`` (default: the slab); the probe images ``vessel``, one
    or several (default: none in reach). The mission's force watchdog (45 N) watches every tick.
    """
    arm = SimArm(body if body is not None else BareTable(), QUIET, 0, probe_down_pose(np.array(start_mm, dtype=float)), table_z_mm=TABLE_Z_MM)
    clock, scope = VirtualClock(), CancelScope()
    robot = SimRobot(arm, clock, scope, Watchdogs([ForceLimit("force", ForceLimitParams())], scope))
    clock.run_during_computation(robot.hold)  # as the twin: the arm holds and is watched while a state computes
    calibration = Calibration()
    shown = camera_bodies if camera_bodies is not None else [] if body is None else [body]
    camera = EllipseCamera(robot, calibration, shown)
    vessels = [Vessel((0.0, 0.0, -1000.0))] if vessel is None else [vessel] if isinstance(vessel, Vessel) else list(vessel)
    probe = VesselProbe(robot, vessels[0], tuple(vessels[1:]))
    rig = Rig(robot=robot, camera=camera, probe=probe, clock=clock, calibration=calibration)
    return StubRig(rig, arm, camera, probe, scope)


def pressed_on(rig: Rig, press: PressParams | None = None) -> float:
    """Touch down straight below the probe (the state before Centralize and Acquire); the force reached."""
    force, _ = touch_down(rig, press or PressParams())
    return force


def run_state(state: State[Any], stub: StubRig, values: dict[str, Any] | None = None) -> tuple[str, Context]:
    """Run the real state on the rig as the engine does: bound to its name and its declared writes."""
    ctx = Context(stub.rig.clock, stub.scope, resources=stub.rig, values=values)
    ctx.bind(state.name, state.writes, attempt=1)
    outcome = state.run(ctx)
    assert outcome in state.outcomes
    return outcome, ctx
