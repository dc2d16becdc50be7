"""Driver interfaces: what a state may use to move the robot and read sensors.

States see only these protocols, so one plugin runs on the sim and on hardware. Units are
millimetres, newtons and seconds; poses are 4x4 matrices named ``T_to_from_from``. Every
blocking call checks the cancel scope of the running state and raises
:class:`liverfsm.cancel.Cancelled` once it is cancelled, and every motion reports each
control tick to the run's :class:`liverfsm.watchdog.Watchdogs`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.clock import Clock
from liverfsm.drivers.safety import MAX_CONTACT_FORCE_N
from liverfsm.fan import FanGeometry, frame_mask


@dataclass(slots=True)
class RobotTick:
    """What the robot hands the watchdogs on each control tick (kept cheap: 500 Hz)."""

    t_s: float
    tcp_mm: np.ndarray  # (3,) probe tip in the base frame
    force_n: np.ndarray  # (3,) contact force on the probe, base frame, zeroed reading
    speed_mm_s: float
    in_contact: bool


@dataclass(slots=True)
class ProbeTick:
    """What the probe hands the watchdogs per delivered frame (stall and dropout monitors)."""

    t_s: float
    frame_t_s: float  # capture time of the newest frame
    mean_intensity: float


@dataclass(slots=True)
class UsFrame:
    """One B-mode frame: rows are depth (row 0 at the transducer), columns are lateral.

    Column ``cols/2`` lies under the transducer centre; the image plane is the probe's
    y-z plane. ``T_base_from_probe`` is the probe pose when the frame was captured.
    ``fan`` is a curvilinear probe's field of view (pixels outside it carry no signal);
    None for a linear probe, whose whole frame is signal.
    """

    image: np.ndarray  # (rows, cols) uint8
    spacing_mm: tuple[float, float]  # (row, col)
    t_s: float
    T_base_from_probe: np.ndarray  # 4x4
    force_n: float = 0.0
    fan: FanGeometry | None = None

    def signal_mask(self) -> np.ndarray:
        """(rows, cols) bool: the pixels that carry signal (inside the fan)."""
        return frame_mask(self.fan, self.image.shape, self.spacing_mm)


@dataclass(slots=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(slots=True)
class RgbdFrame:
    """Colour and depth aligned to colour, in the camera's optical frame (z forward)."""

    rgb: np.ndarray  # (h, w, 3) uint8, RGB order
    depth_mm: np.ndarray  # (h, w) float32, 0 where invalid
    intrinsics: CameraIntrinsics
    t_s: float
    T_base_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))


class ForceHold(BaseModel):
    """Hold the contact force in a band while moving (admittance along the tool axis)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    target_n: float = Field(20.0, gt=0, le=MAX_CONTACT_FORCE_N, description="contact force to hold (safety cap 45 N)")
    tolerance_n: float = Field(1.0, gt=0, description="band half-width before correcting")
    gain_mm_per_n: float = Field(0.08, gt=0, description="admittance: depth change per newton of error, per controller update")
    max_correction_mm: float = Field(15.0, gt=0, description="largest depth change from the commanded path")


class SafetyStatus(BaseModel):
    normal: bool = True
    protective_stop: bool = False
    emergency_stop: bool = False
    link_lost: bool = False  # the driver can no longer reach the arm: nothing it sends arrives
    detail: str = ""


class Robot(Protocol):
    """A TCP-level arm whose TCP is the probe tip (tool offset from the calibration)."""

    clock: Clock

    def tcp_pose(self) -> np.ndarray:
        """T_base_from_tcp (4x4, mm) as measured now."""

    def move_linear(
        self,
        T_base_from_tcp: np.ndarray,
        speed_mm_s: float,
        accel_mm_s2: float,
        hold_force: ForceHold | None = None,
    ) -> None:
        """Linear move in the base frame; blocks until reached, stopped or cancelled."""

    def move_until_contact(
        self, direction: np.ndarray, speed_mm_s: float, force_threshold_n: float, max_travel_mm: float
    ) -> bool:
        """Move along ``direction`` until the contact force exceeds the threshold; False if none."""

    def contact_force_n(self) -> np.ndarray:
        """(3,) force on the probe in the base frame, after zeroing (N)."""

    def zero_force_sensor(self) -> None:
        """Take the current reading as the offset (do it off the body)."""

    def stop(self) -> None:
        """Decelerate and hold position now."""

    def settle(self, seconds: float) -> None:
        """Hold still for ``seconds`` of mission time (watchdogs and cancellation stay live)."""

    def safety_status(self) -> SafetyStatus: ...

    def unlock_protective_stop(self) -> bool: ...


class Camera(Protocol):
    """An RGB-D camera on the end-effector."""

    def capture(self) -> RgbdFrame:
        """Colour and aligned depth; T_base_from_camera filled in where the driver knows it."""


class Probe(Protocol):
    """The ultrasound probe's frame source."""

    def frame(self, newer_than_s: float | None = None) -> UsFrame:
        """The newest frame captured after ``newer_than_s`` (mission clock), waiting if needed."""


class Calibration(BaseModel):
    """Tool offsets and image geometry; the hardware reads it from a file, the sim perturbs truth."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    T_flange_from_probe: list[list[float]] = Field(
        default_factory=lambda: np.array(
            [[1, 0, 0, 1.1], [0, 1, 0, 0.3], [0, 0, 1, 164.9], [0, 0, 0, 1]], dtype=float
        ).tolist(),
        description="probe tip in the flange frame (mm)",
    )
    T_flange_from_camera: list[list[float]] = Field(
        default_factory=lambda: np.array(
            [[1, 0, 0, 1.1], [0, 1, 0, -65.8], [0, 0, 1, 53.6], [0, 0, 0, 1]], dtype=float
        ).tolist(),
        description="camera optical frame in the flange frame (mm)",
    )
    us_spacing_mm: tuple[float, float] = Field((0.3, 0.3), description="US pixel spacing (row, col)")
    us_crop: tuple[int, int, int, int] | None = Field(None, description="x, y, w, h crop of the probe's video")
    us_fan: FanGeometry | None = Field(
        None,
        description="curvilinear probe: the fan within the crop (the crop's top row through the face's middle, "
        "its centre column under it); pixels outside it are blacked out. None: a linear probe",
    )

    def T_tcp_from_camera(self) -> np.ndarray:
        """Camera pose relative to the probe tip (the robot's TCP)."""
        return np.linalg.inv(np.asarray(self.T_flange_from_probe)) @ np.asarray(self.T_flange_from_camera)


class Truth(Protocol):
    """The twin's oracle: what is really where, for observers that score a run (never for states).

    Implemented by the twin (:class:`liverfsm.drivers.sim.truth.TwinTruth`, also on a
    hardware-in-the-loop run whose body is the twin's); None on real hardware. Every answer is
    the truth of the moment (the phantom may have slipped), or of mission time ``at_s``.
    """

    @property
    def T_base_from_ct(self) -> np.ndarray:
        """The true rigid CT (LPS mm) -> base mapping now."""

    @property
    def table_z_mm(self) -> float:
        """Height of the table top in the base frame."""

    def ct_to_base(self, points_ct: np.ndarray, at_s: float | None = None) -> np.ndarray:
        """Where the anatomy at CT points lies (base mm), now or at mission time ``at_s``."""

    def seen_by_probe(self, points_base: np.ndarray, at_s: float | None = None) -> np.ndarray:
        """Where the calibrated probe images base-frame points (the calibration error applied)."""

    def T_seen_from_true(self, at_base: np.ndarray) -> np.ndarray:
        """Base points to where the calibrated probe, on the skin above ``at_base``, images them."""

    def surface_z_mm(self, x_mm: float, y_mm: float) -> float:
        """Top of the body in the base frame (NaN off the body)."""

    def true_probe_pose(self) -> np.ndarray:
        """T_base_from_probe of the real probe tip now."""

    def label_image(self) -> np.ndarray:
        """HV labels of the plane the probe really images now, as visible (the frame's shape)."""

    def hv_masks(self, branch_radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """Full-vessel and branching-point masks of that plane (the segmenters' two tasks)."""

    @property
    def label_acquisitions(self) -> bool:
        """Whether observers keep the masks of every frame an acquisition takes (evaluation only)."""


FrameListener = Callable[[UsFrame], None]


class FrameTap:
    """A probe whose every delivered frame is also handed to listeners (the run's observers).

    The listeners only look: the frame the state gets is the probe's own, unchanged.
    """

    def __init__(self, probe: Probe, listener: FrameListener) -> None:
        self.inner = probe
        self._listener = listener

    def frame(self, newer_than_s: float | None = None) -> UsFrame:
        frame = self.inner.frame(newer_than_s)
        self._listener(frame)
        return frame

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


@dataclass
class Rig:
    """Everything a liver state may touch: the drivers, the clock and the calibration.

    ``truth`` is the twin's oracle (None on hardware): only observers read it
    (:mod:`liverfsm.observe`), never a state.
    """

    robot: Robot
    camera: Camera
    probe: Probe
    clock: Clock
    calibration: Calibration
    truth: Truth | None = None

    def tap_frames(self, listener: FrameListener) -> None:
        """Hand every frame the probe delivers from now on to ``listener`` too (observers)."""
        self.probe = FrameTap(self.probe, listener)

    def close(self) -> None:
        for part in (self.probe, self.camera, self.robot):
            close = getattr(part, "close", None)
            if close is not None:
                close()


class ProtectiveStop(RuntimeError):
    """The arm's controller latched a protective stop: motion is refused until it is unlocked.

    Raised by a motion call of any backend; the message says why the controller stopped.
    """
