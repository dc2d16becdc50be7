"""Segmenters: largest component, the classical baseline on a synthetic dark disc, the
Segmenter interface's shapes, the fallback, and the shipped weights' quality on the twin."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from liverfsm.vision.metrics import dice, overlap_metrics
from liverfsm.vision.segment import (
    ClassicalSegmenter,
    Segmenter,
    UNetSegmenter,
    largest_component,
    make_segmenter,
    package_weights_exist,
)

# Floors for the shipped weights on a fresh phantom (seed 321, bench, an Acquire-like sweep).
# Measured with the weights of 2026-12-12 03:45: full Dice 0.883, branch Dice 0.914 (classical full 0.15).
FULL_DICE_FLOOR = 0.85
BRANCH_DICE_FLOOR = 0.85


def speckle_frame(rng: np.random.Generator, discs: list[tuple[int, int, int]], rows: int = 300, cols: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """Rayleigh speckle with depth attenuation and anechoic discs (row, col, radius px)."""
    speck = cv2.GaussianBlur(rng.rayleigh(1.0, (rows, cols)).astype(np.float32), (0, 0), 1.0)
    amp = np.exp(-np.linspace(0.0, 1.0, rows, dtype=np.float32))[:, None] * np.ones((1, cols), np.float32)
    yy, xx = np.mgrid[:rows, :cols]
    truth = np.zeros((rows, cols), bool)
    for r, c, rad in discs:
        truth |= (yy - r) ** 2 + (xx - c) ** 2 <= rad**2
    amp[truth] = 0.04
    img = np.clip(amp * speck * 100.0 + rng.normal(0.0, 3.0, (rows, cols)), 0, 255).astype(np.uint8)
    return img, truth


def test_largest_component_keeps_biggest() -> None:
    m = np.zeros((20, 20), bool)
    m[1:4, 1:4] = True  # 9 px
    m[10:16, 10:15] = True  # 30 px
    m[0, 19] = True
    out = largest_component(m)
    assert out.sum() == 30 and out[12, 12] and not out[2, 2]
    assert largest_component(np.zeros((5, 5), bool)).sum() == 0
    batch = np.stack([m, np.zeros_like(m)])
    assert largest_component(batch).sum(axis=(1, 2)).tolist() == [30, 0]


def test_largest_component_uses_8_connectivity() -> None:
    m = np.zeros((6, 6), bool)
    m[1, 1] = m[2, 2] = m[3, 3] = True  # diagonal chain: one 8-connected component
    m[5, 0] = True
    assert largest_component(m).sum() == 3


def test_classical_finds_dark_disc() -> None:
    rng = np.random.default_rng(3)
    img, truth = speckle_frame(rng, [(120, 80, 16)])
    seg = ClassicalSegmenter()
    pred = seg.segment(img)
    assert pred.shape == img.shape and pred.dtype == bool
    assert dice(pred, truth) > 0.8
    # nothing in homogeneous speckle
    empty, _ = speckle_frame(rng, [])
    assert seg.segment(empty).sum() < 0.002 * empty.size


def test_classical_batch_and_largest_only() -> None:
    rng = np.random.default_rng(4)
    img, truth = speckle_frame(rng, [(100, 50, 18), (200, 110, 9)])
    batch = np.stack([img, img])
    both = ClassicalSegmenter().segment(batch)
    assert both.shape == batch.shape
    big = ClassicalSegmenter(largest_only=True).segment(img)
    yy, xx = np.mgrid[:300, :160]
    big_disc = (yy - 100) ** 2 + (xx - 50) ** 2 <= 18**2
    assert dice(big, big_disc) > 0.8
    assert big[200, 110] == False  # noqa: E712 - the small disc is gone


def test_classical_blank_frame_gives_empty_mask() -> None:
    assert ClassicalSegmenter().segment(np.zeros((300, 160), np.uint8)).sum() == 0


def test_make_segmenter_classical_is_a_segmenter() -> None:
    seg = make_segmenter("classical", "full")
    assert isinstance(seg, Segmenter) and isinstance(seg, ClassicalSegmenter)


def test_make_segmenter_falls_back_with_a_warning(tmp_path) -> None:  # noqa: ANN001
    with pytest.warns(RuntimeWarning, match="classical"):
        seg = make_segmenter("unet", "branch", weights_dir=tmp_path)
    assert isinstance(seg, ClassicalSegmenter) and seg.largest_only


@pytest.mark.skipif(not package_weights_exist("full"), reason="no shipped weights")
def test_unet_from_package_shapes_and_speed_budget_input() -> None:
    seg = UNetSegmenter.from_package("full")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 300, 160), dtype=np.uint8)
    out = seg.segment(frames)
    assert out.shape == (3, 300, 160) and out.dtype == bool
    assert seg.segment(frames[0]).shape == (300, 160)
    # other frame sizes are resampled to the network input and back
    assert seg.segment(frames[:, :200, :100]).shape == (3, 200, 100)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert isinstance(make_segmenter("unet", "full"), UNetSegmenter)


def _fresh_twin_frames(seed: int, n: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An Acquire-like sweep (1.5 mm steps along x over the confluence) on a phantom no model saw."""
    from liverfsm.drivers.sim.phantom import make_phantom
    from liverfsm.drivers.sim.ultrasound import UltrasoundSim, visible_labels
    from liverfsm.drivers.sim.profiles import ultrasound_params_for
    from liverfsm.drivers.sim.collect import pressed_probe_pose
    from liverfsm.vision.dataset import BRANCH_LABELS, HV_LABELS, branch_mask

    phantom = make_phantom(seed)
    sim = UltrasoundSim(phantom, ultrasound_params_for("bench"), seed=seed)
    c = np.asarray(phantom.confluence_mm)
    rng = np.random.default_rng(seed)
    images, full, branch, portal = [], [], [], []
    for dx in (np.arange(n) - n / 2) * 1.5:
        force = float(rng.uniform(12.0, 28.0))
        T = pressed_probe_pose(phantom, c[0] + dx, c[1] + 4.0, 0.03, force, sim.params.deformation)
        img, lab = sim.render(T, force, with_labels=True)
        lab = visible_labels(lab, sim.fan, sim.spacing_mm)
        images.append(img)
        full.append(np.isin(lab, HV_LABELS))
        branch.append(branch_mask(lab, sim.pixel_points_phantom_mm(T, force), c, BRANCH_LABELS, 25.0))
        portal.append(lab == 5)
    return np.stack(images), np.stack(full), np.stack(branch), np.stack(portal)


@pytest.mark.skipif(not (package_weights_exist("full") and package_weights_exist("branch")), reason="no shipped weights")
def test_shipped_weights_quality_on_unseen_phantom() -> None:
    images, full, branch, portal = _fresh_twin_frames(seed=321)
    m_full = overlap_metrics(UNetSegmenter.from_package("full").segment(images), full)
    m_branch = overlap_metrics(UNetSegmenter.from_package("branch").segment(images), branch)
    m_classical = overlap_metrics(ClassicalSegmenter().segment(images), full)
    # floors a little under the held-out figures reported in the weights' README section
    assert m_full.dice > FULL_DICE_FLOOR, m_full
    assert m_branch.dice > BRANCH_DICE_FLOOR, m_branch
    # the network beats the threshold-and-morphology baseline it replaces
    assert m_full.dice > m_classical.dice
