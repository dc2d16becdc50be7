"""The twin's camera and probe on a real (or fake) robot: hardware-in-the-loop sensors.

With ``drivers.camera: {twin: {seed, profile}}`` (or ``drivers.probe``) the hardware backend
drives the arm through ur_rtde while the RGB-D camera and the ultrasound are rendered from the
digital twin's world of that seed and profile, at the pose the robot driver reports. The
world is the one ``liverfsm sim-ur --seed N --profile P`` serves (both build the sim backend's
trial with :func:`liverfsm.drivers.sim.backend.make_sim_rig`), so the fake controller's
contact model and the images agree on where the body is and on the tool error.

The sim's own :class:`SimCamera` and :class:`SimProbe` do the rendering; only where the probe
truly is comes from the robot: :class:`TwinArmView`. What the twin cannot know from a real
driver is the arm's per-move repeatability offset (about 0.1 mm), so it is left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock
from liverfsm.drivers.base import Calibration, Robot
from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig
from liverfsm.drivers.sim.sensors import SimCamera, SimProbe
from liverfsm.drivers.sim.faults import FaultSchedule
from liverfsm.drivers.sim.profile_names import DEFAULT_PROFILE, PROFILE_NAMES, ProfileName
from liverfsm.drivers.sim.truth import TwinTruth
from liverfsm.drivers.sim.world import SimWorld
from liverfsm.geometry import invert
from liverfsm.watchdog import Watchdogs


class TwinSpec(BaseModel):
    """Which twin world: the same seed and profile as the fake controller's ``sim-ur`` run."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    seed: int = Field(0, ge=0, description="the sim backend's trial (phantom, placement, tool error)")
    profile: ProfileName = Field(DEFAULT_PROFILE, description="difficulty profile: " + " | ".join(PROFILE_NAMES))

    def sim_settings(self) -> SimSettings:
        return SimSettings(seed=self.seed, profile=self.profile)


class TwinCameraSettings(BaseModel):
    """``drivers.camera: {twin: {seed, profile}}``: the twin's D405 at the robot's pose."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    twin: TwinSpec
    frame_time_s: float = Field(1.0 / 30.0, ge=0, le=1, description="time one capture takes (wall clock)")


class TwinProbeSettings(BaseModel):
    """``drivers.probe: {twin: {seed, profile}}``: the twin's B-mode probe at the robot's pose."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    twin: TwinSpec
    frame_rate_hz: float = Field(20.0, gt=0, le=200, description="rate the probe delivers frames at")
    max_wait_s: float = Field(5.0, gt=0, description="longest a read waits for a new frame")


class TwinArmView:
    """Where a robot driver's probe and camera truly are in the twin's world, and how hard it presses.

    The driver reports its TCP through the calibrated tool offset; the flange is the same
    physical thing in the twin, so the true probe is the flange with the twin's true offset:
    ``T_base_from_probe_true = T_base_from_tcp @ inv(T_flange_from_probe_cal) @ T_flange_from_probe_true``.
    The force that couples and compresses the tissue is the driver's measured TCP force.
    """

    def __init__(self, robot: Robot, world: SimWorld, calibration: Calibration) -> None:
        self.robot = robot
        self._T_tcp_from_true_probe = invert(np.asarray(calibration.T_flange_from_probe, dtype=float)) @ world.T_flange_from_probe

    def pose(self) -> np.ndarray:
        return self.robot.tcp_pose()

    def true_probe_pose(self) -> np.ndarray:
        return self.robot.tcp_pose() @ self._T_tcp_from_true_probe

    def contact_force_n(self) -> float:
        return float(np.linalg.norm(self.robot.contact_force_n()))


@dataclass
class TwinSensors:
    """The twin's camera and/or probe on ``robot`` (None where the device is real)."""

    world: SimWorld
    camera: SimCamera | None
    probe: SimProbe | None

    def truth(self) -> TwinTruth:
        """The twin's truth of this run (its world, and the real arm's pose as the twin sees it)."""
        if self.probe is None:
            raise ValueError("the twin's truth needs the twin's probe")
        return TwinTruth(self.world, self.probe)


def twin_spec_of(camera: BaseModel, probe: BaseModel) -> TwinSpec | None:
    """The one twin the camera and probe settings name (None: both are real devices).

    Both from the twin must be the same twin: one world, one body.
    """
    specs = [s.twin for s in (camera, probe) if isinstance(s, (TwinCameraSettings, TwinProbeSettings))]
    if not specs:
        return None
    if any(s != specs[0] for s in specs[1:]):
        raise ValueError(f"the camera's and the probe's twins differ ({specs[0]} vs {specs[1]}): one world, one seed and profile")
    return specs[0]


def make_twin_sensors(
    spec: TwinSpec,
    camera: BaseModel,
    probe: BaseModel,
    robot: Robot,
    calibration: Calibration,
    clock: Clock,
    scope: CancelScope,
    watchdogs: Watchdogs | None,
) -> TwinSensors:
    """Build the twin world of ``spec`` and its camera/probe for the settings that ask for the twin."""
    twin = make_sim_rig(spec.sim_settings(), CancelScope(), None)  # the world and renderers; its own robot is unused
    world = twin.world
    view = TwinArmView(robot, world, calibration)
    no_faults = FaultSchedule([])
    cam = None
    if isinstance(camera, TwinCameraSettings):
        sim_cam = twin.camera
        assert isinstance(sim_cam, SimCamera)
        cam = SimCamera(sim_cam.renderer, view, world, calibration, clock, scope, no_faults, camera.frame_time_s)
    us_probe = None
    if isinstance(probe, TwinProbeSettings):
        sim_probe = twin.probe
        assert isinstance(sim_probe, SimProbe)
        us_probe = SimProbe(
            sim_probe.us, robot, world, clock, scope, watchdogs, no_faults, probe.frame_rate_hz, probe.max_wait_s, arm=view
        )
    return TwinSensors(world, cam, us_probe)
