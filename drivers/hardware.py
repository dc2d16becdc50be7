"""The ``hardware`` backend: the paper's bench (UR5e, RealSense D405, the probe's video).

:class:`HardwareSettings` is the mission's ``drivers:`` section when ``backend: hardware``
(``drivers.robot.host``, ``drivers.camera.serial``, ``drivers.probe.source``,
``drivers.calibration_file``); :func:`make_hardware_rig` connects everything or nothing.

For hardware-in-the-loop runs the camera and/or the probe may be the digital twin's instead
(``drivers.camera: {twin: {seed, profile}}``, likewise ``drivers.probe``): rendered at the
robot's reported pose from the world ``liverfsm sim-ur`` serves for that seed and profile
(:mod:`liverfsm.drivers.twin_sensors`). With both from the twin, the run's ``truth`` is that
world, so the summary reports the errors the sim would.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)

from liverfsm.backend import Backend, Resources, RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.clock import WallClock
from liverfsm.drivers.base import Calibration, Rig
from liverfsm.drivers.calibration import load_calibration
from liverfsm.drivers.realsense import RealSenseCamera, RealSenseSettings
from liverfsm.drivers.safety import install_safety_monitors
from liverfsm.drivers.twin_sensors import TwinCameraSettings, TwinProbeSettings, make_twin_sensors, twin_spec_of
from liverfsm.drivers.ur5e import UR5eRobot, UR5eSettings
from liverfsm.drivers.video_probe import VideoProbe, VideoProbeSettings
from liverfsm.watchdog import Watchdogs

log = logging.getLogger(__name__)


def _device_or_twin(value: Any) -> str:
    """``{twin: ...}`` picks the twin's sensor, anything else the real device's settings."""
    if isinstance(value, dict):
        return "twin" if "twin" in value else "device"
    return "twin" if isinstance(value, (TwinCameraSettings, TwinProbeSettings)) else "device"


CameraSettings = Annotated[
    Annotated[RealSenseSettings, Tag("device")] | Annotated[TwinCameraSettings, Tag("twin")],
    Discriminator(_device_or_twin),
]
ProbeSettings = Annotated[
    Annotated[VideoProbeSettings, Tag("device")] | Annotated[TwinProbeSettings, Tag("twin")],
    Discriminator(_device_or_twin),
]


class HardwareSettings(BaseModel):
    """Everything the bench needs; speeds, timeouts and the reconnect policy live in ``robot``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    robot: UR5eSettings
    camera: CameraSettings = Field(default_factory=RealSenseSettings, description="a RealSense, or {twin: {seed, profile}}")
    probe: ProbeSettings = Field(
        default_factory=lambda: VideoProbeSettings(source=0), description="a video capture, or {twin: {seed, profile}}"
    )
    calibration_file: Path | None = Field(None, description="YAML/JSON calibration (None: the built-in nominal offsets)")

    @field_validator("camera", "probe", mode="wrap")
    @classmethod
    def _untagged_errors(cls, value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        """Errors located as the file spells them (``camera.twin.seed``), without pydantic's union tag."""
        try:
            return handler(value)
        except ValidationError as exc:
            errors: list[Any] = []
            for err in exc.errors():
                loc = err["loc"][1:] if err["loc"][:1] in (("device",), ("twin",)) else err["loc"]
                detail = {"type": err["type"], "loc": loc, "input": err["input"]}
                if "ctx" in err:
                    detail["ctx"] = err["ctx"]
                errors.append(detail)
            raise ValidationError.from_exception_data(exc.title, errors) from None

    @model_validator(mode="after")
    def _one_twin(self) -> HardwareSettings:
        twin_spec_of(self.camera, self.probe)
        return self


def load_settings_calibration(settings: HardwareSettings) -> Calibration:
    if settings.calibration_file is None:
        log.warning("no calibration file: using the nominal tool offsets and US spacing")
        return Calibration()
    return load_calibration(settings.calibration_file)


def make_hardware_rig(settings: HardwareSettings, scope: CancelScope, watchdogs: Watchdogs | None) -> HardwareRig:
    """Connect the robot, then the camera and the probe (both see the robot's pose); all or nothing."""
    calibration = load_settings_calibration(settings)
    clock = WallClock()
    spec = twin_spec_of(settings.camera, settings.probe)
    opened: list[Any] = []
    truth = None
    try:
        robot = UR5eRobot(settings.robot, scope, watchdogs, calibration, clock)
        robot.connect()
        opened.append(robot)
        twin = None
        if spec is not None:
            twin = make_twin_sensors(spec, settings.camera, settings.probe, robot, calibration, clock, scope, watchdogs)
            if twin.camera is not None and twin.probe is not None:
                truth = twin.truth()  # the whole body is the twin's: its truth is this run's
        camera: Any
        probe: Any
        if twin is not None and twin.camera is not None:
            camera = twin.camera
        else:
            assert isinstance(settings.camera, RealSenseSettings)
            camera = RealSenseCamera(settings.camera, calibration, robot, clock)
            camera.open()
            opened.append(camera)
        if twin is not None and twin.probe is not None:
            probe = twin.probe
        else:
            assert isinstance(settings.probe, VideoProbeSettings)
            probe = VideoProbe(settings.probe, calibration, clock, robot, watchdogs, scope)
            probe.open()
            opened.append(probe)
    except BaseException:
        for part in reversed(opened):
            part.close()
        raise
    return HardwareRig(robot=robot, camera=camera, probe=probe, clock=clock, calibration=calibration, truth=truth)


@dataclass
class HardwareRig(Rig):
    """The bench's :class:`Rig`, also the engine's backend resources (states take it as their rig, as on the sim)."""

    def on_state(self, name: str) -> None:
        """Nothing on the bench fires on a state change."""

    def default_inputs(self) -> dict[str, Any]:
        """None: a bench mission names its CT, HV annotation and targets."""
        return {}

    def snapshot(self) -> dict[str, Any]:
        return {"tcp_pose_mm": self.robot.tcp_pose().tolist()}

    def restore(self, snapshot: dict[str, Any]) -> None:
        """A resumed bench run starts where the arm is: nothing to put back."""


class HardwareBackend(Backend):
    """UR5e over ur_rtde, RealSense over pyrealsense2, the probe over OpenCV; wall clock."""

    Settings = HardwareSettings
    description = "UR5e (ur_rtde), RealSense D405 (pyrealsense2), probe video (OpenCV); wall clock"

    @classmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        """The rig, with the hard safety monitors appended after the mission's (as the sim does)."""
        assert isinstance(settings, HardwareSettings)
        install_safety_monitors(watchdogs)
        return make_hardware_rig(settings, scope, watchdogs)  # type: ignore[return-value]
