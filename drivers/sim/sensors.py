"""The twin's sensors: the end-effector RGB-D camera and the B-mode probe.

Both render what the TRUE tool sees (calibration error applied) at the mission clock's
time and report the CALIBRATED geometry; the faults of the run's schedule black out,
freeze or empty their frames, and each frame ticks the watchdogs. :class:`ProbeTruth` is
what they render from: the sim's arm, or a view of a real arm's driver (hardware in the loop).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock
from liverfsm.drivers.base import Calibration, ProbeTick, RgbdFrame, Robot, UsFrame
from liverfsm.drivers.sim.camera_render import CameraRenderer
from liverfsm.drivers.sim.faults import FaultSchedule
from liverfsm.drivers.sim.ultrasound import UltrasoundSim, visible_labels
from liverfsm.drivers.sim.world import SimWorld
from liverfsm.geometry import invert
from liverfsm.watchdog import Watchdogs

class ProbeTruth(Protocol):
    """Where the probe really is and how hard it presses: what the twin's sensors render from.

    The sim's :class:`SimArm` is one; a view of a real arm's driver is another
    (:class:`liverfsm.drivers.twin_sensors.TwinArmView`), so the same camera and probe
    render the twin at a hardware robot's pose.
    """

    def pose(self) -> np.ndarray:
        """T_base_from_tcp as the robot reports it (the calibrated probe tip)."""

    def true_probe_pose(self) -> np.ndarray:
        """T_base_from_probe of the real tip (tool error applied)."""

    def contact_force_n(self) -> float:
        """Normal force on the probe (N): what couples and compresses the tissue."""


class SimCamera:
    """The end-effector RGB-D camera: renders from its TRUE pose, reports the CALIBRATED one.

    Capture time passes on the mission clock (virtual on the sim, wall time on hardware).
    """

    def __init__(
        self,
        renderer: CameraRenderer,
        arm: ProbeTruth,
        world: SimWorld,
        calibration: Calibration,
        clock: Clock,
        scope: CancelScope,
        faults: FaultSchedule,
        frame_time_s: float,
    ) -> None:
        self.renderer = renderer
        self.arm = arm
        self.world = world
        self.clock = clock
        self.scope = scope
        self.faults = faults
        self.frame_time_s = frame_time_s
        self._T_tcp_from_camera = calibration.T_tcp_from_camera()
        self._T_probe_from_camera_true = invert(world.T_flange_from_probe) @ world.T_flange_from_camera

    def true_pose(self) -> np.ndarray:
        """T_base_from_camera of the real camera (truth: calibration error and repeatability)."""
        return self.arm.true_probe_pose() @ self._T_probe_from_camera_true

    def capture(self) -> RgbdFrame:
        """One aligned colour + depth frame; ``T_base_from_camera`` from the calibrated offsets."""
        self.scope.check()
        self.clock.sleep(self.frame_time_s)
        now = self.clock.now()
        no_body = self.faults.active("no_body", now) is not None
        frame = self.renderer.render(self.true_pose(), self.world.T_base_from_phantom, t_s=now, show_body=not no_body)
        frame.t_s = now
        frame.T_base_from_camera = self.arm.pose() @ self._T_tcp_from_camera
        self.scope.check()
        return frame


class SimProbe:
    """The ultrasound probe: renders at the TRUE probe pose with the true contact force.

    Frames are captured at ``frame_rate_hz`` on the mission clock; a read that wants a frame
    newer than the newest lets time pass until the next capture. Every read hands the
    watchdogs a :class:`ProbeTick`. ``frame_freeze`` stops new captures (the read waits,
    ticking the watchdogs, and gives up after ``max_wait_s``); ``frame_dropout`` blacks the
    image out.

    ``robot`` gives the reported pose and force stamped on each frame; ``arm`` (default the
    SimRobot's arm) the true pose and force the image is rendered from. Waiting for a frame
    is ``clock.sleep``: virtual time on the sim, wall time when the robot is real.
    """

    def __init__(
        self,
        us: UltrasoundSim,
        robot: Robot,
        world: SimWorld,
        clock: Clock,
        scope: CancelScope,
        watchdogs: Watchdogs | None,
        faults: FaultSchedule,
        frame_rate_hz: float,
        max_wait_s: float,
        arm: ProbeTruth | None = None,
    ) -> None:
        self.us = us
        self.robot = robot
        self.arm: ProbeTruth = arm if arm is not None else robot.arm  # type: ignore[attr-defined]
        self.world = world
        self.clock = clock
        self.scope = scope
        self.watchdogs = watchdogs
        self.faults = faults
        self.period_s = 1.0 / frame_rate_hz
        self.max_wait_s = max_wait_s
        self._last: UsFrame | None = None
        self._frozen_since: float | None = None

    def frame(self, newer_than_s: float | None = None) -> UsFrame:
        """The newest frame captured after ``newer_than_s`` (mission clock), waiting if needed."""
        self.scope.check()
        waited = 0.0
        while True:
            now = self.clock.now()
            if self.faults.active("frame_freeze", now) is None:
                self._frozen_since = None
                break
            if self._frozen_since is None:
                self._frozen_since = now
            last = self._last
            if last is not None and (newer_than_s is None or last.t_s > newer_than_s):
                self._tick(now, last.t_s, last.image)
                return last
            stale_t = last.t_s if last is not None else self._frozen_since
            self._tick(now, stale_t, None)
            if waited >= self.max_wait_s:
                raise TimeoutError(f"probe: no new frame for {waited:.1f} s (feed frozen)")
            self.clock.sleep(self.period_s)
            waited += self.period_s
        t_cap = np.floor(self.clock.now() / self.period_s + 1e-9) * self.period_s
        if newer_than_s is not None and t_cap <= newer_than_s:
            t_next = (np.floor(newer_than_s / self.period_s + 1e-9) + 1) * self.period_s
            self.clock.sleep(max(0.0, t_next - self.clock.now()))
            t_cap = t_next
        t_cap = float(t_cap)
        last = self._last
        if last is not None and last.t_s == t_cap:
            self._tick(self.clock.now(), t_cap, last.image)
            return last
        image = self._render()
        if self.faults.active("frame_dropout", self.clock.now()) is not None:
            image = np.zeros_like(image)
        frame = UsFrame(
            image=image,
            spacing_mm=tuple(float(s) for s in self.us.spacing_mm),  # type: ignore[arg-type]
            t_s=t_cap,
            T_base_from_probe=self.robot.tcp_pose(),
            force_n=float(np.linalg.norm(self.robot.contact_force_n())),
            fan=self.us.fan,
        )
        self._last = frame
        self._tick(self.clock.now(), t_cap, image)
        return frame

    def label_image(self) -> np.ndarray:
        """Ground-truth labels of the plane at the probe's current true pose, as visible (evaluation only)."""
        T = self.arm.true_probe_pose()
        _, labels = self.us.render(
            self.world.base_to_phantom_T(T), self.arm.contact_force_n(), with_labels=True, drag_probe_mm=self._drag(T)
        )
        return visible_labels(labels, self.us.fan, self.us.spacing_mm)

    def _drag(self, T_base_from_probe: np.ndarray) -> tuple[float, float]:
        """The tissue drag at the face in the probe frame (x elevational, y lateral); none without a drag model."""
        drag = getattr(self.arm, "tissue_drag_mm", None)
        if drag is None:
            return (0.0, 0.0)
        d = np.asarray(T_base_from_probe, dtype=float)[:3, :3].T @ drag()
        return (float(d[0]), float(d[1]))

    def _render(self) -> np.ndarray:
        T = self.arm.true_probe_pose()
        image, _ = self.us.render(
            self.world.base_to_phantom_T(T), self.arm.contact_force_n(), with_labels=False, drag_probe_mm=self._drag(T)
        )
        return image

    def _tick(self, now: float, frame_t_s: float, image: np.ndarray | None) -> None:
        if self.watchdogs is not None:
            mean = float(image.mean()) if image is not None else 0.0
            self.watchdogs.tick(ProbeTick(now, frame_t_s, mean))
        self.scope.check()

    def close(self) -> None:
        self._last = None
