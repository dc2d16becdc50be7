"""Rigid transforms and image geometry, in millimetres and radians.

Transforms are 4x4 homogeneous matrices named ``T_to_from_from``: ``T_base_from_ct`` maps
CT physical coordinates (ITK, LPS) to the robot base frame, and ``T_a_from_b @ T_b_from_c``
composes as the names say.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
import SimpleITK as sitk


def make_T(rotation: np.ndarray | None = None, translation: ArrayLike | None = None) -> np.ndarray:
    """A 4x4 transform from a 3x3 rotation and a translation (mm)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=float)
    return T


def translation(t: np.ndarray) -> np.ndarray:
    return make_T(translation=t)


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def checked_pose(T: np.ndarray) -> np.ndarray:
    """A float 4x4 rigid pose, or ValueError: what drivers accept before they move anything."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("a pose must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("a pose's rotation must be orthonormal and right-handed")
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, no general matrix inverse)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to one (3,) point or an (n, 3) array of points."""
    p = np.asarray(points, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rad) of a rotation matrix, as UR controllers speak it."""
    angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-9:
        return np.zeros(3)
    if np.pi - angle < 1e-6:
        # near 180 degrees: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        axis[(i + 1) % 3] = np.copysign(axis[(i + 1) % 3], R[i, (i + 1) % 3])
        axis[(i + 2) % 3] = np.copysign(axis[(i + 2) % 3], R[i, (i + 2) % 3])
        return axis / np.linalg.norm(axis) * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


def matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (rad), Rodrigues' formula."""
    v = np.asarray(v, dtype=float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def T_from_ur_pose(pose: list[float] | np.ndarray) -> np.ndarray:
    """ur_rtde's [x, y, z, rx, ry, rz] (metres, rotation vector) -> 4x4 in mm."""
    p = np.asarray(pose, dtype=float)
    return make_T(matrix_from_rotvec(p[3:6]), p[:3] * 1000.0)


def ur_pose_from_T(T: np.ndarray) -> list[float]:
    """4x4 in mm -> ur_rtde's [x, y, z, rx, ry, rz] (metres, rotation vector)."""
    return [*(T[:3, 3] / 1000.0).tolist(), *rotvec_from_matrix(T[:3, :3]).tolist()]


def probe_down_pose(position_mm: np.ndarray, yaw_rad: float = 0.0) -> np.ndarray:
    """The paper's fixed probe orientation: tool z along base -z, image plane axial (y-z).

    Tool x stays along base x (the slice normal), tool y along base -y, so the image's
    lateral axis runs along base y.
    """
    R = rot_z(yaw_rad) @ rot_x(np.pi)
    return make_T(R, position_mm)


def image_T_physical_from_index(image: sitk.Image) -> np.ndarray:
    """4x4 mapping a continuous (i, j, k) index of a SimpleITK image to physical mm."""
    D = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    S = np.diag(np.asarray(image.GetSpacing(), dtype=float))
    return make_T(D @ S, np.asarray(image.GetOrigin(), dtype=float))


def centroid_mm(image: sitk.Image) -> np.ndarray:
    """Physical centroid of a binary image's non-zero voxels (the paper's g_US, g_CT)."""
    arr = sitk.GetArrayViewFromImage(image)  # (k, j, i)
    idx = np.argwhere(arr > 0)
    if idx.size == 0:
        raise ValueError("image has no non-zero voxels")
    mean_ijk = idx.mean(axis=0)[::-1]
    return apply(image_T_physical_from_index(image), mean_ijk)


def sitk_transform_from_T(T_fixed_to_moving: np.ndarray) -> sitk.AffineTransform:
    """A SimpleITK transform (which maps fixed -> moving points) from a 4x4."""
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(T_fixed_to_moving[:3, :3].ravel().tolist())
    tx.SetTranslation(T_fixed_to_moving[:3, 3].tolist())
    return tx


def T_from_sitk_transform(tx: sitk.Transform) -> np.ndarray:
    """4x4 of any SimpleITK rigid/affine transform (center folded into the translation)."""
    origin = np.asarray(tx.TransformPoint((0.0, 0.0, 0.0)))
    cols = [np.asarray(tx.TransformPoint(tuple(e))) - origin for e in np.eye(3)]
    return make_T(np.stack(cols, axis=1), origin)


def T_probe_from_image(shape: tuple[int, int], spacing_mm: tuple[float, float]) -> np.ndarray:
    """Map a US pixel's continuous index (col, row, 0, 1) to the probe (TCP) frame, in mm.

    The probe frame is the TCP of :func:`probe_down_pose`: tool z points into the body,
    tool y runs against base y. Column ``cols/2`` lies under the transducer centre, row 0 at
    the transducer face, so in the base frame (no yaw) columns increase along +y and rows
    along -z, as in the paper's Algorithm 3 (a1 = y, a2 = -z, O half the width to the left).
    """
    rows, cols = shape
    s_row, s_col = spacing_mm
    T = np.zeros((4, 4))
    T[1, 0] = -s_col  # col -> -tool y (= +base y)
    T[2, 1] = s_row  # row -> +tool z (= depth)
    T[1, 3] = (cols / 2.0 - 0.5) * s_col  # pixel centres symmetric about the centre line
    T[2, 3] = 0.5 * s_row
    T[3, 3] = 1.0
    return T
