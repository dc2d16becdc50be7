"""OMIA against the paper's definition, computed by brute force on small masks."""

from __future__ import annotations

import numpy as np
import pytest

from liverfsm.vision.omia import OmiaMatcher, omia, omia_match, resample_mask


def brute_force_omia(us: np.ndarray, ct: np.ndarray) -> int:
    """The appendix literally: pad Y to Ỹ's size, try every integer translation, count."""
    H, W = ct.shape
    Y = np.zeros((H, W), dtype=bool)
    Y[: us.shape[0], : us.shape[1]] = us
    best = 0
    for dx in range(-(H - 1), H):
        for dy in range(-(W - 1), W):
            X = np.zeros_like(Y)
            i0, i1 = max(0, -dx), min(H, H - dx)
            j0, j1 = max(0, -dy), min(W, W - dy)
            X[i0:i1, j0:j1] = Y[i0 + dx : i1 + dx, j0 + dy : j1 + dy]
            best = max(best, int(np.logical_and(X, ct).sum()))
    return best


def brute_force_bounded(us: np.ndarray, ct: np.ndarray, m: int) -> tuple[int, set[tuple[int, int]]]:
    """Best overlap over centre-to-centre shifts |d| <= m, and every shift achieving it."""
    h, w = us.shape
    H, W = ct.shape
    off_r, off_c = (H - h) // 2, (W - w) // 2
    scores = {}
    for dr in range(-m, m + 1):
        for dc in range(-m, m + 1):
            total = 0
            for r, c in np.argwhere(us):
                rr, cc = r + off_r + dr, c + off_c + dc
                if 0 <= rr < H and 0 <= cc < W and ct[rr, cc]:
                    total += 1
            scores[(dr, dc)] = total
    best = max(scores.values())
    return best, {k for k, v in scores.items() if v == best}


@pytest.mark.parametrize("seed", range(6))
def test_omia_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ct = rng.random((9, 11)) < 0.35
    us = rng.random((5 + seed % 3, 7)) < 0.4
    assert omia(us, ct) == brute_force_omia(us, ct)
    same = rng.random((9, 11)) < 0.3
    assert omia(same, ct) == brute_force_omia(same, ct)


@pytest.mark.parametrize("seed", range(4))
def test_bounded_shift_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    ct = rng.random((12, 10)) < 0.3
    us = rng.random((8, 10)) < 0.3
    for m in (0, 2, 5):
        best, argmaxes = brute_force_bounded(us, ct, m)
        bounded = omia_match(us, ct, max_shift_px=m)  # circular FFT on the alias-free grid
        assert bounded.omia == best
        assert bounded.shift_px in argmaxes
        windowed = OmiaMatcher(ct, us.shape).match(us, max_shift_px=m)  # window of the full correlation
        assert windowed.omia == best
        assert windowed.shift_px in argmaxes
    # a US mask larger than the CT reference along one axis
    big = rng.random((15, 6)) < 0.3
    best, argmaxes = brute_force_bounded(big, ct, 3)
    assert omia_match(big, ct, max_shift_px=3).omia == best


def test_shift_is_recovered_and_normalised_score() -> None:
    ct = np.zeros((40, 50), dtype=bool)
    ct[10:16, 20:30] = True
    ct[25:28, 5:12] = True
    us = np.roll(np.roll(ct, 3, axis=0), -4, axis=1)
    result = omia_match(us, ct, normalised=True)
    assert result.omia == int(ct.sum())
    assert result.shift_px == (-3, 4)
    assert result.score == pytest.approx(1.0)
    assert omia(us, ct, max_shift_px=2) < ct.sum()  # the true shift lies outside +-2 px


def test_empty_masks_score_zero() -> None:
    ct = np.ones((5, 5), dtype=bool)
    assert omia(np.zeros((3, 3), dtype=bool), ct) == 0.0
    assert omia(np.ones((3, 3), dtype=bool), np.zeros((5, 5), dtype=bool), normalised=True) == 0.0


def test_matcher_rejects_other_shapes() -> None:
    matcher = OmiaMatcher(np.ones((6, 6), dtype=bool), (3, 3))
    with pytest.raises(ValueError):
        matcher.match(np.ones((4, 3), dtype=bool))
    with pytest.raises(ValueError):
        OmiaMatcher(np.ones((6, 6), dtype=bool), (3, 3), max_shift_px=1).correlation(np.ones((3, 3), dtype=bool))


def test_resample_mask_half_to_one_mm() -> None:
    mask = np.zeros((300, 160), dtype=bool)
    mask[100:140, 40:60] = True  # 20 x 10 mm at 0.5 mm/px
    out = resample_mask(mask, (0.5, 0.5), 1.0)
    assert out.shape == (150, 80)
    assert out.sum() == 20 * 10
    assert np.argwhere(out).min(axis=0).tolist() == [50, 20]
