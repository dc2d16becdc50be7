"""Optimal Moving Intersection Area (paper appendix): the slice-matching score.

OMIA(Y, Ỹ) = max over integer translations t of |Ỹ ∩ t(Y)|, with Y the US mask and Ỹ the
CT reference mask. The paper pads Y with zeros to Ỹ's size and "convolves": every shift
that leaves some overlap is then allowed, which is exactly the maximum of the full 2D
cross-correlation of the two masks. It is computed here with one FFT convolution (integer
counts are recovered exactly by rounding), never with Python loops over shifts.

Shifts are reported centre to centre: shift (0, 0) puts the centre of Y on the centre of Ỹ
(integer floor of the size difference / 2), so for two masks of the same shape (a US frame
and :func:`liverfsm.vision.slice.ct_plane_mask` on the same grid) zero shift is "the pose is
right", and ``max_shift_px`` bounds how far the vessels may slide sideways or in depth.
Both masks must have the same pixel spacing; :func:`resample_mask` gets them there.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
from pydantic import BaseModel, ConfigDict


class OmiaResult(BaseModel):
    """The best overlap, its shift (rows, cols; US relative to CT, centre to centre) and score."""

    model_config = ConfigDict(frozen=True)

    omia: int
    shift_px: tuple[int, int]
    score: float  # omia, or omia / sqrt(|Y| |Ỹ|) when normalised
    n_us: int
    n_ct: int


def resample_mask(
    mask: np.ndarray, spacing_mm: tuple[float, float], target_spacing_mm: float | tuple[float, float]
) -> np.ndarray:
    """Nearest-neighbour resampling of a (rows, cols) mask from ``spacing_mm`` to the target.

    Pixel centres map to pixel centres over the same physical extent, as SimpleITK would
    resample a 2D image with its origin at the first pixel's corner.
    """
    m = np.asarray(mask) != 0
    t = (float(target_spacing_mm), float(target_spacing_mm)) if np.isscalar(target_spacing_mm) else tuple(map(float, target_spacing_mm))  # type: ignore[arg-type]
    out_shape = [max(1, int(round(n * s / ts))) for n, s, ts in zip(m.shape, spacing_mm, t)]
    idx = []
    for n_out, n_in, s, ts in zip(out_shape, m.shape, spacing_mm, t):
        src = (np.arange(n_out) + 0.5) * ts / s - 0.5
        idx.append(np.clip(np.rint(src).astype(np.int64), 0, n_in - 1))
    return m[np.ix_(idx[0], idx[1])]


def _best(corr: np.ndarray, us_shape: tuple[int, int], ct_shape: tuple[int, int], max_shift_px: int | None) -> tuple[int, tuple[int, int]]:
    h, w = us_shape
    H, W = ct_shape
    # corr[u, v] = sum Y[r, c] * Ỹ[r + u - (h - 1), c + v - (w - 1)]: top-left offset u - (h - 1)
    off_r, off_c = (H - h) // 2, (W - w) // 2
    r0, c0 = h - 1 + off_r, w - 1 + off_c  # index of centre-to-centre zero shift
    if max_shift_px is not None:
        m = int(max_shift_px)
        lo_r, hi_r = max(0, r0 - m), min(corr.shape[0], r0 + m + 1)
        lo_c, hi_c = max(0, c0 - m), min(corr.shape[1], c0 + m + 1)
        if lo_r >= hi_r or lo_c >= hi_c:
            return 0, (0, 0)
        window = corr[lo_r:hi_r, lo_c:hi_c]
    else:
        lo_r, lo_c = 0, 0
        window = corr
    flat = int(np.argmax(window))
    u, v = np.unravel_index(flat, window.shape)
    return int(window[u, v]), (int(u + lo_r - r0), int(v + lo_c - c0))


class OmiaMatcher:
    """OMIA of many US masks against one CT reference, reusing the reference's spectrum.

    A slice-matching sweep scores n frames against the same CT mask; caching the CT FFT
    halves the work per frame. With ``max_shift_px`` given here, the correlation is circular
    on a grid just large enough that no shift within the bound aliases (about 3x fewer FFT
    points for same-size masks), and every match is bounded by it.
    """

    def __init__(self, ct_mask: np.ndarray, us_shape: tuple[int, int], max_shift_px: int | None = None) -> None:
        self.ct = np.asarray(ct_mask) != 0
        self.us_shape = (int(us_shape[0]), int(us_shape[1]))
        self.n_ct = int(self.ct.sum())
        self.max_shift_px = None if max_shift_px is None else int(max_shift_px)
        H, W = self.ct.shape
        h, w = self.us_shape
        self.offset = ((H - h) // 2, (W - w) // 2)
        if self.max_shift_px is None:
            self.full_shape = (H + h - 1, W + w - 1)
            self.fft_shape = tuple(scipy.fft.next_fast_len(n, real=True) for n in self.full_shape)
            self.ct_spectrum = scipy.fft.rfft2(self.ct.astype(np.float64), s=self.fft_shape, workers=1)
        else:
            m = self.max_shift_px
            need = [max(n_us + off + m, n_ct - off + m, n_ct, n_us) for n_us, n_ct, off in zip((h, w), (H, W), self.offset)]
            self.fft_shape = tuple(scipy.fft.next_fast_len(n, real=True) for n in need)
            self.ct_spectrum = scipy.fft.rfft2(self.ct.astype(np.float64), s=self.fft_shape, workers=1)

    def correlation(self, us_mask: np.ndarray) -> np.ndarray:
        """Full cross-correlation counts, shape (H + h - 1, W + w - 1), exact integers (unbounded matcher)."""
        if self.max_shift_px is not None:
            raise ValueError("a bounded matcher computes only the shifts within its bound")
        us = self._checked(us_mask)
        spec = scipy.fft.rfft2(us[::-1, ::-1].astype(np.float64), s=self.fft_shape, workers=1)
        full = scipy.fft.irfft2(self.ct_spectrum * spec, s=self.fft_shape, workers=1)
        return np.rint(full[: self.full_shape[0], : self.full_shape[1]]).astype(np.int64)

    def _checked(self, us_mask: np.ndarray) -> np.ndarray:
        us = np.asarray(us_mask) != 0
        if us.shape != self.us_shape:
            raise ValueError(f"US mask shape {us.shape} differs from the matcher's {self.us_shape}")
        return us

    def _bounded(self, us: np.ndarray, m: int) -> tuple[int, tuple[int, int]]:
        # circular correlation: c[s] = sum_r Y[r] * Ỹ[(r + s) mod N], alias-free for |d| <= bound
        spec = np.conj(scipy.fft.rfft2(us.astype(np.float64), s=self.fft_shape, workers=1))
        circ = scipy.fft.irfft2(self.ct_spectrum * spec, s=self.fft_shape, workers=1)
        d = np.arange(-m, m + 1)
        rows = (self.offset[0] + d) % self.fft_shape[0]
        cols = (self.offset[1] + d) % self.fft_shape[1]
        window = np.rint(circ[np.ix_(rows, cols)]).astype(np.int64)
        u, v = np.unravel_index(int(np.argmax(window)), window.shape)
        return int(window[u, v]), (int(d[u]), int(d[v]))

    def match(self, us_mask: np.ndarray, max_shift_px: int | None = None, normalised: bool = False) -> OmiaResult:
        us = self._checked(us_mask)
        n_us = int(us.sum())
        if n_us == 0 or self.n_ct == 0:
            return OmiaResult(omia=0, shift_px=(0, 0), score=0.0, n_us=n_us, n_ct=self.n_ct)
        if self.max_shift_px is not None:
            m = self.max_shift_px if max_shift_px is None else min(int(max_shift_px), self.max_shift_px)
            best, shift = self._bounded(us, m)
        else:
            best, shift = _best(self.correlation(us), self.us_shape, self.ct.shape, max_shift_px)
        score = best / np.sqrt(n_us * self.n_ct) if normalised else float(best)
        return OmiaResult(omia=best, shift_px=shift, score=float(score), n_us=n_us, n_ct=self.n_ct)


def omia_match(
    us_mask: np.ndarray, ct_mask: np.ndarray, max_shift_px: int | None = None, normalised: bool = False
) -> OmiaResult:
    """OMIA with the best shift and the (optionally normalised) score."""
    return OmiaMatcher(ct_mask, np.shape(us_mask), max_shift_px).match(us_mask, max_shift_px, normalised)


def omia(
    us_mask: np.ndarray, ct_mask: np.ndarray, max_shift_px: int | None = None, normalised: bool = False
) -> float:
    """The paper's OMIA(Y = us_mask, Ỹ = ct_mask), both at the same pixel spacing.

    ``max_shift_px`` limits |shift| per axis (centre to centre); ``normalised`` divides by
    sqrt(|Y| |Ỹ|) so frames with more (or noisier) vessel pixels do not win by size alone.
    """
    return omia_match(us_mask, ct_mask, max_shift_px, normalised).score
