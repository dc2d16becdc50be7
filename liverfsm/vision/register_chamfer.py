"""The project's registration (``best``): a global FFT search over translation at each yaw start,
then a robust symmetric chamfer refinement on distance maps (paper Algorithm 4 line 9, replaced).

The FFT search scores every translation by the Dice of the US vessels against the CT vessels
inside the US field of view; the refinement minimises capped squared distances, US vessel to
CT vessel and CT vessel (inside the field of view) to US vessel, by Gauss-Newton (the
distances' gradients are the distance maps' own) or, as before, Powell's derivative-free search.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.fft
import scipy.ndimage as ndi
import scipy.optimize
import SimpleITK as sitk

from liverfsm.geometry import apply, image_T_physical_from_index, invert, make_T, matrix_from_rotvec, rot_z
from liverfsm.vision.register_settings import RegistrationSettings
from liverfsm.vision.volume import fan_of, fov_mask_ji



def _trilinear(vol: np.ndarray, idx_kji: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values and (k, j, i) index gradients of ``vol`` at continuous indices, linear between voxels.

    The value is ``map_coordinates(order=1, mode="nearest")``'s: indices are clamped to the
    volume, and the gradient is zero along an axis where an index was clamped.
    """
    hi = np.asarray(vol.shape, dtype=float) - 1.0
    q = np.clip(idx_kji, 0.0, hi)
    base = np.minimum(np.floor(q), np.maximum(hi - 1.0, 0.0)).astype(np.intp)
    f = q - base
    inside = (idx_kji > 0.0) & (idx_kji < hi)
    k0, j0, i0 = base.T
    k1, j1, i1 = (np.minimum(base + 1, np.asarray(vol.shape) - 1)).T
    c000, c001, c010, c011 = vol[k0, j0, i0], vol[k0, j0, i1], vol[k0, j1, i0], vol[k0, j1, i1]
    c100, c101, c110, c111 = vol[k1, j0, i0], vol[k1, j0, i1], vol[k1, j1, i0], vol[k1, j1, i1]
    fk, fj, fi = f.T
    c00 = c000 + (c001 - c000) * fi
    c01 = c010 + (c011 - c010) * fi
    c10 = c100 + (c101 - c100) * fi
    c11 = c110 + (c111 - c110) * fi
    c0 = c00 + (c01 - c00) * fj
    c1 = c10 + (c11 - c10) * fj
    val = c0 + (c1 - c0) * fk
    d_k = c1 - c0
    d_j = (c01 - c00) * (1 - fk) + (c11 - c10) * fk
    d_i = ((c001 - c000) * (1 - fj) + (c011 - c010) * fj) * (1 - fk) + ((c101 - c100) * (1 - fj) + (c111 - c110) * fj) * fk
    grad = np.stack([d_k, d_j, d_i], axis=1) * inside
    return val, grad


@dataclass(frozen=True)
class _Grid:
    """An axis-aligned 3D grid: index (k, j, i) array order, origin at voxel (0, 0, 0)."""

    origin: np.ndarray
    spacing: float
    shape: tuple[int, int, int]  # (nk, nj, ni)

    def index_of(self, pts: np.ndarray) -> np.ndarray:
        """(n, 3) physical -> (n, 3) continuous (k, j, i) indices."""
        return ((pts - self.origin) / self.spacing)[:, ::-1]


def _grid_from_points(pts: np.ndarray, spacing: float, margin: float) -> _Grid:
    lo = pts.min(axis=0) - margin
    hi = pts.max(axis=0) + margin
    n = np.ceil((hi - lo) / spacing).astype(int) + 1
    return _Grid(origin=lo, spacing=spacing, shape=(int(n[2]), int(n[1]), int(n[0])))


def _rasterise(grid: _Grid, pts: np.ndarray) -> np.ndarray:
    vol = np.zeros(grid.shape, dtype=bool)
    idx = np.rint(grid.index_of(pts)).astype(int)
    ok = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=1)
    idx = idx[ok]
    vol[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return vol


def _voxel_points(image: sitk.Image) -> np.ndarray:
    idx = np.argwhere(sitk.GetArrayViewFromImage(image) > 0)[:, ::-1].astype(float)
    return apply(image_T_physical_from_index(image), idx)


def _fov_points(image: sitk.Image, step_mm: float, fov_ji: np.ndarray | None = None) -> np.ndarray:
    """Points filling the image's field of view every ~step_mm, in physical mm.

    The field of view is the image's extent, or within it the (j, i) plane mask ``fov_ji``
    that every slice shares (a convex probe's fan swept along the sweep).
    """
    size = np.asarray(image.GetSize(), dtype=float)
    axes = [np.arange(0.0, n - 0.5, max(step_mm / sp, 1.0)) for n, sp in zip(size, image.GetSpacing())]
    ii, jj, kk = np.meshgrid(*axes, indexing="ij")
    idx = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], axis=1)
    if fov_ji is not None:
        idx = idx[fov_ji[np.rint(idx[:, 1]).astype(int), np.rint(idx[:, 0]).astype(int)]]
    return apply(image_T_physical_from_index(image), idx)


def _shrunk_fov_ji(h_us: sitk.Image, small: sitk.Image) -> np.ndarray | None:
    """H_US's fan mask on the (j, i) plane of its downsampled copy (a small pixel counts if wholly inside)."""
    if fan_of(h_us) is None:
        return None
    full = fov_mask_ji(h_us)
    cols, rows = small.GetSize()[:2]
    fi, fj = full.shape[1] // cols, full.shape[0] // rows
    return full[: rows * fj, : cols * fi].reshape(rows, fj, cols, fi).all(axis=(1, 3))


def _distance_map(mask: np.ndarray, spacing_kji: tuple[float, float, float]) -> np.ndarray:
    """Unsigned distance (mm) to the nearest True voxel; SimpleITK's Maurer map is linear-time and threaded."""
    img = sitk.GetImageFromArray(mask.astype(np.uint8))
    img.SetSpacing(tuple(float(v) for v in spacing_kji[::-1]))
    d = sitk.SignedMaurerDistanceMap(img, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    return np.maximum(sitk.GetArrayFromImage(d), 0.0).astype(np.float32)


def _downsampled_mask(image: sitk.Image, target_mm: float) -> sitk.Image:
    """H_US at about ``target_mm`` in-plane (max-pooled, so thin vessels survive)."""
    sp = np.asarray(image.GetSpacing())
    f = [max(1, int(round(target_mm / v))) for v in sp]
    if all(v == 1 for v in f):
        return image
    return sitk.BinShrink(sitk.Cast(image > 0, sitk.sitkFloat32), f) > 0


class _Chamfer:
    """Robust symmetric chamfer cost between US vessel points and the CT vessels in the FOV.

    Forward: US vessel points should lie on CT vessel (distance map of H_CT). Reverse: the
    CT vessel points that fall inside the US field of view should lie on US vessel
    (distance map of H_US); without it, a partial view slides into the thick IVC.
    """

    def __init__(self, h_us: sitk.Image, h_ct: sitk.Image, s: RegistrationSettings, rng: np.random.Generator) -> None:
        self.cap = s.robust_mm
        self.symmetric = s.symmetric
        us_small = _downsampled_mask(h_us, s.spacing_mm)
        us_pts = _voxel_points(us_small)
        ct_pts = _voxel_points(h_ct)
        if len(us_pts) == 0 or len(ct_pts) == 0:
            raise ValueError("H_US and H_CT need vessel voxels to register")
        self.us_pts_all = us_pts
        self.us_pts = us_pts[rng.choice(len(us_pts), min(s.max_points, len(us_pts)), replace=False)]
        self.ct_pts_all = ct_pts
        self.ct_pts = ct_pts[rng.choice(len(ct_pts), min(2 * s.max_points, len(ct_pts)), replace=False)]
        self.spacing_mm = s.spacing_mm
        self.ct_box = _grid_from_points(ct_pts, s.spacing_mm, 6 * s.robust_mm)  # where CT distances under 2 caps live
        self.ct_grid = self.ct_box
        self.ct_dist = np.zeros((1, 1, 1), dtype=np.float32)  # built by focus()
        # US distance map on H_US's own (downsampled) grid, so the FOV test is a box test
        us_arr = sitk.GetArrayViewFromImage(us_small) > 0
        self.us_dist = _distance_map(us_arr, tuple(np.asarray(us_small.GetSpacing())[::-1]))
        self.us_index_from_phys = np.linalg.inv(image_T_physical_from_index(us_small))
        self.us_shape = np.asarray(us_arr.shape)
        self.fov_image = us_small
        self.fov_ji = _shrunk_fov_ji(h_us, us_small)  # None: the whole box is field of view

    def focus(self, starts_T_ct_from_base: list[np.ndarray], margin_mm: float | None) -> None:
        """Build the CT distance map only where the US vessels land from these starts, plus a margin.

        The refinement moves the vessels a few millimetres from its start, so the map over the
        whole CT (tens of millions of voxels at 1 mm) is mostly never read; a point that leaves
        the focused box counts as capped. ``margin_mm`` None: the map over the whole CT.
        """
        box = self.ct_box
        sp = self.spacing_mm
        if margin_mm is None:
            self.ct_grid = box
            self.ct_dist = _distance_map(_rasterise(box, self.ct_pts_all), (sp, sp, sp))
            return
        box_hi = box.origin + (np.asarray(box.shape[::-1]) - 1) * box.spacing
        landed = np.vstack([apply(T, self.us_pts_all) for T in starts_T_ct_from_base])
        lo = np.maximum(landed.min(axis=0) - margin_mm, box.origin)
        hi = np.minimum(landed.max(axis=0) + margin_mm, box_hi)
        hi = np.maximum(hi, lo + 2 * box.spacing)
        lo = box.origin + np.floor((lo - box.origin) / box.spacing) * box.spacing  # on the whole box's lattice
        n = np.ceil((hi - lo) / box.spacing).astype(int) + 1
        self.ct_grid = _Grid(origin=lo, spacing=box.spacing, shape=(int(n[2]), int(n[1]), int(n[0])))
        self.ct_dist = _distance_map(_rasterise(self.ct_grid, self.ct_pts_all), (sp, sp, sp))

    def _sample(self, vol: np.ndarray, idx_kji: np.ndarray) -> np.ndarray:
        return ndi.map_coordinates(vol, idx_kji.T, order=1, mode="nearest", prefilter=False)

    def _outside_ct_grid(self, idx_kji: np.ndarray) -> np.ndarray:
        return np.any((idx_kji < 0) | (idx_kji > np.asarray(self.ct_dist.shape) - 1), axis=1)

    def forward(self, T_ct_from_base: np.ndarray) -> np.ndarray:
        idx = self.ct_grid.index_of(apply(T_ct_from_base, self.us_pts))
        d = np.minimum(self._sample(self.ct_dist, idx), self.cap)
        d[self._outside_ct_grid(idx)] = self.cap
        return d

    def _reverse_points(self, T_ct_from_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside mask over ct_pts, their continuous (k, j, i) indices in H_US's grid)."""
        q = apply(self.us_index_from_phys @ invert(T_ct_from_base), self.ct_pts)[:, ::-1]
        inside = np.all((q >= -0.5) & (q <= self.us_shape - 0.5), axis=1)
        if self.fov_ji is not None and np.any(inside):
            j, i = np.rint(q[inside, 1]).astype(int), np.rint(q[inside, 2]).astype(int)
            inside[inside] = self.fov_ji[np.clip(j, 0, self.fov_ji.shape[0] - 1), np.clip(i, 0, self.fov_ji.shape[1] - 1)]
        return inside, q[inside]

    def reverse(self, T_ct_from_base: np.ndarray) -> np.ndarray:
        _, q = self._reverse_points(T_ct_from_base)
        if len(q) == 0:
            return np.zeros(0)
        return np.minimum(self._sample(self.us_dist, q), self.cap)

    def cost(self, T_ct_from_base: np.ndarray) -> float:
        f = self.forward(T_ct_from_base)
        if not self.symmetric:
            return float(np.mean(f**2))
        r = self.reverse(T_ct_from_base)
        # an empty FOV must not look perfect: count missing reverse points as capped
        r_mean = float(np.mean(r**2)) if r.size else self.cap**2
        return float(np.mean(f**2)) + r_mean

    def normal_equations(self, T_ct_from_base: np.ndarray, centre: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(cost, J^T J, J^T r) of :meth:`cost` for the update ``_params_to_T(x, centre, T)`` at x = 0.

        Forward residual d_CT(y), y = T p: dy = w x (y - c) + t, so its row is
        [(y - c) x g, g] with g the CT distance map's gradient. Reverse residual d_US(z),
        z = T^-1 q: dz = R^T ((q - c) x w - t), so with h = R grad_z d_US its row is
        [h x (q - c), -h]. A capped residual has no gradient. Rows are weighted as the
        cost's two means.
        """
        y = apply(T_ct_from_base, self.us_pts)
        idx = self.ct_grid.index_of(y)
        d, g_kji = _trilinear(self.ct_dist, idx)
        g = g_kji[:, ::-1] / self.ct_grid.spacing
        free = (d < self.cap) & ~self._outside_ct_grid(idx)
        r_f = np.where(free, d, self.cap)
        J_f = np.hstack([np.cross(y - centre, g), g]) * free[:, None]
        cost = float(np.mean(r_f**2))
        H = J_f.T @ J_f / len(r_f)
        b = J_f.T @ r_f / len(r_f)
        if not self.symmetric:
            return cost, H, b
        inside, q_idx = self._reverse_points(T_ct_from_base)
        if len(q_idx) == 0:
            return cost + self.cap**2, H, b
        d, g_kji = _trilinear(self.us_dist, q_idx)
        # index gradient (k, j, i) -> physical base-frame gradient -> CT frame
        g_base = g_kji[:, ::-1] @ self.us_index_from_phys[:3, :3]
        h = g_base @ T_ct_from_base[:3, :3].T
        free = d < self.cap
        r_r = np.where(free, d, self.cap)
        J_r = np.hstack([np.cross(h, self.ct_pts[inside] - centre), -h]) * free[:, None]
        return cost + float(np.mean(r_r**2)), H + J_r.T @ J_r / len(r_r), b + J_r.T @ r_r / len(r_r)

    def near_fraction(self, T_ct_from_base: np.ndarray, tolerance_mm: float) -> float:
        """Fraction of (all) US vessel voxels within ``tolerance_mm`` of CT vessel."""
        p = apply(T_ct_from_base, self.us_pts_all)
        d = ndi.map_coordinates(self.ct_dist, self.ct_grid.index_of(p).T, order=1, mode="constant", cval=1e9, prefilter=False)
        return float(np.mean(d <= tolerance_mm))


def _params_to_T(x: np.ndarray, centre: np.ndarray, T0: np.ndarray) -> np.ndarray:
    """Small rigid update (rotvec rad, translation mm) about ``centre`` applied after T0."""
    R = matrix_from_rotvec(x[:3])
    dT = make_T(R, centre - R @ centre + x[3:])
    return dT @ T0


class _CtRaster:
    """H_CT rasterised once at the coarse spacing, with its spectrum cache per FFT shape."""

    def __init__(self, ct_pts: np.ndarray, spacing: float) -> None:
        self.grid = _grid_from_points(ct_pts, spacing, spacing)
        self.vol = _rasterise(self.grid, ct_pts).astype(np.float64)
        self._spectra: dict[tuple[int, ...], np.ndarray] = {}

    def spectrum(self, shape: tuple[int, ...]) -> np.ndarray:
        if shape not in self._spectra:
            self._spectra[shape] = scipy.fft.rfftn(self.vol, s=shape, workers=2)
        return self._spectra[shape]


def _global_translation(us_pts: np.ndarray, fov_pts: np.ndarray, ct: _CtRaster, R_ct_from_base: np.ndarray) -> tuple[np.ndarray, float]:
    """Translation t maximising the FOV Dice of R p + t (US) against CT, by FFT correlation.

    Dice(t) = 2 |U_t ∩ C| / (|U| + |FOV_t ∩ C|), with U the rotated US vessel points, FOV the
    rotated field of view and C the CT vessels, all rasterised at the coarse spacing.
    """
    spacing = ct.grid.spacing
    u = us_pts @ R_ct_from_base.T
    f = fov_pts @ R_ct_from_base.T
    g_u = _grid_from_points(f, spacing, spacing)
    U = _rasterise(g_u, u).astype(np.float64)
    F = _rasterise(g_u, f).astype(np.float64)
    C = ct.vol
    full = tuple(a + b - 1 for a, b in zip(C.shape, U.shape))
    shape = tuple(scipy.fft.next_fast_len(n, real=True) for n in full)
    Cs = ct.spectrum(shape)
    corr_u = scipy.fft.irfftn(Cs * scipy.fft.rfftn(U[::-1, ::-1, ::-1], s=shape, workers=2), s=shape, workers=2)
    corr_f = scipy.fft.irfftn(Cs * scipy.fft.rfftn(F[::-1, ::-1, ::-1], s=shape, workers=2), s=shape, workers=2)
    sl = tuple(slice(0, n) for n in full)
    corr_u, corr_f = np.rint(corr_u[sl]), np.rint(corr_f[sl])
    dice = 2.0 * corr_u / (U.sum() + np.maximum(corr_f, 0.0))
    k = np.unravel_index(int(np.argmax(dice)), dice.shape)
    # corr index k: U voxel v lands on C voxel v + k - (shape_U - 1)
    shift_vox = np.asarray(k) - (np.asarray(U.shape) - 1)
    t = ct.grid.origin + shift_vox[::-1] * spacing - g_u.origin
    return t, float(dice[k])


def _powell_refine(cham: _Chamfer, T: np.ndarray, centre: np.ndarray, s: RegistrationSettings, check: Callable[[], None]) -> tuple[np.ndarray, int]:
    """Powell's derivative-free search over the six update parameters; (T, cost evaluations)."""

    def cost(x: np.ndarray) -> float:
        check()  # a cancelled state stops within one cost evaluation
        return cham.cost(_params_to_T(x, centre, T))

    res = scipy.optimize.minimize(cost, np.zeros(6), method="Powell", options={"xtol": 1e-2, "ftol": 1e-5, "maxfev": s.max_evaluations})
    return _params_to_T(res.x, centre, T), int(res.nfev)


def _gauss_newton_refine(cham: _Chamfer, T: np.ndarray, centre: np.ndarray, s: RegistrationSettings, check: Callable[[], None]) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt on the capped residuals; (T, cost evaluations).

    A step is kept only when it lowers the true cost (the capped, piecewise-linear distance
    field is not a least-squares model everywhere); it stops when a step moves every point of
    the vessels by less than ~0.01 mm, or after ``max_evaluations``.
    """
    lam = 1e-3
    cost, H, b = cham.normal_equations(T, centre)
    n_eval = 1
    while n_eval < s.max_evaluations:
        check()  # a cancelled state stops within one cost evaluation
        A = H + lam * np.diag(np.diag(H)) + 1e-9 * np.eye(6)
        x = np.linalg.solve(A, -b)
        T_new = _params_to_T(x, centre, T)
        new_cost, H_new, b_new = cham.normal_equations(T_new, centre)
        n_eval += 1
        if new_cost < cost:
            T, cost, H, b = T_new, new_cost, H_new, b_new
            lam = max(lam / 3.0, 1e-7)
            if np.linalg.norm(x[:3]) * 50.0 + np.linalg.norm(x[3:]) < 1e-2:
                break
        else:
            lam *= 4.0
            if lam > 1e4:
                break
    return T, n_eval


def chamfer_register(
    h_us: sitk.Image,
    h_ct: sitk.Image,
    s: RegistrationSettings,
    R_prior: np.ndarray,
    g_us: np.ndarray,
    g_ct: np.ndarray,
    check: Callable[[], None] = lambda: None,
) -> tuple[np.ndarray, float, int, float, _Chamfer]:
    """Returns (T_ct_from_base, cost, evaluations, start yaw deg, the cost model)."""
    rng = np.random.default_rng(s.seed)
    cham = _Chamfer(h_us, h_ct, s, rng)
    starts: list[tuple[float, np.ndarray, float]] = []
    if s.global_search:
        fov = _fov_points(cham.fov_image, s.global_spacing_mm / 2.0, cham.fov_ji)
        ct_raster = _CtRaster(cham.ct_pts_all, s.global_spacing_mm)
    for yaw in s.yaw_starts_deg:
        check()
        R_ct_from_base = (rot_z(np.radians(yaw)) @ R_prior).T
        if s.global_search:
            t, dice = _global_translation(cham.us_pts_all, fov, ct_raster, R_ct_from_base)
            starts.append((-dice, make_T(R_ct_from_base, t), yaw))
        else:
            T0 = make_T(R_ct_from_base, g_ct - R_ct_from_base @ g_us)
            starts.append((0.0, T0, yaw))
    if not s.global_search:  # centroid starts: ranked by their chamfer cost
        cham.focus([T0 for _, T0, _ in starts], s.focus_margin_mm)
        starts = [(cham.cost(T0), T0, yaw) for _, T0, yaw in starts]
    starts = sorted(starts, key=lambda st: st[0])[: max(1, s.refine_starts)]
    if s.global_search:
        cham.focus([T0 for _, T0, _ in starts], s.focus_margin_mm)
    refine = _gauss_newton_refine if s.optimizer == "gauss_newton" else _powell_refine
    best: tuple[float, np.ndarray, int, float] | None = None
    n_eval = 0
    for _, T0, yaw in starts:
        T = T0
        for cap in (2.0 * s.robust_mm, s.robust_mm):
            cham.cap = cap
            T, n = refine(cham, T, apply(T, g_us), s, check)
            n_eval += n
        c = cham.cost(T)
        if best is None or c < best[0]:
            best = (c, T, n_eval, yaw)
    assert best is not None
    return best[1], best[0], best[2], best[3], cham
