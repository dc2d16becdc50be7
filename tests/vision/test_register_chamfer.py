"""The chamfer refinement's pieces: the trilinear sampler, the Gauss-Newton normal equations, the
focused CT distance map, and Gauss-Newton against Powell on one acquisition."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.ndimage as ndi

from liverfsm.geometry import apply, invert, make_T, rot_z
from liverfsm.vision.register import best_settings, register
from liverfsm.vision.register_chamfer import _Chamfer, _params_to_T, _trilinear
from liverfsm.vision.volume import hv_volume_from_labels
from tests.vision.test_register import acquire, placement, tree_label


def test_trilinear_matches_map_coordinates_and_its_gradient_the_finite_difference() -> None:
    rng = np.random.default_rng(1)
    vol = rng.uniform(0, 5, size=(7, 9, 11)).astype(np.float32)
    idx = np.column_stack([rng.uniform(-1, s, 300) for s in vol.shape])  # some outside: clamped
    val, grad = _trilinear(vol, idx)
    assert np.allclose(val, ndi.map_coordinates(vol, idx.T, order=1, mode="nearest", prefilter=False), atol=1e-5)
    inner = np.column_stack([rng.uniform(0.1, s - 1.1, 200) for s in vol.shape])
    _, g = _trilinear(vol, inner)
    eps = 1e-4
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = eps
        fd = (_trilinear(vol, inner + step)[0] - _trilinear(vol, inner - step)[0]) / (2 * eps)
        assert np.allclose(g[:, axis], fd, atol=2e-3)


@pytest.fixture(scope="module")
def scene():
    label, conf = tree_label(True)
    T_true, R_nom = placement(True, -6.0, (-12.0, 6.0, -2.0))
    conf_base = apply(T_true, conf)
    h_us = acquire(label, T_true, np.array([conf_base[0] + 2.0, conf_base[1] - 3.0, 98.0]))
    return label, T_true, R_nom, h_us


def test_normal_equations_gradient_is_the_cost_gradient(scene) -> None:
    label, T_true, _, h_us = scene
    s = best_settings()
    cham = _Chamfer(h_us, hv_volume_from_labels(label), s, np.random.default_rng(0))
    # 2 mm and 2 degrees off the truth: most residuals below the cap, so the cost is smooth there
    T = make_T(rot_z(np.radians(2.0)), [1.5, -1.0, 1.0]) @ invert(T_true)
    cham.focus([T], s.focus_margin_mm)
    cham.cap = 2.0 * s.robust_mm
    centre = apply(T, h_us.TransformContinuousIndexToPhysicalPoint([c / 2 for c in h_us.GetSize()]))
    cost, H, b = cham.normal_equations(T, centre)
    assert cost == pytest.approx(cham.cost(T), rel=1e-5)
    fd = np.zeros(6)
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-3 if k < 3 else 0.05  # rad, mm
        fd[k] = (cham.cost(_params_to_T(e, centre, T)) - cham.cost(_params_to_T(-e, centre, T))) / (2 * e[k])
    assert np.allclose(2 * b, fd, rtol=0.15, atol=0.02 * np.abs(fd).max())
    assert np.all(np.linalg.eigvalsh(H) > 0)  # six directions constrained


def test_the_focused_distance_map_is_the_whole_map_where_it_reaches(scene) -> None:
    label, T_true, _, h_us = scene
    s = best_settings()
    whole = _Chamfer(h_us, hv_volume_from_labels(label), s, np.random.default_rng(0))
    whole.focus([], None)
    focused = _Chamfer(h_us, hv_volume_from_labels(label), s, np.random.default_rng(0))
    focused.focus([invert(T_true)], s.focus_margin_mm)
    assert focused.ct_dist.size < 0.7 * whole.ct_dist.size
    T = invert(T_true)
    assert np.allclose(focused.forward(T), whole.forward(T))
    assert focused.cost(T) == pytest.approx(whole.cost(T))
    # a point that leaves the focused box counts as capped
    far = make_T(np.eye(3), [0.0, 200.0, 0.0]) @ T
    assert np.all(focused.forward(far) == focused.cap)


@pytest.mark.slow
def test_gauss_newton_reaches_powells_fit_in_a_tenth_of_the_evaluations(scene) -> None:
    label, T_true, R_nom, h_us = scene
    hv = hv_volume_from_labels(label)
    gn = register(h_us, hv, best_settings(), R_base_from_ct_prior=R_nom)
    powell = register(h_us, hv, best_settings().model_copy(update={"optimizer": "powell", "focus_margin_mm": None}), R_base_from_ct_prior=R_nom)
    centre_base = np.asarray(h_us.TransformContinuousIndexToPhysicalPoint([c / 2 for c in h_us.GetSize()]))
    pts = apply(invert(T_true), centre_base + np.random.default_rng(2).uniform(-30, 30, size=(50, 3)))  # CT points under the sweep
    for res in (gn, powell):
        assert np.median(np.linalg.norm(apply(res.T(), pts) - apply(T_true, pts), axis=1)) < 1.0
    assert np.median(np.linalg.norm(apply(gn.T(), pts) - apply(powell.T(), pts), axis=1)) < 0.5
    assert gn.iterations * 10 < powell.iterations
