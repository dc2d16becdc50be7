"""CT reference masks: the probe's plane through the HV label, and the paper's axial slice."""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

from liverfsm.geometry import T_probe_from_image, invert, make_T, probe_down_pose, rot_z, translation
from liverfsm.vision.omia import OmiaMatcher, omia, resample_mask
from liverfsm.vision.slice import ct_axial_slice_mask, ct_plane_mask


def random_label(shape_kji: tuple[int, int, int], spacing_xyz, origin, seed: int = 0) -> sitk.Image:
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 6, size=shape_kji).astype(np.uint8)
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(spacing_xyz)
    img.SetOrigin(origin)
    return img


def tube_label(seed: int = 0) -> sitk.Image:
    """Oblique tubes in a 1 mm CT whose axes are the base axes: appearance changes with x."""
    rng = np.random.default_rng(seed)
    n = (60, 90, 90)  # (z, y, x)
    z, y, x = np.meshgrid(*(np.arange(v, dtype=float) for v in n), indexing="ij")
    p = np.stack([x, y, z], axis=-1)
    arr = np.zeros(n, dtype=np.uint8)
    for lab in (1, 2, 3, 4):
        a = np.array([10.0, rng.uniform(10, 80), rng.uniform(10, 50)])
        b = np.array([80.0, rng.uniform(10, 80), rng.uniform(10, 50)])
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
        arr[(d < rng.uniform(3, 5)) & (arr == 0)] = lab
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((1.0, 1.0, 1.0))
    return img


def test_identity_pose_reads_the_label_slice() -> None:
    rows, cols = 12, 10
    s = 0.5
    # voxel centres at the pixel centres of an identity probe pose: x index 3 at x = 0
    label = random_label((rows, cols, 7), (1.0, s, s), (-3.0, -(cols / 2 - 0.5) * s, 0.5 * s))
    arr = sitk.GetArrayFromImage(label)
    mask = ct_plane_mask(label, np.eye(4), (rows, cols), (s, s))
    # column c runs against tool y, i.e. along decreasing label j
    assert np.array_equal(mask, np.isin(arr[:, ::-1, 3], [1, 2, 3, 4]))
    assert np.array_equal(ct_plane_mask(label, np.eye(4), (rows, cols), (s, s), labels=(5,)), arr[:, ::-1, 3] == 5)


def test_plane_mask_matches_simpleitk_resample() -> None:
    label = tube_label()
    T = translation([45.0, 40.0, 55.0]) @ make_T(rot_z(np.radians(8.0))) @ probe_down_pose(np.zeros(3))
    shape, spacing = (80, 60), (0.6, 0.7)
    mask = ct_plane_mask(label, T, shape, spacing)
    T_img = T @ T_probe_from_image(shape, spacing)
    ref = sitk.Image([shape[1], shape[0], 1], sitk.sitkUInt8)
    ref.SetSpacing((spacing[1], spacing[0], 1.0))
    ref.SetOrigin(tuple(T_img[:3, 3]))
    D = np.stack([T_img[:3, 0] / spacing[1], T_img[:3, 1] / spacing[0], np.cross(T_img[:3, 0], T_img[:3, 1]) / (spacing[0] * spacing[1])], axis=1)
    ref.SetDirection(tuple(D.ravel()))
    hv = sitk.Cast((label >= 1) & (label <= 4), sitk.sitkUInt8)
    expected = sitk.GetArrayFromImage(sitk.Resample(hv, ref, sitk.Transform(), sitk.sitkNearestNeighbor, 0))[0] > 0
    assert mask.sum() > 200
    assert np.mean(mask != expected) < 0.002  # rounding ties only


def test_axial_slice_is_oriented_like_the_plane_mask() -> None:
    # a CT in LPS whose axes are turned like the digital twin's (x_base = -S, y_base = L, z_base = -P)
    label = tube_label(1)
    R_base_from_ct = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    arr = sitk.GetArrayFromImage(label)
    ct = sitk.GetImageFromArray(np.ascontiguousarray(arr))
    # re-express the same voxels in the turned CT frame: x_ct = R^T x_nominal
    ct.SetDirection(tuple(R_base_from_ct.T.ravel()))
    ct.SetOrigin((0.0, 0.0, 0.0))
    T_base_from_ct = translation([300.0, 20.0, 50.0]) @ make_T(R_base_from_ct)
    target_base = np.array([300.0 + 40.0, 20.0 + 45.0, 50.0 + 30.0])
    target_ct = (invert(T_base_from_ct) @ np.append(target_base, 1))[:3]
    axial = ct_axial_slice_mask(ct, target_ct, T_base_from_ct, spacing_mm=1.0)
    # the probe right above the target, 1 mm pixels centred on voxel centres
    probe = probe_down_pose(np.array([target_base[0], target_base[1] + 0.5, 50.0 + 59.5]))
    plane = ct_plane_mask(ct, invert(T_base_from_ct) @ probe, (60, 40), (1.0, 1.0))
    assert plane.sum() > 50
    assert omia(plane, axial) == plane.sum()  # the plane view is a translated piece of the axial slice
    assert omia(plane[::-1], axial) < plane.sum()  # and an upside-down one is not


def test_normalised_score_peaks_at_the_true_slice() -> None:
    label = tube_label(2)
    rng = np.random.default_rng(5)
    shape, spacing = (120, 160), (0.5, 0.5)
    x_true = 47.0
    ref = ct_plane_mask(label, probe_down_pose(np.array([x_true, 45.0, 59.0])), shape, spacing)
    matcher = OmiaMatcher(resample_mask(ref, spacing, 1.0), (60, 80))
    offsets = np.arange(-8, 9)
    scores = []
    for d in offsets:
        # the robot's y is off by 3 mm; segmentation adds a false blob
        us = ct_plane_mask(label, probe_down_pose(np.array([x_true + d, 48.0, 59.0])), shape, spacing)
        r, c = rng.integers(10, 110), rng.integers(10, 150)
        us[r - 4 : r + 4, c - 4 : c + 4] = True
        scores.append(matcher.match(resample_mask(us, spacing, 1.0), max_shift_px=10, normalised=True).score)
    assert offsets[int(np.argmax(scores))] == 0
    assert max(scores) > 0.8
