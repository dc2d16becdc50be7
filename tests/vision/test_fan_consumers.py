"""Everything that uses image pixels works with a convex probe's fan (issue 14, point 1).

The states' segmentation, the CT reference planes, the stacked volume's field of view in
the registration, the evaluation's in-view test, and the hardware probe's crop and fan mask
from the calibration file, each with a fan frame and its numbers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from liverfsm.drivers.base import Calibration, UsFrame
from liverfsm.drivers.calibration import CalibrationError, load_calibration, save_calibration
from liverfsm.drivers.video_probe import VideoProbe, VideoProbeSettings
from liverfsm.fan import FanGeometry, frame_mask
from liverfsm.geometry import probe_down_pose
from liverfsm.drivers.sim.scores import plane_distance_mm
from liverfsm.vision.register_chamfer import _fov_points, _shrunk_fov_ji
from liverfsm.vision.segment import segment_frame
from liverfsm.vision.slice import ct_plane_mask
from liverfsm.vision.volume import fan_of, fov_mask_ji, stack_masks

FAN = FanGeometry(radius_mm=50.0, angle_deg=60.0, depth_mm=150.0)
SHAPE, SPACING = (300, 160), (0.5, 0.5)


class _Everywhere:
    """A segmenter that marks every pixel: what survives is the field of view."""

    def segment(self, images: np.ndarray) -> np.ndarray:
        return np.ones(np.shape(images), dtype=bool)


def test_segment_frame_keeps_nothing_outside_the_fan() -> None:
    img = np.full(SHAPE, 100, np.uint8)
    fan_frame = UsFrame(image=img, spacing_mm=SPACING, t_s=0.0, T_base_from_probe=np.eye(4), fan=FAN)
    mask = segment_frame(_Everywhere(), fan_frame)
    assert mask.sum() == frame_mask(FAN, SHAPE, SPACING).sum() == int(round(0.97325 * 300 * 160))
    assert not mask[0, :22].any() and mask[0, 22:138].all()  # the top row's chord, 116 px
    linear = UsFrame(image=img, spacing_mm=SPACING, t_s=0.0, T_base_from_probe=np.eye(4))
    assert segment_frame(_Everywhere(), linear).all()


def test_ct_plane_mask_is_masked_to_the_fan() -> None:
    arr = np.ones((400, 200, 200), np.uint8)  # a CT that is vessel everywhere (k, j, i), 1 mm
    label = sitk.GetImageFromArray(arr)
    label.SetOrigin((-100.0, -100.0, -200.0))
    T_ct_from_probe = probe_down_pose(np.array([0.0, 0.0, 0.0]))
    plain = ct_plane_mask(label, T_ct_from_probe, SHAPE, SPACING)
    fan = ct_plane_mask(label, T_ct_from_probe, SHAPE, SPACING, fan=FAN)
    assert plain.all()
    assert np.array_equal(fan, frame_mask(FAN, SHAPE, SPACING))


def test_stacked_volume_keeps_its_fan_and_the_registration_fov_follows_it() -> None:
    n = 8
    masks = np.zeros((n, *SHAPE), np.uint8)
    poses = [probe_down_pose(np.array([400.0 + k, 0.0, 100.0])) for k in range(n)]
    h_us = stack_masks(masks, poses, SPACING, fan=FAN)
    assert fan_of(h_us) == FAN and fan_of(stack_masks(masks, poses, SPACING)) is None
    assert np.array_equal(fov_mask_ji(h_us), frame_mask(FAN, SHAPE, SPACING))
    # the downsampled copy (2 x 2 px): a small pixel is in view only if all four are
    small = sitk.BinShrink(sitk.Cast(h_us, sitk.sitkFloat32), [2, 2, 1]) > 0
    fov = _shrunk_fov_ji(h_us, small)
    assert fov.shape == (150, 80) and fov.sum() < frame_mask(FAN, SHAPE, SPACING).sum() / 4
    box = _fov_points(small, 2.0)
    fanned = _fov_points(small, 2.0, fov)
    assert abs(len(fanned) / len(box) - fov.mean()) < 0.02


def test_target_outside_the_fan_is_not_in_view() -> None:
    T = probe_down_pose(np.array([0.0, 0.0, 0.0]))  # base -z is depth, +y is image columns
    top_corner = np.array([0.0, 39.0, -2.0])  # in the frame's box, above the fan's edge
    centre = np.array([0.0, 0.0, -60.0])
    assert plane_distance_mm(T, top_corner, SHAPE, SPACING) == (0.0, True)
    assert plane_distance_mm(T, top_corner, SHAPE, SPACING, FAN) == (0.0, False)
    assert plane_distance_mm(T, centre, SHAPE, SPACING, FAN) == (0.0, True)


def test_calibration_fan_round_trips_and_must_fit_the_crop(tmp_path: Path) -> None:
    cal = Calibration(us_spacing_mm=(0.25, 0.25), us_crop=(100, 50, 320, 600), us_fan=FAN)
    path = save_calibration(cal, tmp_path / "cal.yaml")
    assert load_calibration(path).us_fan == FAN
    far = Calibration(us_spacing_mm=(0.25, 0.25), us_crop=(0, 0, 320, 600), us_fan=FanGeometry(radius_mm=50.0, angle_deg=2.0, depth_mm=150.0))
    with pytest.raises(CalibrationError, match=r"cal2.yaml: us_fan: only 5 % of the 320x600 px crop"):
        load_calibration(save_calibration(far, tmp_path / "cal2.yaml"))


def test_video_probe_crops_and_blacks_out_the_overlays_around_the_fan() -> None:
    cal = Calibration(us_spacing_mm=SPACING, us_crop=(10, 20, SHAPE[1], SHAPE[0]), us_fan=FAN)
    probe = VideoProbe(VideoProbeSettings(source="unused.mp4"), calibration=cal)
    screen = np.full((360, 200, 3), 200, np.uint8)  # the app's screen: bright text everywhere
    frame = probe._make_frame(screen)
    inside = frame_mask(FAN, SHAPE, SPACING)
    assert frame.image.shape == SHAPE and frame.fan == FAN
    assert not frame.image[~inside].any() and (frame.image[inside] == 200).all()
