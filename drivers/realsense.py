"""The RealSense D405 on the end-effector: :class:`liverfsm.drivers.base.Camera` on pyrealsense2.

A live device is chosen by serial number; a recording (``.db3`` from pyrealsense2 2.59, or
an older ``.bag``) plays through the same pipeline, which is how the tests exercise this
driver without hardware. Depth is aligned to colour with ``rs.align``, converted from the
device's depth units to millimetres, and returned with the colour stream's intrinsics, so a
pixel of ``rgb`` and of ``depth_mm`` is the same ray.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from liverfsm.clock import Clock, WallClock
from liverfsm.drivers.base import Calibration, CameraIntrinsics, RgbdFrame, Robot


class CameraError(RuntimeError):
    """The camera cannot be opened or stopped delivering frames."""


class RealSenseSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    serial: str | None = Field(None, description="device serial number (None: the only connected device)")
    recording: Path | None = Field(None, description="play this .db3/.bag recording instead of a device")
    color_size: tuple[int, int] = Field((848, 480), description="live colour stream width, height")
    depth_size: tuple[int, int] = Field((848, 480), description="live depth stream width, height")
    fps: int = Field(30, gt=0)
    timeout_s: float = Field(2.0, gt=0, description="longest wait for one frameset")
    repeat_playback: bool = False

    @model_validator(mode="after")
    def _one_source(self) -> RealSenseSettings:
        if self.serial is not None and self.recording is not None:
            raise ValueError("give a camera serial or a recording, not both")
        return self


def intrinsics_from_rs(intr: Any) -> CameraIntrinsics:
    return CameraIntrinsics(width=intr.width, height=intr.height, fx=intr.fx, fy=intr.fy, cx=intr.ppx, cy=intr.ppy)


def deproject(intrinsics: CameraIntrinsics, u: np.ndarray, v: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
    """Pixels (u = column, v = row) at depths -> (..., 3) points in the optical frame (mm, z forward).

    The pinhole model of :class:`CameraIntrinsics` (the D405's colour stream reports no
    distortion); the same as ``rs2_deproject_pixel_to_point`` for a distortion-free stream.
    """
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    z = np.asarray(depth_mm, dtype=float)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=-1)


def depth_to_points(frame: RgbdFrame) -> np.ndarray:
    """(n, 3) optical-frame points (mm) of every valid depth pixel of a frame."""
    v, u = np.nonzero(frame.depth_mm > 0)
    return deproject(frame.intrinsics, u, v, frame.depth_mm[v, u])


class RealSenseCamera:
    """:class:`liverfsm.drivers.base.Camera` on a RealSense pipeline (device or recording).

    ``T_base_from_camera`` of each frame is the robot's TCP pose at capture composed with the
    calibration's ``T_tcp_from_camera`` when a robot is given, else identity.
    """

    def __init__(
        self,
        settings: RealSenseSettings,
        calibration: Calibration | None = None,
        robot: Robot | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.settings = settings
        self.calibration = calibration or Calibration()
        self.robot = robot
        self.clock: Clock = clock or WallClock()
        self._pipeline: Any = None
        self._align: Any = None
        self._depth_scale_mm = 1.0
        self._rs_intrinsics: Any = None
        self.serial: str = ""

    def open(self) -> None:
        import pyrealsense2 as rs

        s = self.settings
        config = rs.config()
        if s.recording is not None:
            if not Path(s.recording).is_file():
                raise CameraError(f"RealSense recording {s.recording} not found")
            config.enable_device_from_file(str(s.recording), repeat_playback=s.repeat_playback)
        else:
            devices = rs.context().query_devices()
            serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
            if not serials:
                raise CameraError("no RealSense camera connected")
            if s.serial is not None and s.serial not in serials:
                raise CameraError(f"RealSense camera {s.serial} not connected (found: {', '.join(serials)})")
            if s.serial is not None:
                config.enable_device(s.serial)
            config.enable_stream(rs.stream.color, s.color_size[0], s.color_size[1], rs.format.rgb8, s.fps)
            config.enable_stream(rs.stream.depth, s.depth_size[0], s.depth_size[1], rs.format.z16, s.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as e:
            raise CameraError(f"cannot start the RealSense pipeline: {e}") from None
        device = profile.get_device()
        if s.recording is not None:
            device.as_playback().set_real_time(False)  # tests and replays: every frame, no drops
        try:
            self.serial = device.get_info(rs.camera_info.serial_number)
        except RuntimeError:
            self.serial = ""
        self._depth_scale_mm = 1000.0 * device.first_depth_sensor().get_depth_scale()
        self._rs_intrinsics = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._align = rs.align(rs.stream.color)
        self._pipeline = pipeline

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._rs_intrinsics is None:
            raise CameraError("camera not open")
        return intrinsics_from_rs(self._rs_intrinsics)

    def capture(self) -> RgbdFrame:
        """The next colour frame with depth aligned to it, depth in mm (0 where invalid)."""
        if self._pipeline is None:
            raise CameraError("camera not open")
        try:
            frames = self._pipeline.wait_for_frames(int(self.settings.timeout_s * 1000))
        except RuntimeError as e:
            raise CameraError(f"no RealSense frames within {self.settings.timeout_s:g} s: {e}") from None
        t_s = self.clock.now()
        T_base_from_camera = np.eye(4)
        if self.robot is not None:
            T_base_from_camera = self.robot.tcp_pose() @ self.calibration.T_tcp_from_camera()
        aligned = self._align.process(frames)
        color = aligned.get_color_frame()
        depth = aligned.get_depth_frame()
        if not color or not depth:
            raise CameraError("a RealSense frameset without colour or depth")
        rgb = np.asanyarray(color.get_data()).copy()
        depth_mm = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self._depth_scale_mm)
        intr = intrinsics_from_rs(color.profile.as_video_stream_profile().get_intrinsics())
        return RgbdFrame(rgb=rgb, depth_mm=depth_mm, intrinsics=intr, t_s=t_s, T_base_from_camera=T_base_from_camera)

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass
            self._pipeline = None
