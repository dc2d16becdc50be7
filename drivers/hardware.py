"""The ``hardware`` backend: the paper's bench (UR5e, RealSense D405, the probe's video).

:class:`HardwareSettings` is the mission's ``drivers:`` section when ``backend: hardware``
(``drivers.robot.host``, ``drivers.camera.serial``, ``drivers.probe.source``,
``drivers.calibration_file``); :func:`make_hardware_rig` connects everything or nothing.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from liverfsm.backend import Backend, Resources, RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.clock import WallClock
from liverfsm.drivers.base import Calibration, Rig
from liverfsm.drivers.calibration import load_calibration
from liverfsm.drivers.realsense import RealSenseCamera, RealSenseSettings
from liverfsm.drivers.ur5e import UR5eRobot, UR5eSettings
from liverfsm.drivers.video_probe import VideoProbe, VideoProbeSettings
from liverfsm.watchdog import Watchdogs

log = logging.getLogger(__name__)


class HardwareSettings(BaseModel):
    """Everything the bench needs; speeds, timeouts and the reconnect policy live in ``robot``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    robot: UR5eSettings
    camera: RealSenseSettings = Field(default_factory=RealSenseSettings)
    probe: VideoProbeSettings = Field(default_factory=lambda: VideoProbeSettings(source=0))
    calibration_file: Path | None = Field(None, description="YAML/JSON calibration (None: the built-in nominal offsets)")


def load_settings_calibration(settings: HardwareSettings) -> Calibration:
    if settings.calibration_file is None:
        log.warning("no calibration file: using the nominal tool offsets and US spacing")
        return Calibration()
    return load_calibration(settings.calibration_file)


def make_hardware_rig(settings: HardwareSettings, scope: CancelScope, watchdogs: Watchdogs | None) -> Rig:
    """Connect the robot, then the camera and the probe (both see the robot's pose); all or nothing."""
    calibration = load_settings_calibration(settings)
    clock = WallClock()
    opened: list[Any] = []
    try:
        robot = UR5eRobot(settings.robot, scope, watchdogs, calibration, clock)
        robot.connect()
        opened.append(robot)
        camera = RealSenseCamera(settings.camera, calibration, robot, clock)
        camera.open()
        opened.append(camera)
        probe = VideoProbe(settings.probe, calibration, clock, robot, watchdogs, scope)
        probe.open()
        opened.append(probe)
    except BaseException:
        for part in reversed(opened):
            part.close()
        raise
    return Rig(robot=robot, camera=camera, probe=probe, clock=clock, calibration=calibration)


class HardwareResources(Resources):
    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.clock = rig.clock

    def snapshot(self) -> dict[str, Any]:
        return {"tcp_pose_mm": self.rig.robot.tcp_pose().tolist()}

    def close(self) -> None:
        self.rig.close()


class HardwareBackend(Backend):
    """UR5e over ur_rtde, RealSense over pyrealsense2, the probe over OpenCV; wall clock."""

    Settings = HardwareSettings
    description = "UR5e (ur_rtde), RealSense D405 (pyrealsense2), probe video (OpenCV); wall clock"

    @classmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        assert isinstance(settings, HardwareSettings)
        return HardwareResources(make_hardware_rig(settings, scope, watchdogs))
