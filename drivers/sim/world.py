"""The twin's ground truth: where the phantom lies, where the tools really are, what is where.

Only the simulator and the evaluation read a :class:`SimWorld`; the pipeline never does (with
the probe's true pose it is the rig's ``truth``, :mod:`liverfsm.drivers.sim.truth`, which only
the run's observers read).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field, model_validator

from liverfsm.drivers.sim.annotation import AnnotatorParams
from liverfsm.drivers.sim.deformation import DragParams
from liverfsm.drivers.sim.motion import PhantomMotion, SlipParams
from liverfsm.drivers.sim.phantom import Phantom
from liverfsm.drivers.sim.scan_day import ScanDayField, ScanDayParams
from liverfsm.geometry import apply, image_T_physical_from_index, invert, make_T, matrix_from_rotvec, probe_down_pose, rot_z


Range = tuple[float, float]


class PlacementRanges(BaseModel):
    """Where a trial puts the phantom on the table: uniform draws, base frame (mm, degrees)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    x_mm: Range = Field((380.0, 480.0), description="body centre along base x (inferior-superior)")
    y_mm: Range = Field((-60.0, 60.0), description="body centre along base y (left-right)")
    yaw_deg: Range = Field((-5.0, 5.0), description="rotation about base z")

    @model_validator(mode="after")
    def _ordered(self) -> PlacementRanges:
        for name in ("x_mm", "y_mm", "yaw_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"placement {name}: lower bound {lo} above upper bound {hi}")
        return self


class CalibrationError(BaseModel):
    """How far the true tool offsets lie from the calibrated ones (std per axis, drawn per trial)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    probe_offset_mm: float = Field(1.0, ge=0, description="probe tip position error, std per axis")
    probe_tilt_deg: float = Field(0.5, ge=0, description="probe axis rotation error, std per axis")
    camera_offset_mm: float = Field(1.5, ge=0, description="camera position error, std per axis")
    camera_rotation_deg: float = Field(0.5, ge=0, description="camera rotation error, std per axis")


class WorldParams(BaseModel):
    """The physical error sources of the phantom and its CT (issue #14 points 3-5); all off by default.

    Each knob's magnitude and source: its field description and docs/evaluation-notes.md
    ("Physical error sources of the twin").
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    drag: DragParams = Field(default_factory=DragParams, description="tissue drag under a moving, force-held probe")
    slip: SlipParams = Field(default_factory=SlipParams, description="stick-slip of the phantom on the table")
    scan_day: ScanDayParams = Field(default_factory=ScanDayParams, description="CT day -> scan day deformation")
    annotator: AnnotatorParams = Field(default_factory=AnnotatorParams, description="a person's HV annotation")


def draw_placement(ranges: PlacementRanges, rng: np.random.Generator, table_z_mm: float = 0.0) -> np.ndarray:
    """T_base_from_phantom: a translation on the table and a yaw, uniform within the ranges."""
    x = rng.uniform(*ranges.x_mm)
    y = rng.uniform(*ranges.y_mm)
    yaw = np.deg2rad(rng.uniform(*ranges.yaw_deg))
    return make_T(rot_z(yaw), np.array([x, y, table_z_mm]))


def draw_tool_error(offset_mm: float, rotation_deg: float, rng: np.random.Generator) -> np.ndarray:
    """T_calibrated_from_true of one tool: a small rotation and offset (std per axis)."""
    rv = rng.normal(0.0, np.deg2rad(rotation_deg), 3)
    t = rng.normal(0.0, offset_mm, 3)
    return make_T(matrix_from_rotvec(rv), t)


def draw_calibration_truth(
    err: CalibrationError, T_flange_from_probe: np.ndarray, T_flange_from_camera: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The true T_flange_from_probe and T_flange_from_camera behind the calibrated ones."""
    E_probe = draw_tool_error(err.probe_offset_mm, err.probe_tilt_deg, rng)
    E_camera = draw_tool_error(err.camera_offset_mm, err.camera_rotation_deg, rng)
    return T_flange_from_probe @ E_probe, T_flange_from_camera @ E_camera


@dataclass
class SimWorld:
    """The truth of one trial.

    ``T_flange_from_probe`` / ``T_flange_from_camera`` are the TRUE tool offsets (the rig's
    :class:`~liverfsm.drivers.base.Calibration` holds the calibrated ones). The world is
    also the arm's :class:`~liverfsm.drivers.sim.robot.SurfaceModel` (base frame).

    The truth is the truth of the moment: the phantom lies at ``T_base_from_phantom`` =
    ``motion(now) @ T_base_from_placed`` (``now`` is the mission clock, set by the backend;
    without one the latest slip counts), and a CT point's anatomy lies where the CT-day
    deformation (``scan_day``) moved it on the table.
    """

    phantom: Phantom
    T_base_from_placed: np.ndarray
    T_flange_from_probe: np.ndarray
    T_flange_from_camera: np.ndarray
    table_z_mm: float = 0.0
    T_true_from_cmd: np.ndarray = field(default_factory=lambda: np.eye(4))
    """The probe's tool-calibration error: the commanded (calibrated) TCP seen from the true tip."""
    motion: PhantomMotion = field(default_factory=PhantomMotion)
    now: Callable[[], float] | None = None
    scan_day: ScanDayField | None = None
    """CT geometry -> the phantom on the table (None: the CT shows the phantom as it lies)."""

    def __post_init__(self) -> None:
        self._pose_key: tuple[int, float] | None = None
        self._T_phantom_from_base = invert(self.T_base_from_placed)
        self._T_base_from_phantom = np.asarray(self.T_base_from_placed, dtype=float)

    def _refresh(self) -> None:
        if self.motion.is_static:
            return
        t = self.now() if self.now is not None else math.inf
        key = (self.motion.version, t)
        if key != self._pose_key:
            T = self.motion.T_table_from_phantom(t) @ self.T_base_from_placed
            self._pose_key = key
            self._T_base_from_phantom = T
            self._T_phantom_from_base = invert(T)

    @property
    def T_base_from_phantom(self) -> np.ndarray:
        """Where the phantom lies now (placement, then every slip so far and the motion terms)."""
        self._refresh()
        return self._T_base_from_phantom

    @property
    def T_base_from_ct(self) -> np.ndarray:
        """The true ^pT_c, its rigid part: CT (LPS mm) to the robot base (``ct_to_base`` adds the CT-day deformation)."""
        return self.T_base_from_phantom @ self.phantom.T_phantom_from_ct

    def ct_to_base(self, points_ct: np.ndarray) -> np.ndarray:
        """Where the anatomy at CT physical points (LPS mm, (3,) or (n, 3)) lies now, base frame."""
        if self.scan_day is None:
            return apply(self.T_base_from_ct, points_ct)
        return apply(self.T_base_from_phantom, self.scan_day.table_from_ct(apply(self.phantom.T_phantom_from_ct, points_ct)))

    def seen_by_probe(self, points_base: np.ndarray) -> np.ndarray:
        """Where the calibrated probe, pointing down on the skin above each point, images it (base mm).

        The tool error moves everything the probe sees by T_cmd @ T_true_from_cmd @ T_cmd^-1.
        A registration to the probe's images absorbs it and imaging with the same probe
        cancels it, so an estimate's distance from this is the registration's own error
        (its distance from the true point adds the calibration error).
        """
        pts = np.atleast_2d(np.asarray(points_base, dtype=float))
        return np.array([apply(self.T_seen_from_true(p), p) for p in pts])

    def T_seen_from_true(self, at_base: np.ndarray) -> np.ndarray:
        """Base-frame points to where the calibrated probe, pointing down on the skin above ``at_base``, images them."""
        x, y, z = (float(v) for v in np.asarray(at_base, dtype=float).reshape(3))
        skin = float(self.surface_z_mm(x, y))
        T_cmd = probe_down_pose(np.array([x, y, skin if np.isfinite(skin) else z]))
        return T_cmd @ self.T_true_from_cmd @ invert(T_cmd)

    def base_to_ct(self, points_base: np.ndarray) -> np.ndarray:
        """Where the anatomy now at base-frame points sits in the CT (the inverse of ``ct_to_base``)."""
        if self.scan_day is None:
            return apply(invert(self.T_base_from_ct), points_base)
        return apply(self.phantom.T_ct_from_phantom, self.scan_day.ct_from_table(self.base_to_phantom(points_base)))

    def base_to_phantom_T(self, T_base_from_x: np.ndarray) -> np.ndarray:
        """T_phantom_from_x of a base-frame pose, with the phantom where it lies now."""
        self._refresh()
        return self._T_phantom_from_base @ np.asarray(T_base_from_x, dtype=float)

    def base_to_phantom(self, points_base: np.ndarray) -> np.ndarray:
        self._refresh()
        return apply(self._T_phantom_from_base, points_base)

    def surface_z_mm(self, x_mm: float | np.ndarray, y_mm: float | np.ndarray) -> float | np.ndarray:
        """Top of the body in the base frame (NaN off the body): the arm's contact surface."""
        x = np.asarray(x_mm, dtype=float)
        y = np.asarray(y_mm, dtype=float)
        self._refresh()
        T = self._T_phantom_from_base
        px = T[0, 0] * x + T[0, 1] * y + T[0, 3]
        py = T[1, 0] * x + T[1, 1] * y + T[1, 3]
        z = np.asarray(self.phantom.surface_z_mm(px, py), dtype=float) + self._T_base_from_phantom[2, 3]
        return z if z.ndim else float(z)

    def hv_label_at(self, points_base: np.ndarray) -> np.ndarray:
        """HV label (``HVLabel`` values, 0 = none) at base-frame points, nearest CT voxel."""
        image = self.phantom.hv_label_image()
        p_ct = np.atleast_2d(self.base_to_ct(points_base))
        ijk = np.rint(apply(np.linalg.inv(image_T_physical_from_index(image)), p_ct)).astype(np.intp)  # not rigid: scaled
        arr = sitk.GetArrayViewFromImage(image)  # (k, j, i)
        size = np.asarray(image.GetSize())
        ok = np.all((ijk >= 0) & (ijk < size), axis=1)
        ijk = np.where(ok[:, None], ijk, 0)
        out = np.asarray(arr)[ijk[:, 2], ijk[:, 1], ijk[:, 0]]
        return np.where(ok, out, 0).astype(np.uint8)

    def targets_base_mm(self) -> np.ndarray:
        """The phantom's default follow-up targets, in the base frame (the truth)."""
        return self.ct_to_base(self.phantom.default_targets_ct_mm())
