"""CT day is not scan day: a smooth non-rigid deformation between the CT and the phantom on the table.

The CT was taken on another day, on another support (a CT couch is curved, the robot's table
flat), so the anatomy on the table is the CT's moved by a smooth field of a few millimetres
that is largest near the surface and decays with depth (issue #14 point 5). The skin and fat
stay where the body's surface is (the camera and the arm see the surface as it lies; only
the organs inside shift against it).

Model: ``d(p) = e(depth) * sum_m a_m sin(k_m . p + phi_m)`` in the phantom frame, with
``M`` random low-frequency modes (wavelengths ``wavelength_mm``), ``e = f + (1 - f)
exp(-depth / decay_mm)`` and the amplitudes scaled so the RMS displacement at the surface is
``surface_rms_mm``. A CT point ``c`` lies on the table at ``c + d(c)``. Magnitudes and their
sources: :class:`ScanDayParams` and docs/evaluation-notes.md.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.drivers.sim.vessels import Tube

_COARSE_MM = 4.0  # grid on which the inverse field is solved, then interpolated


class ScanDayParams(BaseModel):
    """The CT-day -> table deformation; ``surface_rms_mm = 0`` switches it off."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    surface_rms_mm: float = Field(
        0.0, ge=0, le=10, description="RMS displacement at the skin (liver CT-US rigid residuals: 3-4 mm in vivo, "
        "e.g. 3.3 mm at vessel bifurcations after affine registration, CMMM 2013:902470; a phantom, without "
        "breathing or organ shift, keeps the lower end)",
    )
    decay_mm: float = Field(50.0, gt=0, description="e-folding depth of the displacement below the skin")
    deep_fraction: float = Field(0.3, ge=0, le=1, description="share of the surface displacement that remains deep")
    wavelength_mm: tuple[float, float] = Field((120.0, 240.0), description="range of the modes' wavelengths (smooth: whole-organ scale)")
    modes: int = Field(6, ge=1, le=32)

    @property
    def enabled(self) -> bool:
        return self.surface_rms_mm > 0


@dataclasses.dataclass(frozen=True)
class ScanDayField:
    """The seeded displacement field d(p) (phantom frame, mm) and its two directions."""

    params: ScanDayParams
    k: np.ndarray  # (M, 3) wave vectors (rad/mm)
    phase: np.ndarray  # (M,)
    amp: np.ndarray  # (M, 3) mm
    surface_z: Callable[[np.ndarray, np.ndarray], Any]  # (x, y) -> skin height (phantom frame), the depth reference

    @classmethod
    def draw(cls, params: ScanDayParams, seed: int, surface_z: Callable[[np.ndarray, np.ndarray], Any]) -> ScanDayField:
        rng = np.random.default_rng([int(seed), 0x5CA7])
        m = params.modes
        direction = rng.standard_normal((m, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        lam = rng.uniform(*params.wavelength_mm, size=m)
        k = direction * (2 * np.pi / lam)[:, None]
        phase = rng.uniform(0, 2 * np.pi, size=m)
        amp = rng.standard_normal((m, 3))
        # RMS of |sum_m a_m sin(.)| over random positions: sqrt(sum |a_m|^2 / 2)
        amp *= params.surface_rms_mm / np.sqrt(0.5 * (amp**2).sum())
        return cls(params, k, phase, amp, surface_z)

    def envelope(self, points_mm: np.ndarray) -> np.ndarray:
        """e(depth) at points (..., 3): 1 at the skin, ``deep_fraction`` far below it."""
        p = np.asarray(points_mm, dtype=float)
        top = np.asarray(self.surface_z(p[..., 0], p[..., 1]), dtype=float)
        depth = np.clip(np.nan_to_num(top - p[..., 2], nan=0.0), 0.0, None)
        f = self.params.deep_fraction
        return f + (1.0 - f) * np.exp(-depth / self.params.decay_mm)

    def displacement_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """d(p) (..., 3) at phantom-frame points (..., 3)."""
        p = np.asarray(points_mm, dtype=float)
        s = np.sin(p @ self.k.T + self.phase)  # (..., M)
        return (s @ self.amp) * self.envelope(p)[..., None]

    def table_from_ct(self, points_mm: np.ndarray) -> np.ndarray:
        """Where anatomy at CT-geometry points (phantom frame) lies on the table: c + d(c)."""
        p = np.asarray(points_mm, dtype=float)
        return p + self.displacement_mm(p)

    def ct_from_table(self, points_mm: np.ndarray, iterations: int = 4) -> np.ndarray:
        """The inverse: solves c + d(c) = p by fixed point (|grad d| << 1: a few iterations are exact)."""
        q = np.asarray(points_mm, dtype=float)
        c = q.copy()
        for _ in range(iterations):
            c = q - self.displacement_mm(c)
        return c


def _lerp_axis(a: np.ndarray, axis: int, n_fine: int, step: int) -> np.ndarray:
    """Linear interpolation along ``axis`` from nodes every ``step`` fine samples to ``n_fine`` samples."""
    f = np.arange(n_fine) / step
    i0 = np.clip(np.floor(f).astype(np.intp), 0, a.shape[axis] - 2)
    w = (f - i0).astype(a.dtype)
    shape = [1] * a.ndim
    shape[axis] = n_fine
    w = w.reshape(shape)
    return np.take(a, i0, axis=axis) * (1 - w) + np.take(a, i0 + 1, axis=axis) * w


def warp_labels(labels: np.ndarray, origin_mm: np.ndarray, spacing_mm: float, fld: ScanDayField, keep: tuple[int, ...]) -> np.ndarray:
    """The label volume (x, y, z) on the table: each voxel takes the CT label at ``ct_from_table``.

    The inverse displacement is solved exactly on a coarse grid (every ``_COARSE_MM``) and
    interpolated trilinearly (separably, axis by axis); the field's
    wavelengths are above 100 mm, so the interpolation error is a few micrometres. Codes in
    ``keep`` (air, fat: the layers defined by the skin) stay where they are, and an inner
    voxel whose source lies in one of them keeps its own CT label.
    """
    nx, ny, nz = labels.shape
    step = max(1, int(round(_COARSE_MM / spacing_mm)))
    nc = [n // step + 2 for n in (nx, ny, nz)]
    axes = [origin_mm[a] + spacing_mm * step * np.arange(nc[a]) for a in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    nodes = np.stack([X, Y, Z], axis=-1)
    back = ((fld.ct_from_table(nodes) - nodes) / spacing_mm).astype(np.float32)  # (cx, cy, cz, 3) voxels
    # interpolate along y once per coarse x-slice (elementwise: no BLAS threads to fight over)
    back_y = np.ascontiguousarray(_lerp_axis(back, 1, ny, step).transpose(3, 0, 1, 2))  # (3, cx, ny, cz)
    keep_lut = np.zeros(256, bool)
    keep_lut[list(keep)] = True
    out = labels.copy()
    jj, kk = np.meshgrid(np.arange(ny), np.arange(nz), indexing="ij")
    for i in range(nx):
        c = i / step
        i0 = min(int(c), nc[0] - 2)
        w = np.float32(c - i0)
        slab = back_y[:, i0] * (1 - w) + back_y[:, i0 + 1] * w  # (3, ny, cz)
        here = labels[i]
        off = _lerp_axis(slab, 2, nz, step)  # (3, ny, nz)
        si = np.clip(np.rint(i + off[0]).astype(np.intp), 0, nx - 1)
        sj = np.clip(np.rint(jj + off[1]).astype(np.intp), 0, ny - 1)
        sk = np.clip(np.rint(kk + off[2]).astype(np.intp), 0, nz - 1)
        warped = labels[si, sj, sk]
        fixed = keep_lut[here]
        warped = np.where(keep_lut[warped] & ~fixed, here, warped)
        out[i] = np.where(fixed, here, warped)
    return out


def warp_tubes(tubes: list[Tube], fld: ScanDayField) -> list[Tube]:
    """Vessel centre lines moved onto the table (radii unchanged)."""
    return [Tube(points=fld.table_from_ct(t.points), radii=t.radii.copy(), generation=t.generation) for t in tubes]


@functools.lru_cache(maxsize=2)
def scan_day_phantom(seed: int, spec_json: str, params: ScanDayParams):  # noqa: ANN201 - (Phantom, ScanDayField)
    """The phantom as it lies on the table (its tissue and vessels deformed) and the field; cached.

    The returned phantom's CT images, annotation and targets are the CT-day phantom's
    (``Phantom.ct_source``): the CT shows the anatomy as it was.
    """
    from liverfsm.drivers.sim.phantom import PhantomSpec, Tissue, TissueVolume, make_phantom

    spec = PhantomSpec.model_validate_json(spec_json)
    ct = make_phantom(seed, spec)
    fld = ScanDayField.draw(params, seed, ct.surface_z_mm)
    tv = ct.tissue
    labels = warp_labels(tv.labels, tv.origin_mm, tv.spacing_mm, fld, keep=(int(Tissue.AIR), int(Tissue.FAT)))
    table = dataclasses.replace(
        ct,
        tissue=TissueVolume(labels=labels, origin_mm=tv.origin_mm, spacing_mm=tv.spacing_mm),
        vessels={label: warp_tubes(tubes, fld) for label, tubes in ct.vessels.items()},
        confluence_mm=fld.table_from_ct(ct.confluence_mm),
        ct_source=ct,
        _ct=None,
        _hv=None,
        _annotation=None,
    )
    return table, fld
