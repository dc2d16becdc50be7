"""Sweep matching: where along x a whole sweep of US masks best fits the CT, as one offset.

The paper scores each US frame against one CT reference slice and keeps the best frame.
A small reference (a few vessel pixels near the target) then matches almost anywhere. Here
the sweep is used as a whole: the robot knows the frames' relative positions exactly, so
frame i (at x_i) is compared with the CT plane at x_i + delta for every candidate offset
delta, and the offset whose planes agree best with all frames together is the local error
of the registration along x. One in-plane shift (the registration's small lateral and depth
error) is shared by the whole sweep and found by FFT cross-correlation of the summed
spectra, so the cost is a handful of FFTs per frame and offset, not a loop over shifts.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
from pydantic import BaseModel


class SweepMatch(BaseModel):
    """Scores per candidate offset (mm) and the best offset, refined to sub-step by a parabola."""

    offsets_mm: list[float]
    scores: list[float]
    best_offset_mm: float
    best_shift_px: tuple[int, int]


def sweep_offset(
    us_masks: np.ndarray,
    ct_planes: np.ndarray,
    step_mm: float,
    max_shift_px: tuple[int, int] = (8, 16),
    pool_px: int = 1,
    frame_stride: int = 1,
) -> SweepMatch:
    """Best x offset of a sweep against CT planes on a grid of ``step_mm``, extended either side.

    ``us_masks`` is (n, rows, cols): frame i at x_0 + i*s*step, s = ``frame_stride`` (a sweep
    shot every s planes: the offsets keep the planes' resolution with s times fewer waypoints).
    ``ct_planes`` is (s(n - 1) + 1 + 2K, rows, cols): plane j at x_0 + (j - K)*step, the HV
    label on the plane the probe would image there under the current registration. Offset
    k*step (k = -K..K) pairs frame i with plane s*i + K + k; its score is the best shared
    in-plane shift's overlap over sqrt(|US| |CT|) summed over the sweep (1 for a perfect
    match). ``max_shift_px`` bounds the shift (rows, cols).
    """
    us = np.asarray(us_masks) != 0
    ct = np.asarray(ct_planes) != 0
    n, rows, cols = us.shape
    m = ct.shape[0]
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    span = frame_stride * (n - 1) + 1
    if ct.shape[1:] != (rows, cols) or m < span or (m - span) % 2:
        raise ValueError(f"ct_planes must be ({frame_stride}(n - 1) + 1 + 2K, {rows}, {cols}) for n = {n}, got {ct.shape}")
    K = (m - span) // 2
    fft_shape = (scipy.fft.next_fast_len(2 * rows - 1, real=True), scipy.fft.next_fast_len(2 * cols - 1, real=True))
    us_spec = scipy.fft.rfft2(us[:, ::-1, ::-1].astype(np.float32), s=fft_shape, axes=(1, 2), workers=1)
    ct_spec = scipy.fft.rfft2(ct.astype(np.float32), s=fft_shape, axes=(1, 2), workers=1)
    n_us = us.reshape(n, -1).sum(axis=1).astype(float)
    n_ct = ct.reshape(m, -1).sum(axis=1).astype(float)
    sr, sc = (int(np.ceil(v / pool_px)) for v in max_shift_px)
    # zero shift sits at (rows - 1, cols - 1) of the full correlation
    r0, c0 = rows - 1, cols - 1
    window = (slice(max(0, r0 - sr), r0 + sr + 1), slice(max(0, c0 - sc), c0 + sc + 1))
    scores, shifts = [], []
    for k in range(2 * K + 1):
        paired = slice(k, k + span, frame_stride)
        total = (us_spec * ct_spec[paired]).sum(axis=0)
        corr = scipy.fft.irfft2(total, s=fft_shape, workers=1)[window]
        denom = np.sqrt(n_us.sum() * n_ct[paired].sum())
        if denom == 0:
            scores.append(0.0)
            shifts.append((0, 0))
            continue
        u, v = np.unravel_index(int(np.argmax(corr)), corr.shape)
        scores.append(float(corr[u, v] / denom))
        shifts.append((int(u + window[0].start - r0) * pool_px, int(v + window[1].start - c0) * pool_px))
    offsets = [(k - K) * step_mm for k in range(2 * K + 1)]
    best = int(np.argmax(scores))
    refined = offsets[best]
    if 0 < best < len(scores) - 1:
        a, b, c = scores[best - 1], scores[best], scores[best + 1]
        curvature = a - 2 * b + c
        if curvature < 0:
            refined += 0.5 * (a - c) / curvature * step_mm
    return SweepMatch(offsets_mm=offsets, scores=scores, best_offset_mm=float(refined), best_shift_px=shifts[best])


def _pool(masks: np.ndarray, k: int) -> np.ndarray:
    """Block max-pool of (n, rows, cols) boolean masks by k (edges padded with False)."""
    if k <= 1:
        return masks
    n, rows, cols = masks.shape
    R, C = -(-rows // k) * k, -(-cols // k) * k
    padded = np.zeros((n, R, C), dtype=bool)
    padded[:, :rows, :cols] = masks
    return np.asarray(padded.reshape(n, R // k, k, C // k, k).any(axis=(2, 4)))
