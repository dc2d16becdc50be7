"""Algorithm 4: composition, recovery of a known placement, the paper preset, the fit quality."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from liverfsm.geometry import apply, invert, make_T, matrix_from_rotvec, probe_down_pose, rot_z, rotvec_from_matrix, translation
from liverfsm.vision.register import RegistrationSettings, best_settings, compose_mapping, fit_quality, paper_settings, register
from liverfsm.vision.slice import ct_plane_mask
from liverfsm.vision.volume import hv_volume_from_labels, stack_masks

# the digital twin's CT axes: x_base = -S, y_base = L, z_base = -P (patient supine, head to -x)
R_TWIN = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
FRAME = (200, 120)  # 100 mm deep x 60 mm wide at 0.5 mm
SPACING = (0.5, 0.5)


def _tube(p: np.ndarray, a, b, r0: float, r1: float) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) <= r0 + (r1 - r0) * t


def tree_label(turned: bool) -> tuple[sitk.Image, np.ndarray]:
    """A small HV tree at 1 mm (base axes: x, y, z up; skin at z = 0), optionally in twin CT axes.

    Returns the label and the confluence in the label's physical frame.
    """
    lo = np.array([-70.0, -60.0, -110.0])
    n = (101, 121, 111)  # (z, y, x)
    z, y, x = np.meshgrid(*(lo[::-1][i] + np.arange(n[i]) for i in range(3)), indexing="ij")
    p = np.stack([x, y, z], axis=-1)
    c = np.array([0.0, 0.0, -60.0])
    arr = np.zeros(n, dtype=np.uint8)
    for lab, a, b, r0, r1 in [
        (1, c + [-65, 0, -10], c + [35, 0, 4], 9.0, 9.0),
        (2, c + [0, -6, 2], c + [-55, -50, 22], 5.0, 2.5),
        (3, c + [2, 3, 5], c + [-60, 8, 40], 4.5, 2.5),
        (4, c + [2, 6, 3], c + [-45, 50, 20], 4.5, 2.0),
        (5, c + [-55, -10, -5], c + [-50, 45, 10], 5.0, 3.5),
    ]:
        arr[_tube(p, a, b, r0, r1) & (arr == 0)] = lab
    img = sitk.GetImageFromArray(arr)
    img.SetOrigin(tuple(lo))
    if not turned:
        return img, c
    # same voxels in twin CT coordinates: x_ct = R^T x_nominal
    img.SetDirection(tuple(R_TWIN.T.ravel()))
    img.SetOrigin(tuple(R_TWIN.T @ lo))
    return img, R_TWIN.T @ c


def acquire(label: sitk.Image, T_base_from_ct: np.ndarray, centre_base: np.ndarray, n: int = 32, length: float = 40.0) -> sitk.Image:
    xs = centre_base[0] + np.linspace(-length / 2, length / 2, n)
    poses = [probe_down_pose(np.array([x, centre_base[1], centre_base[2]])) for x in xs]
    T_ct_from_base = invert(T_base_from_ct)
    masks = np.stack([ct_plane_mask(label, T_ct_from_base @ P, FRAME, SPACING) for P in poses])
    return stack_masks(masks, poses, SPACING)


def placement(label_turned: bool, yaw_deg: float, shift) -> tuple[np.ndarray, np.ndarray]:
    R_nom = R_TWIN if label_turned else np.eye(3)
    T = translation([450.0, 0.0, 100.0] + np.asarray(shift)) @ make_T(rot_z(np.radians(yaw_deg)) @ R_nom)
    return T, R_nom


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(rotvec_from_matrix(A[:3, :3].T @ B[:3, :3]))))


def test_composition_recovers_a_known_mapping_exactly() -> None:
    rng = np.random.default_rng(3)
    T_true = make_T(matrix_from_rotvec(rng.normal(size=3) * 0.3), rng.normal(size=3) * 100)
    T_pu = make_T(matrix_from_rotvec(rng.normal(size=3) * 0.2), rng.normal(size=3) * 50)
    g_us, g_ct = rng.normal(size=3) * 80, rng.normal(size=3) * 80
    # H' = H_US + (g_CT - g_US); the exact uT_c maps CT points to H' points
    T_u_from_ct = invert(T_pu) @ T_true
    T_uc = translation(g_ct - g_us) @ T_u_from_ct
    T = compose_mapping(T_pu, g_us, g_ct, T_uc)
    assert np.allclose(T, T_true, atol=1e-9)
    pts = rng.normal(size=(10, 3)) * 60
    assert np.allclose(apply(T, pts), apply(T_true, pts))


@pytest.mark.parametrize(
    "turned,yaw,shift",
    [
        (True, -9.0, (-20.0, 8.0, -3.0)),
        pytest.param(False, 7.0, (12.0, -15.0, 4.0), marks=pytest.mark.slow),
    ],
)
def test_best_method_recovers_a_known_placement(turned: bool, yaw: float, shift) -> None:
    label, conf = tree_label(turned)
    T_true, R_nom = placement(turned, yaw, shift)
    conf_base = apply(T_true, conf)
    h_us = acquire(label, T_true, np.array([conf_base[0] + 3.0, conf_base[1] - 2.0, 100.0 + shift[2]]))
    res = register(h_us, hv_volume_from_labels(label), best_settings(), R_base_from_ct_prior=R_nom)
    T = res.T()
    assert rotation_error_deg(T, T_true) < 1.0
    pts = apply(invert(T_true), conf_base + np.random.default_rng(0).uniform(-40, 40, size=(50, 3)))
    tre = np.linalg.norm(apply(T, pts) - apply(T_true, pts), axis=1)
    assert np.median(tre) < 1.0
    assert res.after.dice > res.before.dice + 0.1
    assert res.quality > 0.95
    # the mapping is Algorithm 4's composition of the reported pieces
    assert np.allclose(T, compose_mapping(np.eye(4), res.g_us_mm, res.g_ct_mm, np.asarray(res.T_u_from_c)))


@pytest.mark.slow
def test_paper_preset_runs_and_improves_dice() -> None:
    label, conf = tree_label(True)
    T_true, R_nom = placement(True, 4.0, (5.0, -6.0, 0.0))
    conf_base = apply(T_true, conf)
    h_us = acquire(label, T_true, np.array([conf_base[0], conf_base[1], 100.0]))
    # the authors' settings on a smaller crop, so the test stays fast
    s = paper_settings().model_copy(update={"crop_size": 110, "sampling_fraction": 0.1})
    res = register(h_us, hv_volume_from_labels(label), s, R_base_from_ct_prior=R_nom)
    assert 1 <= res.iterations <= 30
    assert res.after.dice > res.before.dice + 0.02  # measured 0.39 -> 0.44
    assert 0.0 < res.before.dice < 1.0


def test_paper_settings_are_the_authors() -> None:
    s = paper_settings()
    assert (s.spacing_mm, s.crop_size, s.metric, s.histogram_bins, s.sampling, s.sampling_fraction) == (
        1.0, 150, "mattes_mi", 20, "regular", 0.2,
    )
    assert (s.learning_rate, s.iterations, s.shrink_factors, s.initializer, s.yaw_starts_deg) == (1.0, 30, [1], "geometry", [0.0])
    with pytest.raises(ValueError):
        RegistrationSettings(metric="bogus")  # type: ignore[arg-type]


def test_fit_quality_separates_right_from_wrong() -> None:
    label, conf = tree_label(False)
    T_true, _ = placement(False, 0.0, (0.0, 0.0, 0.0))
    conf_base = apply(T_true, conf)
    h_us = acquire(label, T_true, np.array([conf_base[0], conf_base[1], 100.0]), n=16)
    h_ct = hv_volume_from_labels(label)
    good = fit_quality(h_us, h_ct, invert(T_true), 2.0)
    wrong = fit_quality(h_us, h_ct, invert(translation([0.0, 15.0, 0.0]) @ T_true), 2.0)
    assert good > 0.99
    assert wrong < 0.6
