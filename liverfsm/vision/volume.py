"""3D vessel volumes: the acquired H_US (paper Algorithm 3) and the CT annotation H_CT.

``stack_masks`` turns the full-vessel masks of a sweep into a SimpleITK image whose physical
space is the robot base frame, so Algorithm 4 can register it against the CT annotation
without any hand-written axis flips: every axis comes from the probe poses and
:func:`liverfsm.geometry.T_probe_from_image`.

Index convention of the returned image (SimpleITK order i, j, k):
- i = US column (lateral), direction = the probe's column axis (base +y without yaw);
- j = US row (depth), direction = the probe's depth axis (base -z);
- k = frame number, direction = the sweep direction (base +x for a sweep along +x).

This is the paper's ``[x, y, -z]`` with the frame axis first in numpy order: the array is
``(n, rows, cols)`` exactly as the masks were stacked.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import SimpleITK as sitk

from liverfsm.fan import FAN_METADATA_KEY, FanGeometry, frame_mask
from liverfsm.geometry import T_probe_from_image

HEPATIC_VEIN_LABELS: tuple[int, ...] = (1, 2, 3, 4)
"""IVC, RHV, MHV, LHV. Label 5 (portal vein) is not a hepatic vein and is left out of H_CT."""
IVC_LABEL = HEPATIC_VEIN_LABELS[0]


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ValueError("zero-length vector")
    return v / n


def stack_masks(
    masks: np.ndarray,
    poses: Sequence[np.ndarray],
    spacing_mm: tuple[float, float],
    *,
    spacing_tol: float = 0.1,
    line_tol_mm: float = 0.5,
    angle_tol_deg: float = 1.0,
    fan: FanGeometry | None = None,
) -> sitk.Image:
    """Paper Algorithm 3: stack n binary masks taken at equally spaced poses into H_US.

    ``masks`` is ``(n, rows, cols)``, ``poses[i]`` the ``T_base_from_probe`` of frame i and
    ``spacing_mm`` the frames' (row, col) pixel spacing. The slice spacing is the waypoint
    spacing ``L / (n - 1)`` (the paper writes ``L / n``, an off-by-one: n frames span n - 1
    gaps). Origin and in-plane axes come from the first pose through ``T_probe_from_image``,
    which puts the origin half the image width to the side of ``w0`` as the paper's line 8.

    Raises ``ValueError`` when the poses are not a straight, equally spaced sweep at one probe
    orientation normal to the image plane (relative step tolerance ``spacing_tol``, off-line
    distance ``line_tol_mm``, orientation ``angle_tol_deg``): such a stack would not be a
    regular image and registering it would silently be wrong.

    A convex probe's ``fan`` is kept in the image's metadata (:func:`fan_of`): the volume's
    field of view is the fan swept along the sweep, not its bounding box.
    """
    m, P = _frames_and_poses(masks, poses)
    _check_one_orientation(P, angle_tol_deg)
    axis, step = _sweep_axis_and_step(P, spacing_tol, line_tol_mm)
    origin, a_col, a_row = _image_plane(P[0], (m.shape[1], m.shape[2]), spacing_mm, axis, angle_tol_deg)

    image = sitk.GetImageFromArray((m != 0).astype(np.uint8))
    s_row, s_col = spacing_mm
    image.SetSpacing((float(s_col), float(s_row), step))
    image.SetOrigin(tuple(float(v) for v in origin))
    direction = np.stack([a_col, a_row, axis], axis=1)
    image.SetDirection(tuple(float(v) for v in direction.ravel()))
    if fan is not None:
        image.SetMetaData(FAN_METADATA_KEY, fan.model_dump_json())
    return image


def _frames_and_poses(masks: np.ndarray, poses: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``masks`` as an (n, rows, cols) array and ``poses`` as (n, 4, 4); at least two of each, as many poses as masks."""
    m = np.asarray(masks)
    if m.ndim != 3:
        raise ValueError(f"masks must be (n, rows, cols), got shape {m.shape}")
    n = m.shape[0]
    if len(poses) != n:
        raise ValueError(f"{n} masks but {len(poses)} poses")
    if n < 2:
        raise ValueError("need at least 2 frames to define a slice spacing")
    P = np.asarray([np.asarray(T, dtype=float) for T in poses])
    if P.shape != (n, 4, 4):
        raise ValueError("poses must be 4x4 matrices")
    return m, P


def _check_one_orientation(P: np.ndarray, angle_tol_deg: float) -> None:
    """Every pose's rotation within ``angle_tol_deg`` of the first's (the sweep keeps one probe orientation)."""
    R0 = P[0, :3, :3]
    for i in range(1, len(P)):
        cos = np.clip((np.trace(R0.T @ P[i, :3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        angle = np.degrees(np.arccos(cos))
        if angle > angle_tol_deg:
            raise ValueError(f"frame {i} orientation differs from frame 0 by {angle:.2f} deg (> {angle_tol_deg})")


def _sweep_axis_and_step(P: np.ndarray, spacing_tol: float, line_tol_mm: float) -> tuple[np.ndarray, float]:
    """Unit direction from the first to the last probe position and the slice spacing ``L / (n - 1)``;
    refuses positions that are not equally spaced (relative ``spacing_tol``) on one straight line
    (``line_tol_mm``)."""
    w = P[:, :3, 3]
    sweep = w[-1] - w[0]
    length = float(np.linalg.norm(sweep))
    if length < 1e-6:
        raise ValueError("poses do not move: sweep length is zero")
    axis = sweep / length
    steps = np.diff(w, axis=0)
    along = steps @ axis
    step = length / (len(P) - 1)
    if np.any(np.abs(along - step) > spacing_tol * step):
        worst = int(np.argmax(np.abs(along - step)))
        raise ValueError(
            f"waypoints not equally spaced: step {worst} is {along[worst]:.3f} mm, expected {step:.3f} mm"
        )
    rel = w - w[0]
    off_line = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
    if off_line.max() > line_tol_mm:
        raise ValueError(f"waypoints not colinear: frame {int(off_line.argmax())} is {off_line.max():.3f} mm off the line")
    return axis, step


def _image_plane(
    T_base_from_probe0: np.ndarray, shape: tuple[int, int], spacing_mm: tuple[float, float], axis: np.ndarray, angle_tol_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Origin and unit column and row axes (base frame) of the first frame's image, from
    :func:`T_probe_from_image` (origin half the image width to the side of ``w0``: Algorithm 3 line 8); refuses a sweep ``axis`` more than
    ``angle_tol_deg`` off the image-plane normal."""
    T_base_from_image = T_base_from_probe0 @ T_probe_from_image(shape, spacing_mm)
    a_col = _unit(T_base_from_image[:3, 0])
    a_row = _unit(T_base_from_image[:3, 1])
    normal = np.cross(a_col, a_row)
    tilt = np.degrees(np.arccos(np.clip(abs(float(normal @ axis)), -1.0, 1.0)))
    if tilt > angle_tol_deg:
        raise ValueError(
            f"sweep direction is {tilt:.2f} deg off the image-plane normal (> {angle_tol_deg}); "
            "sweep along the probe's slice normal"
        )
    return T_base_from_image[:3, 3], a_col, a_row


def fan_of(image: sitk.Image) -> FanGeometry | None:
    """The fan a volume from :func:`stack_masks` was swept with (None: a linear probe's box)."""
    if not image.HasMetaDataKey(FAN_METADATA_KEY):
        return None
    return FanGeometry.model_validate_json(image.GetMetaData(FAN_METADATA_KEY))


def fov_mask_ji(image: sitk.Image, frame_spacing_mm: tuple[float, float] | None = None) -> np.ndarray:
    """(rows, cols) bool over a stacked volume's (j, i) plane: where its frames carried signal.

    Every slice shares it (the sweep keeps one probe orientation). All True without a fan.
    """
    cols, rows = image.GetSize()[:2]
    s_col, s_row = image.GetSpacing()[:2]
    return frame_mask(fan_of(image), (rows, cols), frame_spacing_mm or (s_row, s_col))


def hv_volume_from_labels(label: sitk.Image, labels: Sequence[int] = HEPATIC_VEIN_LABELS) -> sitk.Image:
    """H_CT: a binary uint8 image (same geometry) of the voxels whose label is in ``labels``.

    The default keeps IVC and the three hepatic veins and drops the portal veins (label 5),
    which the US full-vessel model is trained not to report.
    """
    arr = sitk.GetArrayViewFromImage(label)
    out = sitk.GetImageFromArray(np.isin(arr, np.asarray(labels)).astype(np.uint8))
    out.CopyInformation(label)
    return out
