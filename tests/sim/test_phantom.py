"""The procedural phantom: anatomy in range, seeds, files that SimpleITK reads back."""

from __future__ import annotations

import json

import numpy as np
import pytest
import SimpleITK as sitk

from liverfsm.drivers.sim.phantom import HVLabel, PhantomSpec, Tissue, make_phantom, write_phantom
from liverfsm.geometry import apply, image_T_physical_from_index


@pytest.fixture(scope="module")
def phantom():
    return make_phantom(0)


def test_body_surface_is_adult_abdomen_and_nan_off_body(phantom) -> None:
    z = phantom.surface_z_mm(np.array([0.0, 0.0, 0.0, 200.0]), np.array([0.0, 100.0, 140.0, 0.0]))
    assert z[0] == pytest.approx(phantom.spec.height_mm)
    assert 0 < z[1] < z[0]
    assert np.isnan(z[2]) and np.isnan(z[3])
    grid = phantom.surface_z_mm(np.zeros((3, 4)), np.zeros((3, 4)))
    assert grid.shape == (3, 4)


def test_confluence_lies_60_to_120_mm_deep_near_the_centre(phantom) -> None:
    c = phantom.confluence_mm
    depth = float(phantom.surface_z_mm(np.array(c[0]), np.array(c[1]))) - c[2]
    assert 60.0 < depth < 120.0
    assert abs(c[0]) < 60.0 and abs(c[1]) < 40.0
    # the three HVs and the IVC all within 15 mm of it
    pts = c + np.stack(np.meshgrid(*[np.arange(-15.0, 15.1, 1.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    near = set(np.unique(phantom.tissue.lookup(pts)).tolist())
    assert {Tissue.IVC, Tissue.RHV, Tissue.MHV, Tissue.LHV} <= near


def test_vessel_radii_are_anatomical_and_taper(phantom) -> None:
    ivc = phantom.vessels[HVLabel.IVC][0]
    assert 10.0 <= ivc.radii.min() and ivc.radii.max() <= 12.0
    for label in (HVLabel.RHV, HVLabel.MHV, HVLabel.LHV):
        tubes = phantom.vessels[label]
        assert 4.0 <= tubes[0].radii[0] <= 6.0
        assert len(tubes) >= 3  # stub, trunk and at least one branching
        assert min(t.radii.min() for t in tubes) < 0.7 * tubes[0].radii[0]  # tapers down the tree


def test_anatomy_holds_every_structure(phantom) -> None:
    counts = np.bincount(phantom.tissue.labels.ravel(), minlength=len(Tissue))
    for t in (Tissue.LIVER, Tissue.IVC, Tissue.RHV, Tissue.MHV, Tissue.LHV, Tissue.PORTAL, Tissue.PORTAL_WALL, Tissue.BONE):
        assert counts[t] > 1000, t.name


def test_a_different_seed_gives_a_different_tree(phantom) -> None:
    other = make_phantom(1)
    a = np.isin(phantom.tissue.labels, [2, 3, 4])
    b = np.isin(other.tissue.labels, [2, 3, 4])
    dice = 2 * (a & b).sum() / (a.sum() + b.sum())
    assert dice < 0.6
    assert np.linalg.norm(phantom.confluence_mm - other.confluence_mm) > 1.0


def test_same_seed_same_phantom_without_the_cache() -> None:
    spec = PhantomSpec(ct_spacing_mm=2.0)
    a = make_phantom.__wrapped__(5, spec)
    b = make_phantom.__wrapped__(5, spec)
    assert np.array_equal(a.tissue.labels, b.tissue.labels)
    assert np.array_equal(sitk.GetArrayFromImage(a.ct_image()), sitk.GetArrayFromImage(b.ct_image()))


def test_the_annotation_keeps_the_ivc_only_near_the_confluence() -> None:
    ph = make_phantom(3, PhantomSpec(ct_spacing_mm=1.6))
    full, ann = sitk.GetArrayFromImage(ph.hv_label_image()), sitk.GetArrayFromImage(ph.annotation_image())
    s_mm = ph.hv_label_image().GetOrigin()[2] + np.arange(full.shape[0]) * 1.6
    conf_s = apply(ph.T_ct_from_phantom, ph.confluence_mm)[2]
    ivc_s = lambda lab: s_mm[np.nonzero((lab == HVLabel.IVC).any(axis=(1, 2)))[0]]  # noqa: E731
    assert np.ptp(ivc_s(full)) > 250.0  # the IVC runs the body's length (300 mm)
    assert np.all(np.abs(ivc_s(ann) - conf_s) <= 80.0) and np.ptp(ivc_s(ann)) > 155.0
    for label in (HVLabel.RHV, HVLabel.MHV, HVLabel.LHV, HVLabel.PORTAL):  # the veins stay whole
        assert np.array_equal(full == label, ann == label)
    whole = make_phantom(3, PhantomSpec(ct_spacing_mm=1.6, annotation_ivc_margin_mm=None))
    assert np.array_equal(sitk.GetArrayFromImage(whole.annotation_image()), full)


def test_ct_and_label_survive_a_nifti_round_trip(tmp_path) -> None:
    ph = make_phantom(2, PhantomSpec(ct_spacing_mm=1.6))
    files = write_phantom(ph, tmp_path)
    ct, hv = sitk.ReadImage(str(files.ct)), sitk.ReadImage(str(files.hv_label))
    for img, ref in ((ct, ph.ct_image()), (hv, ph.annotation_image())):
        assert img.GetSize() == ref.GetSize()
        np.testing.assert_allclose(img.GetSpacing(), ref.GetSpacing(), atol=1e-5)
        np.testing.assert_allclose(img.GetOrigin(), ref.GetOrigin(), atol=1e-4)
        np.testing.assert_allclose(img.GetDirection(), np.eye(3).ravel(), atol=1e-6)
    lab = sitk.GetArrayFromImage(hv)
    assert set(np.unique(lab).tolist()) == {int(v) for v in HVLabel}
    assert np.array_equal(lab, sitk.GetArrayFromImage(ph.annotation_image()))
    # the CT grid maps onto the phantom frame: a CT voxel of the IVC label is IVC tissue there
    idx = np.argwhere(lab == HVLabel.IVC)[100][::-1].astype(float)
    p_ct = apply(image_T_physical_from_index(hv), idx)
    assert ph.tissue.lookup(apply(ph.T_phantom_from_ct, p_ct)[None])[0] == Tissue.IVC
    hu = sitk.GetArrayFromImage(ct)
    liver = ph._ct_array_order(ph.tissue.labels) == Tissue.LIVER
    assert abs(np.mean(hu[liver]) - 70) < 2 and 8 < np.std(hu[liver]) < 16  # liver HU with noise
    desc = json.loads(files.description.read_text())
    assert desc["seed"] == 2 and np.allclose(desc["T_phantom_from_ct"], ph.T_phantom_from_ct)
    targets = json.loads(files.targets.read_text())["targets_ct_mm"]
    assert len(targets) >= 3


def test_targets_lie_in_liver_and_grid_spans_the_evaluation_plane(phantom) -> None:
    t = phantom.default_targets_ct_mm()
    assert t.shape[1] == 3 and len(t) >= 3
    p = apply(phantom.T_phantom_from_ct, t)
    assert np.all(phantom.tissue.lookup(p) == Tissue.LIVER)
    g = phantom.target_grid_ct_mm()
    assert g.shape == (100, 3)
    # CT LPS: L = phantom y (100 mm span), S = -phantom x (20 mm span), one P (depth)
    assert np.ptp(g[:, 0]) == pytest.approx(100.0)
    assert np.ptp(g[:, 2]) == pytest.approx(20.0)
    assert np.ptp(g[:, 1]) == pytest.approx(0.0)
    inside = phantom.tissue.lookup(apply(phantom.T_phantom_from_ct, g))
    assert np.mean(np.isin(inside, [Tissue.LIVER, 1, 2, 3, 4, 5, Tissue.VESSEL_WALL, Tissue.PORTAL_WALL])) > 0.8
    g2 = phantom.target_grid_ct_mm(n_lr=3, n_is=2, depth_mm=70.0)
    assert g2.shape == (6, 3)
