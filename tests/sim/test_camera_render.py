"""The end-effector camera: colours, depth against the geometry, deprojection."""

from __future__ import annotations

import numpy as np
import pytest

from liverfsm.drivers.base import Calibration
from liverfsm.drivers.sim.camera_render import CameraRenderer, deproject, project
from liverfsm.drivers.sim.profiles import camera_params_for
from liverfsm.drivers.sim.phantom import make_phantom
from liverfsm.geometry import apply, invert, make_T, probe_down_pose, rot_z

T_BASE_FROM_PHANTOM = make_T(rot_z(0.04), np.array([480.0, 15.0, 0.0]))


@pytest.fixture(scope="module")
def phantom():
    return make_phantom(0)


def camera_pose(tcp_xyz: tuple[float, float, float]) -> np.ndarray:
    return probe_down_pose(np.array(tcp_xyz)) @ Calibration().T_tcp_from_camera()


def geometry_z_error(phantom, frame) -> np.ndarray:
    """|depth-derived height - true surface height| per valid pixel (mm)."""
    v, u = np.nonzero(frame.depth_mm > 0)
    d = frame.depth_mm[v, u]
    i = frame.intrinsics
    cam = np.stack([(u - i.cx) / i.fx * d, (v - i.cy) / i.fy * d, d], axis=1)
    p = apply(invert(T_BASE_FROM_PHANTOM) @ frame.T_base_from_camera, cam)
    top = phantom.surface_z_mm(p[:, 0], p[:, 1])
    truth = np.where(np.isnan(top), 0.0, top)
    return np.abs(p[:, 2] - truth)


@pytest.mark.parametrize("profile", ["ideal", "bench"])
def test_body_is_orange_brown_and_depth_matches_geometry(phantom, profile) -> None:
    cam = CameraRenderer(phantom, camera_params_for(profile), seed=0)
    f = cam.render(camera_pose((480.0, 15.0, 430.0)), T_BASE_FROM_PHANTOM)
    assert f.rgb.shape == (240, 424, 3) and f.depth_mm.shape == (240, 424)
    assert f.depth_mm.dtype == np.float32
    # the body's top centre, projected into the image
    top = apply(T_BASE_FROM_PHANTOM, np.array([0.0, 0.0, phantom.surface_z_mm(np.array(0.0), np.array(0.0))]))
    u, v = np.rint(project(f.intrinsics, apply(invert(f.T_base_from_camera), top))).astype(int)
    r, g, b = f.rgb[v - 3 : v + 4, u - 3 : u + 4].reshape(-1, 3).mean(axis=0)
    assert r > g > b and 60 < r < 170 and abs(r - 99) < 45 and abs(g - 55) < 30 and abs(b - 34) < 25
    # the table beside the body is grey
    corner = f.rgb[5:15, 380:420].reshape(-1, 3).mean(axis=0)
    assert np.ptp(corner) < 15 and 70 < corner.mean() < 180
    err = geometry_z_error(phantom, f)
    assert (f.depth_mm > 0).mean() > 0.8
    if profile == "ideal":
        assert np.percentile(err, 99) < 1.5
    else:
        # stereo noise: sigma = z^2 * disparity noise / (fx * baseline); |N(0, 1)| has median 0.674
        p = camera_params_for(profile)
        d = f.depth_mm[f.depth_mm > 0]
        sigma = d**2 * p.disparity_noise_px / (p.fx * p.baseline_mm)
        assert 0.55 < np.median(err / sigma) < 0.85
        near = d < 400.0  # the body's top, about 370 mm away
        assert near.sum() > 5000 and np.median(err[near]) < 3.0
        assert (f.depth_mm[:, :5] == 0).all()  # the stereo pair's invalid band on the left


def test_empty_table_without_body(phantom) -> None:
    cam = CameraRenderer(phantom, camera_params_for("ideal"), seed=0)
    f = cam.render(camera_pose((480.0, 15.0, 430.0)), T_BASE_FROM_PHANTOM, show_body=False)
    rgb = f.rgb.reshape(-1, 3).astype(int)
    assert (rgb[:, 0] - rgb[:, 2] < 20).all()  # nothing orange-brown
    assert np.percentile(geometry_z_error_table(f), 99) < 1.0


def geometry_z_error_table(frame) -> np.ndarray:
    v, u = np.nonzero(frame.depth_mm > 0)
    d = frame.depth_mm[v, u]
    i = frame.intrinsics
    cam = np.stack([(u - i.cx) / i.fx * d, (v - i.cy) / i.fy * d, d], axis=1)
    return np.abs(apply(frame.T_base_from_camera, cam)[:, 2])


def test_same_time_same_frame_and_lighting_varies_by_seed(phantom) -> None:
    T = camera_pose((480.0, 15.0, 430.0))
    a = CameraRenderer(phantom, camera_params_for("bench"), seed=0)
    b = CameraRenderer(phantom, camera_params_for("bench"), seed=5)
    fa, fa2 = a.render(T, T_BASE_FROM_PHANTOM, t_s=1.0), a.render(T, T_BASE_FROM_PHANTOM, t_s=1.0)
    assert np.array_equal(fa.rgb, fa2.rgb) and np.array_equal(fa.depth_mm, fa2.depth_mm)
    fb = b.render(T, T_BASE_FROM_PHANTOM, t_s=1.0)
    assert abs(fa.rgb.astype(float).mean() - fb.rgb.astype(float).mean()) > 0.5


def test_deprojection_round_trips() -> None:
    intr = camera_params_for("bench").intrinsics()
    for u, v, z in ((0.0, 0.0, 300.0), (211.9, 119.6, 150.0), (400.5, 230.25, 512.0)):
        p = deproject(intr, u, v, z)
        assert p[2] == z
        np.testing.assert_allclose(project(intr, p), [u, v], atol=1e-9)
    np.testing.assert_allclose(deproject(intr, intr.cx, intr.cy, 250.0), [0.0, 0.0, 250.0])
