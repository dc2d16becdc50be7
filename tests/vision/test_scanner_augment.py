"""Scanner randomisation: the clutter floor lifts a black lumen to its stated level under liver,
gain and dynamic range move grey levels as a scanner's do, the fan drops labels outside it."""

from __future__ import annotations

import numpy as np

from liverfsm.vision.scanner_augment import ScannerAugmentParams, scanner_augment
from liverfsm.vision.train import AugmentParams, augment_sample

DR0, LIVER0 = 55.0, 0.48


def twin_like_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """128 x 64 frame through the twin's display chain: Rayleigh liver, a black lumen (grey ~0)."""
    rows, cols = 128, 64
    amp = rng.rayleigh(1.0 / np.sqrt(np.pi / 2), (rows, cols))  # unit-mean liver speckle
    yy, xx = np.mgrid[:rows, :cols]
    lumen = (yy - 70) ** 2 + (xx - 32) ** 2 <= 10**2
    amp[lumen] = 1e-4
    db = 20 * np.log10(amp) + (LIVER0 * DR0 - DR0)
    return np.clip((db + DR0) / DR0 * 255, 0, 255).astype(np.uint8), lumen


def fixed(**kw: object) -> ScannerAugmentParams:
    base = dict(p=1.0, respeckle_p=0.0, blur_sigma_px=(0.0, 0.0), depth_gain_db=(0.0, 0.0), gain_db=(0.0, 0.0), dynamic_range_db=(60.0, 60.0),
                gamma=(1.0, 1.0), noise_grey=(0.0, 0.0), fan_p=0.0, floor_db=(-20.0, -20.0))
    base.update(kw)
    return ScannerAugmentParams(**base)  # type: ignore[arg-type]


def _db(grey: float, dr: float = 60.0) -> float:
    return grey / 255.0 * dr


def test_clutter_floor_lifts_the_lumen_to_its_level_under_liver() -> None:
    rng = np.random.default_rng(0)
    img, lumen = twin_like_frame(rng)
    assert np.median(img[lumen]) == 0
    for floor in (-8.0, -14.0, -20.0):
        out, mask = scanner_augment(img, lumen, np.random.default_rng(1), fixed(floor_db=(floor, floor)))
        liver = ~lumen
        gap_db = _db(float(np.median(out[liver]))) - _db(float(np.median(out[lumen])))
        assert abs(gap_db - (-floor)) < 4.0, (floor, gap_db)
        assert np.array_equal(mask, lumen)


def test_gain_and_dynamic_range_move_liver_grey_as_a_scanner_does() -> None:
    img, lumen = twin_like_frame(np.random.default_rng(2))
    med = {}
    for g in (-10.0, 0.0, 10.0):
        out, _ = scanner_augment(img, lumen, np.random.default_rng(3), fixed(gain_db=(g, g)))
        med[g] = float(np.median(out[~lumen]))
    assert abs((med[10.0] - med[-10.0]) / 255 * 60 - 20.0) < 2.0  # 20 dB of gain over a 60 dB window
    assert abs(med[0.0] - LIVER0 * 255) < 8  # liver stays where the twin puts it at zero gain
    narrow, _ = scanner_augment(img, lumen, np.random.default_rng(3), fixed(dynamic_range_db=(40.0, 40.0)))
    wide, _ = scanner_augment(img, lumen, np.random.default_rng(3), fixed(dynamic_range_db=(70.0, 70.0)))
    assert np.median(narrow[lumen]) < np.median(wide[lumen])  # a narrow window crushes the floor to black


def test_fan_drops_labels_outside_and_training_draws_are_reproducible() -> None:
    img, lumen = twin_like_frame(np.random.default_rng(4))
    wide_mask = np.ones_like(lumen)
    out, mask = scanner_augment(img, wide_mask, np.random.default_rng(5), fixed(fan_p=1.0, fan_radius_px=(42.0, 42.0), fan_half_angle_deg=(30.0, 30.0), contact_edge_p=0.0))
    assert out[0, 0] == 0 and out[0, -1] == 0 and not mask[0, 0] and mask[-1, 32]
    assert out[:, 32].mean() > 20
    p = AugmentParams(scanner=ScannerAugmentParams())
    a = augment_sample(img, lumen, np.random.default_rng(9), p)
    b = augment_sample(img, lumen, np.random.default_rng(9), p)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert a[0].shape == img.shape and a[1].dtype == bool


def test_outside_the_probes_field_of_view_stays_black() -> None:
    """A convex profile's frame is black outside its fan: no clutter floor, gain or noise lands there."""
    from liverfsm.drivers.sim.collect import twin_fov_mask
    from liverfsm.vision.dataset import resize_mask

    img, lumen = twin_like_frame(np.random.default_rng(6))
    fov = resize_mask(twin_fov_mask("bench_cl", (300, 160), (0.5, 0.5)), 128, 64)
    assert 0.9 < fov.mean() < 0.99 and not fov[0, 0] and fov[-1, 32]  # the fan (the frame crops it to its middle: the top corners are outside)
    assert twin_fov_mask("bench_linear", (300, 160), (0.5, 0.5)).all()
    framed = np.where(fov, img, 0).astype(np.uint8)
    loud = fixed(gain_db=(10.0, 10.0), floor_db=(-8.0, -8.0), noise_grey=(6.0, 6.0))
    out, _ = scanner_augment(framed, lumen & fov, np.random.default_rng(7), loud, fov)
    assert out[~fov].max() == 0 and np.median(out[fov & ~lumen]) > 100
    leaky, _ = scanner_augment(framed, lumen & fov, np.random.default_rng(7), loud)
    assert np.median(leaky[~fov]) > 50  # without the field of view the floor fills the corners
