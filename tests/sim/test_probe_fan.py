"""The paper's probe in the twin (issue 14, points 1, 2 and 6), with numbers.

The convex array's fan and its mask, partial volume through the elevational slab, the lumen's
grey level against liver, out-of-plane speckle decorrelation, reverberation, and the same
frame for the same pose and seed.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage as ndi

from liverfsm.drivers.sim.phantom import Tissue, make_phantom
from liverfsm.drivers.sim.ultrasound import UltrasoundSim, visible_labels
from liverfsm.drivers.sim.profiles import ultrasound_params_for
from liverfsm.fan import FanGeometry
from liverfsm.geometry import probe_down_pose

LUMENS = [Tissue.IVC, Tissue.RHV, Tissue.MHV, Tissue.LHV, Tissue.PORTAL, Tissue.AORTA]
FAN = FanGeometry(radius_mm=50.0, angle_deg=60.0, depth_mm=150.0)


@pytest.fixture(scope="module")
def phantom():
    return make_phantom(0)


@pytest.fixture(scope="module")
def bench(phantom):
    """``bench``: the paper's probe."""
    return UltrasoundSim(phantom, ultrasound_params_for("bench"), seed=1)


def pose_on_body(phantom, x: float, y: float, press_mm: float = 10.0) -> np.ndarray:
    top = float(phantom.surface_z_mm(np.array(x), np.array(y)))
    return probe_down_pose(np.array([x, y, top - press_mm]))


def test_fan_mask_geometry() -> None:
    m = FAN.mask((300, 160), (0.5, 0.5))
    # top row: the chord through the face's middle, 2 R tan(30 deg) = 57.7 mm wide
    assert m[0].sum() == 116
    # the frame's edge column (y = 39.75 mm) enters the fan where (z + R) tan(30 deg) = 39.75: z = 18.8 mm
    assert m[:, 0].argmax() == 38
    # bottom row (z = 149.75 mm): inside the far arc r <= 200 mm only for |y| <= 10 mm
    assert m[-1].sum() == 40
    assert abs(m.mean() - 0.973) < 0.001
    # the centre line is all inside; a point just beyond the opening angle is not
    assert m[:, 79].all() and m[:, 80].all()
    assert not FAN.contains_probe_yz(np.array(61.0 * np.tan(np.radians(30.5))), np.array(11.0))
    assert FAN.contains_probe_yz(np.array(61.0 * np.tan(np.radians(29.5))), np.array(11.0))


def test_scan_conversion_maps_put_each_line_on_its_ray() -> None:
    y, z = FAN.beam_yz(300, 160, 0.5)
    line, sample = FAN.scan_conversion_maps((300, 160), (0.5, 0.5), 160, 0.5)
    # the centre column is the ray between lines 79 and 80, sample index = row
    assert np.allclose(line[:, 79:81].mean(axis=1), 79.5, atol=1e-3)
    assert np.allclose(sample[:, 79], np.arange(300), atol=0.02)
    # line 0 points to the image's low columns (probe +y), at -29.8 deg
    assert y[-1, 0] > 0 and np.isclose(np.degrees(np.arctan2(y[-1, 0], z[-1, 0] + 50.0)), 30.0 - 60.0 / 320, atol=1e-6)


def test_fan_frame_is_black_outside_the_fan_and_repeatable(phantom, bench) -> None:
    c = phantom.confluence_mm
    T = pose_on_body(phantom, c[0], c[1])
    a, la = bench.render(T, 20.0, with_labels=True)
    b, lb = bench.render(T, 20.0, with_labels=True)
    assert np.array_equal(a, b) and np.array_equal(la, lb)  # same pose and seed: the same frame
    other = UltrasoundSim(phantom, ultrasound_params_for("bench_cl"), seed=2)
    assert np.mean(other.render(T, 20.0)[0] != a) > 0.5
    inside = bench.fan.mask(bench.shape, bench.spacing_mm)
    assert not a[~inside].any()
    assert np.mean(a[inside & (la == Tissue.LIVER)] > 0) > 0.99
    assert bench.params.fan == bench.fan and ultrasound_params_for("bench_linear").fan is None


def test_partial_volume_contrast_of_a_vessel_against_slab_thickness(phantom) -> None:
    """A thicker slab mixes the surrounding liver into the lumen: contrast falls monotonically.

    Linear probe, no side lobes or edge shadows, a constant slab (``elevation_spread`` 0),
    so the slab alone sets the lumen's level.
    """
    base = ultrasound_params_for("bench_cl").model_copy(
        update=dict(probe="linear", sidelobe_db=-120.0, reverberation=0.0, edge_shadow_db_per_mm=0.0, elevation_spread=0.0)
    )
    c = phantom.confluence_mm
    T = pose_on_body(phantom, c[0] + 20.0, c[1] + 30.0)
    contrast = []
    for fwhm in (0.0, 3.0, 6.0, 10.0):
        st = UltrasoundSim(phantom, base.model_copy(update={"elevation_fwhm_mm": fwhm}), seed=1).render_stages(T, 20.0)
        vessel = np.isin(st.labels, LUMENS)
        lumen = ndi.binary_erosion(vessel, iterations=2)
        ring = ndi.binary_dilation(vessel, iterations=12) & ~ndi.binary_dilation(vessel, iterations=4) & (st.labels == Tissue.LIVER)
        contrast.append(20 * np.log10(st.envelope[lumen].mean() / st.envelope[ring].mean()))
    # measured: -26.2, -24.2, -22.1, -21.3 dB
    assert np.all(np.diff(contrast) > 0.3)
    assert contrast[0] < -25.0 and contrast[-1] > -23.0


def test_lumen_grey_against_liver(phantom, bench) -> None:
    """The IVC's lumen (eroded 1.5 mm from the wall) against liver, on bench frames.

    Side-lobe clutter (-14 dB, 5 mm reach) and the slab lift the lumen off the display's
    floor near the walls; the middle of a 20 mm IVC stays near anechoic. Measured: lumen
    envelope 24-27 dB under liver, lumen median grey 0-7 against liver 120-129.
    """
    c = phantom.confluence_mm
    levels, greys, liver = [], [], []
    for dx, dy in ((4.0, 8.0), (0.0, 0.0), (-20.0, 0.0), (40.0, 0.0)):
        st = bench.render_stages(pose_on_body(phantom, c[0] + dx, c[1] + dy), 20.0)
        ivc = ndi.binary_erosion(st.labels == Tissue.IVC, iterations=3)
        liv = st.labels == Tissue.LIVER
        assert ivc.sum() > 500
        levels.append(20 * np.log10(st.envelope[ivc].mean() / st.envelope[liv].mean()))
        greys.append(np.median(st.image[ivc]))
        liver.append(np.median(st.image[liv]))
    assert all(-30.0 < v < -20.0 for v in levels)
    assert max(greys) < 30 and min(liver) > 110
    # without side lobes and slab (the old thin linear plane) the lumen is darker still
    old = bench.params.model_copy(update=dict(probe="linear", sidelobe_db=-120.0, elevation_fwhm_mm=0.0))
    st = UltrasoundSim(phantom, old, seed=1).render_stages(pose_on_body(phantom, c[0] + 4.0, c[1] + 8.0), 20.0)
    ivc = ndi.binary_erosion(st.labels == Tissue.IVC, iterations=3)
    assert 20 * np.log10(st.envelope[ivc].mean() / st.envelope[st.labels == Tissue.LIVER].mean()) < levels[0] - 1.0


def test_speckle_decorrelates_gradually_out_of_plane(phantom, bench) -> None:
    """Moving the probe along the slab's normal decorrelates the speckle over about the slab.

    Measured (bench): correlation 1.0, 0.88, 0.69, 0.45, 0.20 at 0, 0.25, 0.5, 1, 2 mm (the
    old thin plane: 0.98 at 0.25 mm, then 0.26 in one step at 0.5 mm).
    """
    c = phantom.confluence_mm
    a = bench.render_stages(pose_on_body(phantom, c[0] + 60.0, c[1]), 20.0)
    rho = []
    for d in (0.25, 0.5, 1.0, 2.0):
        b = bench.render_stages(pose_on_body(phantom, c[0] + 60.0 + d, c[1]), 20.0)
        m = (a.labels == Tissue.LIVER) & (b.labels == Tissue.LIVER)
        rho.append(np.corrcoef(a.envelope[m], b.envelope[m])[0, 1])
    assert np.all(np.diff(rho) < 0)
    assert rho[0] > 0.8 and 0.55 < rho[1] < 0.8 and rho[3] < 0.3


def test_reverberation_repeats_the_skin_echo_at_twice_its_depth(phantom) -> None:
    p = ultrasound_params_for("bench_cl").model_copy(update=dict(probe="linear", clutter=0.0))
    T = pose_on_body(phantom, phantom.confluence_mm[0] + 60.0, phantom.confluence_mm[1], press_mm=6.0)
    on = UltrasoundSim(phantom, p, seed=1).render_stages(T, 20.0)
    off = UltrasoundSim(phantom, p.model_copy(update={"reverberation": 0.0}), seed=1).render_stages(T, 20.0)
    # the interface below the fat layer (7 mm deep here) and its first multiple
    fat = on.labels == Tissue.FAT
    fat_end = int(np.median(fat.shape[0] - np.argmax(fat[::-1], axis=0)))
    assert 4 < fat_end < 50
    gain_db = 20 * np.log10(on.envelope.mean(axis=1) / off.envelope.mean(axis=1))
    multiple = slice(int(1.5 * fat_end), int(2.5 * fat_end))
    assert gain_db[multiple].max() > 1.5  # measured: 2.0 dB at twice the fat's depth
    # interfaces deeper than reverberation_depth_mm (25 mm) do not reverberate: nothing beyond 3 x 25 mm
    assert np.abs(gain_db[150:]).max() < 0.05


def test_convex_face_edges_couple_last(phantom, bench) -> None:
    """At light force only the middle of the convex face touches: the fan's edges stay dark."""
    c = phantom.confluence_mm
    light = bench.render_stages(pose_on_body(phantom, c[0] + 40.0, c[1], press_mm=0.5), 1.5)
    full = bench.render_stages(pose_on_body(phantom, c[0] + 40.0, c[1], press_mm=10.0), 20.0)
    assert light.coupled.sum() < full.coupled.sum()
    assert full.coupled[len(full.coupled) // 2 - 20 : len(full.coupled) // 2 + 20].all()


def test_visible_labels_shadow_fans_out_from_the_apex() -> None:
    """A rib in a fan frame hides what lies along its rays, not down its columns."""
    rows, cols = 300, 160
    labels = np.full((rows, cols), Tissue.LIVER, np.uint8)
    labels[40:44, 60:80] = Tissue.BONE  # 20 mm deep, from the centre line to 9.75 mm to the side
    labels[200:, :] = Tissue.MHV  # a vessel layer deep down
    hidden = np.flatnonzero((visible_labels(labels, FAN, (0.5, 0.5)) == Tissue.BODY)[250])
    # its rays (up to atan(9.75 / 70) from the centre line) reach y = 24.4 mm at z = 125 mm: columns 31-79
    assert abs(hidden.min() - 31) <= 3 and hidden.max() == 79  # lines 1.1 mm apart at that depth: +-2 px
    col_shadow = visible_labels(labels)  # a linear probe: straight down
    assert np.array_equal(np.flatnonzero((col_shadow == Tissue.BODY)[250]), np.arange(60, 80))
