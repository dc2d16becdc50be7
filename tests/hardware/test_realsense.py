"""RealSenseCamera on recordings written with rs.software_device, played through the real pipeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from liverfsm.drivers.base import CameraIntrinsics
from liverfsm.drivers.realsense import CameraError, RealSenseCamera, RealSenseSettings, deproject, depth_to_points

from .rs_recording import write_recording

COLOR = CameraIntrinsics(width=96, height=72, fx=80.0, fy=80.0, cx=48.0, cy=36.0)
DEPTH = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)
TABLE_MM, BOX_MM, BOX_HALF_MM = 300.0, 250.0, 40.0  # a 80 mm box 50 mm above a table
BOX_X_MM = 40.0  # off the optical axis, so a wrong mapping between the streams shows


def scene_depth(intr: CameraIntrinsics) -> np.ndarray:
    """Ray-cast the scene for a camera looking down the optical axis."""
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(float)
    rx, ry = (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy
    on_box = (np.abs(rx * BOX_MM - BOX_X_MM) <= BOX_HALF_MM) & (np.abs(ry * BOX_MM) <= BOX_HALF_MM)
    return np.where(on_box, BOX_MM, TABLE_MM).astype(np.float32)


def scene_color(intr: CameraIntrinsics) -> np.ndarray:
    rgb = np.zeros((intr.height, intr.width, 3), np.uint8)
    rgb[...] = (40, 40, 40)
    rgb[scene_depth(intr) == BOX_MM] = (200, 110, 40)  # the phantom's orange-brown
    return rgb


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rs") / "scene.db3"
    n = 4
    return write_recording(path, [scene_color(COLOR)] * n, [scene_depth(DEPTH)] * n, COLOR, DEPTH)


def test_playback_aligns_depth_to_colour_in_millimetres(recording: Path) -> None:
    cam = RealSenseCamera(RealSenseSettings(recording=recording))
    cam.open()
    try:
        frame = cam.capture()
    finally:
        cam.close()
    assert frame.rgb.shape == (72, 96, 3) and frame.depth_mm.shape == (72, 96)
    assert frame.intrinsics == COLOR
    orange = np.all(frame.rgb == (200, 110, 40), axis=-1)
    valid = frame.depth_mm > 0
    assert valid.mean() > 0.9
    near = valid & (np.abs(frame.depth_mm - BOX_MM) < 0.5)
    far = valid & (np.abs(frame.depth_mm - TABLE_MM) < 0.5)
    assert (near | far)[valid].mean() > 0.99  # depth units (0.1 mm) converted to mm exactly
    # after alignment the near depth lies on the orange colour pixels (same rays): every
    # orange pixel has the box's depth, and the two regions share their centre; rs.align
    # spreads each (coarser) depth pixel over its footprint, so the depth region is ~2 px wider
    assert near[orange].all()
    (r_n, c_n), (r_o, c_o) = np.nonzero(near), np.nonzero(orange)
    assert abs(r_n.mean() - r_o.mean()) < 0.5 and abs(c_n.mean() - c_o.mean()) < 0.5
    assert c_o.mean() - COLOR.cx == pytest.approx(BOX_X_MM / BOX_MM * COLOR.fx, abs=1.0)
    assert 0 <= (c_n.max() - c_n.min()) - (c_o.max() - c_o.min()) <= 5


def test_deprojection_puts_the_table_and_box_where_they_are(recording: Path) -> None:
    cam = RealSenseCamera(RealSenseSettings(recording=recording))
    cam.open()
    try:
        frame = cam.capture()
    finally:
        cam.close()
    u_box = COLOR.cx + BOX_X_MM / BOX_MM * COLOR.fx
    p = deproject(frame.intrinsics, np.array(u_box), np.array(36.0), np.array(frame.depth_mm[36, int(u_box)]))
    assert np.allclose(p, [BOX_X_MM, 0.0, BOX_MM], atol=0.2)
    p = deproject(frame.intrinsics, np.array(5.0), np.array(5.0), np.array(frame.depth_mm[5, 5]))
    assert p[2] == pytest.approx(TABLE_MM, abs=0.2)
    assert p[0] == pytest.approx((5.0 - COLOR.cx) / COLOR.fx * TABLE_MM, abs=0.1)
    pts = depth_to_points(frame)
    box = pts[np.abs(pts[:, 2] - BOX_MM) < 0.5]
    assert np.all(np.abs(box[:, 0] - BOX_X_MM) <= BOX_HALF_MM + 8.0)  # edges within a depth pixel's footprint
    assert np.all(np.abs(box[:, 1]) <= BOX_HALF_MM + 8.0)
    assert box[:, 0].mean() == pytest.approx(BOX_X_MM, abs=1.0)


def test_missing_recording_and_no_device_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="not found"):
        RealSenseCamera(RealSenseSettings(recording=tmp_path / "none.db3")).open()
    with pytest.raises(CameraError, match="no RealSense camera connected|not connected"):
        RealSenseCamera(RealSenseSettings(serial="123456789")).open()
    with pytest.raises(ValueError):
        RealSenseSettings(serial="1", recording=tmp_path / "x.db3")
