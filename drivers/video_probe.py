"""Ultrasound frames from an OpenCV capture: :class:`liverfsm.drivers.base.Probe`.

The Vscan Air (or any scanner) reaches the PC as video: a capture device, a stream URL (a
phone mirror) or a file. A background thread reads it as fast as it delivers, stamps every
frame on the mission clock and records the robot's pose and force *at that moment*, so a
frame is never paired with a stale pose (the authors' code read a buffered capture). A
convex probe's frame is cropped to the calibration's ``us_crop`` and everything outside its
``us_fan`` is blacked out: the scanner app's overlays (depth scale, icons, text) around the
fan never reach a segmenter. Each
frame, and a 10 Hz heartbeat while none comes, hands a :class:`ProbeTick` to the watchdogs,
so a frozen feed trips the frame-stall monitor even while nobody asks for frames.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock, WallClock
from liverfsm.drivers.base import Calibration, ProbeTick, Robot, UsFrame
from liverfsm.fan import frame_mask
from liverfsm.watchdog import Watchdogs

HEARTBEAT_S = 0.1


class ProbeError(RuntimeError):
    """The capture cannot be opened, or no new frame came in time (a stalled feed)."""


class VideoProbeSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    source: int | str = Field(..., description="capture device index, video file path or stream URL")
    crop: tuple[int, int, int, int] | None = Field(None, description="x, y, w, h; None: the calibration's us_crop")
    frame_timeout_s: float = Field(1.0, gt=0, description="frame() waits this long for a newer frame, then raises")
    pace_file: bool = Field(True, description="deliver a file's frames at its frame rate, like a live feed")
    loop_file: bool = Field(False, description="restart a file at its end instead of stalling")
    open_timeout_s: float = Field(5.0, gt=0, description="the first frame must arrive within this")


class VideoProbe:
    """:class:`liverfsm.drivers.base.Probe` on ``cv2.VideoCapture`` with a reader thread."""

    def __init__(
        self,
        settings: VideoProbeSettings,
        calibration: Calibration | None = None,
        clock: Clock | None = None,
        robot: Robot | None = None,
        watchdogs: Watchdogs | None = None,
        scope: CancelScope | None = None,
    ) -> None:
        self.settings = settings
        self.calibration = calibration or Calibration()
        self.clock: Clock = clock or WallClock()
        self.robot = robot
        self.watchdogs = watchdogs
        self.scope = scope
        self.crop = settings.crop if settings.crop is not None else self.calibration.us_crop
        self._cap: Any = None  # cv2.VideoCapture once open
        self._cond = threading.Condition()
        self._newest: UsFrame | None = None
        self._ended = False
        self._error: str | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.frames_read = 0
        self.source_fps = 0.0

    @property
    def is_file(self) -> bool:
        return isinstance(self.settings.source, str) and Path(self.settings.source).is_file()

    def open(self) -> None:
        import cv2

        src = self.settings.source
        if isinstance(src, str) and "://" not in src and not Path(src).exists():
            raise ProbeError(f"probe video {src} not found")
        cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            raise ProbeError(f"cannot open the probe capture {src!r}")
        self._cap = cap
        self.source_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._read_loop, name="probe-reader", daemon=True),
            threading.Thread(target=self._heartbeat, name="probe-heartbeat", daemon=True),
        ]
        for t in self._threads:
            t.start()
        with self._cond:
            if not self._cond.wait_for(lambda: self._newest is not None or self._ended, self.settings.open_timeout_s):
                self.close()
                raise ProbeError(f"no frame from the probe capture {src!r} within {self.settings.open_timeout_s:g} s")
        if self._newest is None:
            self.close()
            raise ProbeError(f"the probe capture {src!r} delivered no frame ({self._error or 'empty'})")

    def _read_loop(self) -> None:
        import cv2

        cap = self._cap
        period = 1.0 / self.source_fps if (self.is_file and self.settings.pace_file and self.source_fps > 0) else 0.0
        next_t = time.monotonic()
        while not self._stop.is_set():
            ok, image = cap.read()
            if not ok:
                if self.is_file and self.settings.loop_file:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                with self._cond:
                    self._ended = True
                    self._error = "end of the video" if self.is_file else "the capture stopped delivering"
                    self._cond.notify_all()
                return
            if period:
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
            try:
                frame = self._make_frame(image)
            except ProbeError as e:
                with self._cond:
                    self._ended = True
                    self._error = str(e)
                    self._cond.notify_all()
                return
            with self._cond:
                self._newest = frame
                self.frames_read += 1
                self._cond.notify_all()
            self._tick(frame)

    def _make_frame(self, image: np.ndarray) -> UsFrame:
        import cv2

        t_s = self.clock.now()
        # the pose and force at capture, read right after the frame arrived
        T = self.robot.tcp_pose() if self.robot is not None else np.eye(4)
        force = float(np.linalg.norm(self.robot.contact_force_n())) if self.robot is not None else 0.0
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        if self.crop is not None:
            x, y, w, h = self.crop
            if x < 0 or y < 0 or x + w > gray.shape[1] or y + h > gray.shape[0]:
                raise ProbeError(f"crop {self.crop} lies outside the {gray.shape[1]}x{gray.shape[0]} video")
            gray = gray[y : y + h, x : x + w]
        image = np.array(gray, dtype=np.uint8, order="C")
        row_mm, col_mm = self.calibration.us_spacing_mm
        spacing = (float(row_mm), float(col_mm))
        fan = self.calibration.us_fan
        if fan is not None:
            image[~frame_mask(fan, image.shape, spacing)] = 0
        return UsFrame(image=image, spacing_mm=spacing, t_s=t_s, T_base_from_probe=T, force_n=force, fan=fan)

    def _tick(self, frame: UsFrame | None) -> None:
        if self.watchdogs is None:
            return
        newest = frame or self._newest
        if newest is None:
            return
        self.watchdogs.tick(ProbeTick(self.clock.now(), newest.t_s, float(newest.image.mean())))

    def _heartbeat(self) -> None:
        """While no frame arrives, keep telling the watchdogs how old the newest one is."""
        while not self._stop.wait(HEARTBEAT_S):
            newest = self._newest
            if newest is not None and self.clock.now() - newest.t_s >= HEARTBEAT_S:
                self._tick(None)

    def frame(self, newer_than_s: float | None = None) -> UsFrame:
        """The newest frame captured after ``newer_than_s`` (mission clock), waiting up to ``frame_timeout_s``."""
        deadline = time.monotonic() + self.settings.frame_timeout_s
        with self._cond:
            while True:
                if self.scope is not None:
                    self.scope.check()
                f = self._newest
                if f is not None and (newer_than_s is None or f.t_s > newer_than_s):
                    return f
                if self._ended:
                    raise ProbeError(f"probe feed ended: {self._error}")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    age = self.clock.now() - f.t_s if f is not None else float("inf")
                    raise ProbeError(f"no new probe frame for {self.settings.frame_timeout_s:g} s (newest is {age:.2f} s old): feed stalled")
                self._cond.wait(min(remaining, 0.05))

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        if self._cap is not None:
            self._cap.release()
            self._cap = None
