"""B-mode realism checks with numbers, and the probe compression field."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from liverfsm.drivers.sim.deformation import (
    DeformationParams,
    displacement_probe_mm,
    undeformed_from_deformed_mm,
)
from liverfsm.drivers.sim.phantom import Tissue, make_phantom
from liverfsm.drivers.sim.ultrasound import UltrasoundSim, visible_labels
from liverfsm.drivers.sim.profiles import ultrasound_params_for
from liverfsm.geometry import probe_down_pose

LUMENS = [Tissue.IVC, Tissue.RHV, Tissue.MHV, Tissue.LHV, Tissue.PORTAL, Tissue.AORTA]


@pytest.fixture(scope="module")
def phantom():
    return make_phantom(0)


@pytest.fixture(scope="module")
def linear(phantom):
    """bench's world through the linear thin plane (``bench_linear``, the bench until 2026-12-15)."""
    return UltrasoundSim(phantom, ultrasound_params_for("bench_linear"), seed=1)


@pytest.fixture(scope="module")
def fan(phantom):
    """``bench``: the paper's convex probe, radial beam lines, scan-converted."""
    return UltrasoundSim(phantom, ultrasound_params_for("bench"), seed=1)


def pose_on_body(phantom, x: float, y: float, press_mm: float = 10.0) -> np.ndarray:
    top = float(phantom.surface_z_mm(np.array(x), np.array(y)))
    return probe_down_pose(np.array([x, y, top - press_mm]))


def test_default_geometry(linear) -> None:
    assert linear.shape == (300, 160)
    assert linear.spacing_mm == (0.5, 0.5)
    img, lab = linear.render(pose_on_body(linear.phantom, 0.0, 0.0), 20.0)
    assert img.shape == (300, 160) and img.dtype == np.uint8 and lab is None


@pytest.mark.parametrize("profile", ["ideal", "bench"])
def test_speckle_snr_in_homogeneous_liver_is_rayleigh(phantom, profile) -> None:
    sim = UltrasoundSim(phantom, ultrasound_params_for(profile), seed=1)
    c = phantom.confluence_mm
    snrs = []
    for dx in (-15.0, 25.0, 65.0):
        for dy in (-30.0, 0.0, 30.0):
            st = sim.render_stages(pose_on_body(phantom, c[0] + dx, c[1] + dy), 20.0)
            clean = np.isin(st.labels, [Tissue.LIVER, Tissue.BODY, Tissue.FAT, Tissue.GEL])
            ok = np.cumprod(clean, axis=0).astype(bool) & (st.labels == Tissue.LIVER)  # nothing above
            win = ndi.uniform_filter(ok.astype(float), (40, 40)) > 0.999
            for r in range(20, 280, 40):
                for col in range(20, 140, 40):
                    if win[r, col]:
                        e = st.envelope[r - 20 : r + 20, col - 20 : col + 20]
                        snrs.append(e.mean() / e.std())
    assert len(snrs) >= 10
    assert abs(np.mean(snrs) - 1.91) < 0.191


def test_vessel_lumen_is_over_20_db_darker_than_liver(phantom, linear) -> None:
    c = phantom.confluence_mm
    st = linear.render_stages(pose_on_body(phantom, c[0] + 5.0, c[1]), 20.0)
    lumen = ndi.binary_erosion(np.isin(st.labels, LUMENS), iterations=3)
    ring = ndi.binary_dilation(lumen, iterations=12) & ~ndi.binary_dilation(lumen, iterations=6)
    ring &= st.labels == Tissue.LIVER
    assert lumen.sum() > 200 and ring.sum() > 200
    contrast_db = 20 * np.log10(st.envelope[ring].mean() / st.envelope[lumen].mean())
    assert contrast_db > 20.0
    assert st.image[lumen].mean() + 60 < st.image[ring].mean()


def _line_angles(sim: UltrasoundSim) -> np.ndarray:
    """(rows, cols) angle of each pixel's scan line: its column for a linear probe, its ray from the apex in a fan."""
    rows, cols = sim.shape
    if sim.fan is None:
        return np.broadcast_to(np.arange(cols, dtype=float)[None, :], (rows, cols))
    y, z = sim.fan.pixel_yz(sim.shape, sim.spacing_mm)
    step = np.radians(sim.fan.angle_deg) / sim.params.fan_lines
    return np.broadcast_to(np.arctan2(-y, z + sim.fan.radius_mm) / step, (rows, cols))


@pytest.mark.parametrize("probe", ["linear", "fan"])
def test_bone_casts_a_shadow_over_20_db(phantom, request, probe) -> None:
    sim = request.getfixturevalue(probe)
    line = np.rint(_line_angles(sim)).astype(int)
    line -= line.min()
    # search the flank for a frame with a rib under part of the probe
    for x in np.arange(-120.0, 0.0, 6.0):
        st = sim.render_stages(pose_on_body(phantom, x, -60.0), 20.0)
        bone = st.labels == Tissue.BONE
        hit = np.zeros(line.max() + 1, bool)
        hit[line[:80][bone[:80]]] = True  # scan lines through a rib in the top 40 mm
        if 20 <= hit.sum() <= 120:
            break
    else:
        pytest.fail("no rib found under the probe")
    through = np.zeros(line.max() + 1, bool)
    through[line[bone]] = True
    if sim.fan is not None:  # deep, a fan's lines lie 1.3 mm apart: skip the 3 lines at each edge that the lateral PSF lights
        hit = ndi.binary_erosion(hit, iterations=3)
    deep = slice(180, 240)  # 90-120 mm, well below any rib
    inside = sim.fan.mask(sim.shape, sim.spacing_mm)[deep] if sim.fan is not None else np.ones((60, sim.shape[1]), bool)
    shadowed, clear = hit[line[deep]] & inside, ~through[line[deep]] & inside
    drop_db = 20 * np.log10(st.envelope[deep][clear].mean() / st.envelope[deep][shadowed].mean())
    assert drop_db > 20.0
    # a fan's shadow edges are interpolated between scan lines, and a rib fills only part of the slab
    assert np.percentile(st.transmission[deep][shadowed], 100 if sim.fan is None else 95) < 0.7


def test_visible_labels_drop_vessels_in_a_shadow_only() -> None:
    col = np.array([Tissue.GEL, Tissue.FAT, Tissue.MHV, Tissue.BONE, Tissue.LIVER, Tissue.RHV, Tissue.IVC], dtype=np.uint8)
    off_body = np.array([Tissue.AIR, Tissue.AIR, Tissue.LHV, Tissue.LIVER, Tissue.PORTAL, Tissue.LIVER, Tissue.LIVER], dtype=np.uint8)
    clear = np.array([Tissue.GEL, Tissue.LIVER, Tissue.LHV, Tissue.LIVER, Tissue.PORTAL, Tissue.IVC, Tissue.LIVER], dtype=np.uint8)
    out = visible_labels(np.stack([col, off_body, clear], axis=1))
    # above the rib the MHV stays; below it the RHV and IVC become plain tissue
    assert out[:, 0].tolist() == [Tissue.GEL, Tissue.FAT, Tissue.MHV, Tissue.BONE, Tissue.LIVER, Tissue.BODY, Tissue.BODY]
    # an uncoupled column (air under the face) shows nothing
    assert out[:, 1].tolist() == [Tissue.AIR, Tissue.AIR, Tissue.BODY, Tissue.LIVER, Tissue.BODY, Tissue.LIVER, Tissue.LIVER]
    assert np.array_equal(out[:, 2], clear)


def test_posterior_enhancement_below_the_ivc(phantom) -> None:
    sim = UltrasoundSim(phantom, ultrasound_params_for("ideal"), seed=1)
    st = sim.render_stages(pose_on_body(phantom, phantom.confluence_mm[0] + 40.0, phantom.confluence_mm[1]), 20.0)
    ivc_cols = (st.labels == Tissue.IVC).sum(axis=0) > 30
    rows = np.flatnonzero((st.labels[:, ivc_cols] == Tissue.IVC).any(axis=1))
    below = slice(rows.max() + 4, rows.max() + 14)
    liver_below = st.labels[below] == Tissue.LIVER
    # the same depth band in columns whose path holds no vessel
    path_clean = ~np.isin(st.labels[: rows.max() + 14], LUMENS + [Tissue.BONE, Tissue.VESSEL_WALL]).any(axis=0)
    env_below = st.envelope[below][:, ivc_cols][liver_below[:, ivc_cols]]
    env_side = st.envelope[below][:, path_clean][liver_below[:, path_clean]]
    assert env_below.size > 100 and env_side.size > 100
    assert 20 * np.log10(env_below.mean() / env_side.mean()) > 2.0


def test_identical_pose_and_seed_give_identical_frames(phantom, linear) -> None:
    T = pose_on_body(phantom, -10.0, -15.0)
    a, la = linear.render(T, 20.0, with_labels=True)
    b, lb = linear.render(T, 20.0, with_labels=True)
    assert np.array_equal(a, b) and np.array_equal(la, lb)
    other = UltrasoundSim(phantom, ultrasound_params_for("bench_linear"), seed=2)
    c, lc = other.render(T, 20.0, with_labels=True)
    assert np.array_equal(la, lc)  # same tissue ...
    assert np.mean(a != c) > 0.5  # ... different speckle and noise


def test_speckle_is_fixed_to_the_tissue(phantom) -> None:
    """Moving the probe 2.5 mm laterally shifts the speckle by five columns."""
    sim = UltrasoundSim(phantom, ultrasound_params_for("ideal"), seed=3)
    T = pose_on_body(phantom, 20.0, 0.0)
    T2 = T.copy()
    T2[1, 3] += 2.5  # base +y = image columns
    a = sim.render_stages(T, 20.0).envelope
    b = sim.render_stages(T2, 20.0).envelope
    same = np.corrcoef(a[40:250, 15:145].ravel(), b[40:250, 10:140].ravel())[0, 1]
    unshifted = np.corrcoef(a[40:250, 10:140].ravel(), b[40:250, 10:140].ravel())[0, 1]
    assert same > 0.8 and unshifted < 0.5


def test_no_contact_gives_a_blank_frame_and_light_force_a_dim_one(phantom, linear) -> None:
    T = pose_on_body(phantom, 0.0, 0.0)
    img, lab = linear.render(T, 0.0, with_labels=True)
    assert not img.any() and not lab.any()
    lifted = pose_on_body(phantom, 0.0, 0.0, press_mm=-20.0)  # 20 mm above the skin
    assert not linear.render(lifted, 20.0)[0].any()
    off_body = probe_down_pose(np.array([0.0, 300.0, 50.0]))
    assert not linear.render(off_body, 20.0)[0].any()
    weak = linear.render(T, 1.5)[0].astype(float)
    full = linear.render(T, 20.0)[0].astype(float)
    assert weak.mean() < full.mean() - 40


def test_label_frame_is_the_deformed_geometry(phantom, linear, fan) -> None:
    T = pose_on_body(phantom, phantom.confluence_mm[0], phantom.confluence_mm[1])
    _, lab = linear.render(T, 20.0, with_labels=True)
    pts = linear.pixel_points_phantom_mm(T, 20.0)
    assert pts.shape == (300, 160, 3)
    direct = phantom.tissue.lookup(pts)
    body = lab != Tissue.GEL
    assert np.array_equal(lab[body], direct[body])
    # the fan's labels are its scan lines' samples, scan-converted (nearest): equal but at tissue boundaries
    _, fan_lab = fan.render(T, 20.0, with_labels=True)
    in_fan = fan.fan.mask(fan.shape, fan.spacing_mm)
    outside_ok = np.isin(fan_lab[~in_fan], [Tissue.AIR, Tissue.GEL])
    in_fan &= fan_lab != Tissue.GEL
    assert np.mean(fan_lab[in_fan] == direct[in_fan]) > 0.97 and outside_ok.all()
    rigid = phantom.tissue.lookup(linear.pixel_points_phantom_mm(T, 0.0))
    assert np.mean(rigid != direct) > 0.01  # compression moves what the probe sees
    assert {Tissue.IVC, Tissue.MHV} <= set(np.unique(lab).tolist())


def test_displacement_is_millimetres_at_the_surface_and_vanishes_deep() -> None:
    params = DeformationParams()
    depth = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 20.0], [0.0, 0.0, 100.0], [0.0, 80.0, 0.0]])
    u = displacement_probe_mm(depth, 20.0, params)
    assert 2.0 <= u[0, 2] <= 6.0  # a few mm at 20 N under the probe
    assert u[1, 2] < u[0, 2]
    assert np.linalg.norm(u[2]) < 0.1  # < 0.1 mm at 100 mm depth
    assert np.linalg.norm(u[3]) < 0.1 * u[0, 2]  # fades beyond the footprint
    u10 = displacement_probe_mm(depth, 10.0, params)
    assert u10[0, 2] < u[0, 2]
    assert not displacement_probe_mm(depth, 0.0, params).any()
    q = np.random.default_rng(0).uniform([-10, -40, 0], [10, 40, 150], size=(200, 3))
    p = undeformed_from_deformed_mm(q, 20.0, params)
    np.testing.assert_allclose(p + displacement_probe_mm(p, 20.0, params), q, atol=0.05)  # 3 iterations


@pytest.mark.parametrize("profile", ["ideal", "bench", "bench_linear", "hard"])
def test_profiles_render(phantom, profile) -> None:
    sim = UltrasoundSim(phantom, ultrasound_params_for(profile), seed=4)
    img, _ = sim.render(pose_on_body(phantom, 0.0, 0.0), 20.0)
    assert 40 < img.mean() < 160
    with pytest.raises(ValueError):
        ultrasound_params_for("easy")
