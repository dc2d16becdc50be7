"""stack_masks (paper Algorithm 3) puts every mask pixel at its physical place in the base frame."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from liverfsm.geometry import T_probe_from_image, apply, probe_down_pose, rot_x, make_T
from liverfsm.vision.volume import hv_volume_from_labels, stack_masks

SHAPE = (20, 16)  # rows (depth), cols (lateral)
SPACING = (0.5, 0.25)  # (row, col) mm


def sweep(n: int = 5, step: float = 2.0, start=(400.0, 10.0, 120.0)) -> list[np.ndarray]:
    return [probe_down_pose(np.array([start[0] + i * step, start[1], start[2]])) for i in range(n)]


def test_known_pixel_lands_at_its_physical_place() -> None:
    poses = sweep()
    masks = np.zeros((5, *SHAPE), dtype=bool)
    masks[3, 7, 4] = True
    img = stack_masks(masks, poses, SPACING)
    assert img.GetSize() == (16, 20, 5)
    assert img.GetSpacing() == pytest.approx((0.25, 0.5, 2.0))  # L / (n - 1) = 8 / 4
    # by hand: frame 3 is 6 mm along +x; col 4 is 3.5 cols left of the centre line (cols/2 - 0.5 = 7.5),
    # and columns run along +base y; row 7's centre is 7.5 rows deep, along -base z
    expected = np.array([406.0, 10.0 + (4 - 7.5) * 0.25, 120.0 - 7.5 * 0.5])
    assert np.allclose(img.TransformIndexToPhysicalPoint((4, 7, 3)), expected)
    assert np.allclose(apply(poses[3] @ T_probe_from_image(SHAPE, SPACING), np.array([4.0, 7.0, 0.0])), expected)
    # the array keeps the (n, rows, cols) stacking order
    arr = sitk.GetArrayFromImage(img)
    assert arr.shape == (5, 20, 16) and arr[3, 7, 4] == 1 and arr.sum() == 1
    # the paper's axes: slices along x, columns along y, rows along -z; origin half a width to the side of w0
    D = np.asarray(img.GetDirection()).reshape(3, 3)
    assert np.allclose(D, np.array([[0, 0, 1], [1, 0, 0], [0, -1, 0]]))
    assert np.allclose(img.GetOrigin(), [400.0, 10.0 - 7.5 * 0.25, 120.0 - 0.25])


def test_reverse_sweep_direction() -> None:
    poses = sweep()[::-1]
    img = stack_masks(np.zeros((5, *SHAPE), dtype=bool), poses, SPACING)
    assert np.allclose(np.asarray(img.GetDirection()).reshape(3, 3)[:, 2], [-1, 0, 0])
    assert img.GetOrigin()[0] == pytest.approx(408.0)


def test_invalid_sweeps_are_rejected() -> None:
    masks = np.zeros((5, *SHAPE), dtype=bool)
    poses = sweep()
    bad = [p.copy() for p in poses]
    bad[2][0, 3] += 0.7  # uneven step
    with pytest.raises(ValueError, match="equally spaced"):
        stack_masks(masks, bad, SPACING)
    bent = [p.copy() for p in poses]
    bent[2][1, 3] += 1.0  # off the line
    with pytest.raises(ValueError, match="colinear"):
        stack_masks(masks, bent, SPACING)
    turned = [p.copy() for p in poses]
    turned[4] = turned[4] @ make_T(rot_x(np.radians(3.0)))
    with pytest.raises(ValueError, match="orientation"):
        stack_masks(masks, turned, SPACING)
    yawed = [probe_down_pose(p[:3, 3], yaw_rad=np.radians(5.0)) for p in poses]
    with pytest.raises(ValueError, match="normal"):
        stack_masks(masks, yawed, SPACING)
    with pytest.raises(ValueError, match="poses"):
        stack_masks(masks, poses[:4], SPACING)
    with pytest.raises(ValueError, match="2 frames"):
        stack_masks(masks[:1], poses[:1], SPACING)


def test_hv_volume_excludes_portal_veins() -> None:
    arr = np.arange(7, dtype=np.uint8).reshape(1, 1, 7)  # labels 0..6
    label = sitk.GetImageFromArray(arr)
    label.SetSpacing((0.8, 0.8, 0.8))
    label.SetOrigin((1.0, 2.0, 3.0))
    hv = hv_volume_from_labels(label)
    assert sitk.GetArrayFromImage(hv).ravel().tolist() == [0, 1, 1, 1, 1, 0, 0]
    assert hv.GetOrigin() == label.GetOrigin() and hv.GetSpacing() == label.GetSpacing()
