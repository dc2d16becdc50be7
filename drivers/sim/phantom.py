"""A procedural abdominal phantom: the digital twin's anatomy, its CT and its HV annotation.

It stands in for the paper's CIRS 057A: an adult abdomen lying on the table with a liver,
the inferior vena cava along the body axis, right/middle/left hepatic veins that taper,
branch and join the IVC below the liver dome (the "bunny ear" confluence of axial views), a
portal-vein tree as a distractor, the aorta, ribs and spine. The seed draws the anatomy
within the spec's ranges, so each seed is a different patient of the same build.

Frames. Phantom frame (p): x toward the feet (inferior), y to the patient's left, z anterior
(up), origin on the table surface under the body's centre. The CT is LPS with identity
direction (i -> L, j -> P, k -> S); ``Phantom.T_phantom_from_ct`` maps CT mm to p.

One label volume (``Tissue`` codes, phantom-ordered axes x, y, z, on the CT grid) is the
single source of truth: the CT's HU, the HV label map and the ultrasound's acoustics all
come from it, so they cannot disagree.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.drivers.sim.vessels import Tube, TreeParams, grow_branch, grow_tree, paint_tubes, tube_distance_mm
from liverfsm.geometry import apply, invert, make_T

Range = tuple[float, float]


class HVLabel(IntEnum):
    """Values of the HV annotation (``hv_label.nii.gz``)."""

    NONE = 0
    IVC = 1
    RHV = 2
    MHV = 3
    LHV = 4
    PORTAL = 5


class Tissue(IntEnum):
    """Codes of the tissue volume and of the ultrasound's label frames.

    Lumen codes 1-5 equal :class:`HVLabel`, so ``label == HVLabel.MHV`` works on both.
    ``GEL`` only appears in ultrasound label frames: the coupling layer between the probe
    face and the skin.
    """

    AIR = 0
    IVC = 1
    RHV = 2
    MHV = 3
    LHV = 4
    PORTAL = 5
    LIVER = 6
    BODY = 7
    FAT = 8
    VESSEL_WALL = 9
    PORTAL_WALL = 10
    BONE = 11
    AORTA = 12
    GEL = 13


# CT numbers per tissue (contrast-enhanced, portal-venous phase: veins brighter than liver).
HU_BY_TISSUE: dict[Tissue, float] = {
    Tissue.AIR: -1000.0,
    Tissue.IVC: 155.0,
    Tissue.RHV: 150.0,
    Tissue.MHV: 150.0,
    Tissue.LHV: 150.0,
    Tissue.PORTAL: 170.0,
    Tissue.LIVER: 70.0,
    Tissue.BODY: 35.0,
    Tissue.FAT: -90.0,
    Tissue.VESSEL_WALL: 80.0,
    Tissue.PORTAL_WALL: 95.0,
    Tissue.BONE: 750.0,
    Tissue.AORTA: 190.0,
    Tissue.GEL: 0.0,
}


class PhantomSpec(BaseModel):
    """Size of the build and the ranges the seed draws the anatomy from (mm)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    length_mm: float = Field(300.0, gt=100, description="body length along x (inferior-superior)")
    width_mm: float = Field(260.0, gt=100, description="body width along y (left-right)")
    height_mm: float = Field(170.0, gt=80, description="body height above the table at the centre line")
    section_exponent: float = Field(2.4, ge=1.5, le=6.0, description="superellipse exponent of the cross-section")
    end_taper: float = Field(0.06, ge=0, lt=0.5, description="relative height loss at the body's ends")
    ct_spacing_mm: float = Field(0.8, gt=0.2, le=3.0, description="isotropic CT voxel size")
    ct_margin_mm: float = Field(6.0, ge=0, description="air around the body in the CT")
    ct_noise_hu: float = Field(12.0, ge=0, description="std of the CT's Gaussian noise")
    annotation_ivc_margin_mm: float | None = Field(
        80.0,
        gt=0,
        description="the CT annotation keeps the IVC only this far inferior and superior of the confluence (None: whole)",
    )
    fat_mm: Range = Field((8.0, 14.0), description="subcutaneous fat thickness")
    liver_depth_min_mm: float = Field(16.0, ge=0, description="abdominal wall in front of the liver")
    confluence_x_mm: Range = Field((-35.0, -15.0), description="x of the HV confluence (inferior of the dome)")
    dome_above_confluence_mm: Range = Field((28.0, 40.0), description="how far the dome lies superior of it")
    ivc_y_mm: Range = Field((-24.0, -12.0), description="IVC centre, right of the midline")
    ivc_z_mm: Range = Field((56.0, 68.0), description="IVC centre above the table")
    ivc_radius_mm: Range = Field((10.0, 12.0))
    hv_trunk_radius_mm: Range = Field((4.0, 6.0))
    hv_trunk_length_mm: Range = Field((38.0, 55.0))
    hv_generations: tuple[int, int] = Field((2, 3), description="branching generations below each trunk")
    portal_trunk_radius_mm: Range = Field((5.5, 7.0))
    portal_wall_mm: float = Field(1.8, gt=0, description="echogenic portal wall thickness")
    vessel_wall_mm: float = Field(0.8, gt=0, description="thin HV/IVC wall thickness")
    liver_scale: Range = Field((0.92, 1.08))
    spine_z_mm: Range = Field((24.0, 32.0), description="vertebral body centre above the table")
    ribs_per_side: int = Field(5, ge=0, le=12)
    rib_radius_mm: float = Field(4.5, gt=0)
    rib_spacing_mm: Range = Field((24.0, 30.0))


@dataclass(slots=True)
class TissueVolume:
    """Tissue codes on a regular grid in the phantom frame, axes (x, y, z)."""

    labels: np.ndarray  # (nx, ny, nz) uint8
    origin_mm: np.ndarray  # (3,) phantom coordinates of voxel (0, 0, 0)
    spacing_mm: float

    def lookup(self, points_mm: np.ndarray) -> np.ndarray:
        """Nearest-voxel tissue code at each point (..., 3); AIR outside the grid."""
        p = np.asarray(points_mm, dtype=np.float32)
        nx, ny, nz = self.labels.shape
        f = (p - self.origin_mm.astype(np.float32)) * np.float32(1.0 / self.spacing_mm) + np.float32(0.5)
        i = f.astype(np.int32)  # truncation: the grid's outer voxels (air margin) absorb (-1, 0)
        ix, iy, iz = i[..., 0], i[..., 1], i[..., 2]
        ok = (ix.view(np.uint32) < nx) & (iy.view(np.uint32) < ny) & (iz.view(np.uint32) < nz)
        flat = (ix * ny + iy) * nz + iz
        flat[~ok] = 0
        out = self.labels.reshape(-1)[flat]
        out[~ok] = Tissue.AIR
        return out


@dataclass(slots=True)
class Ellipsoid:
    centre: np.ndarray
    radii: np.ndarray


@dataclass(slots=True)
class LiverShape:
    """Smooth union of ellipsoids with a low-frequency wobble: an implicit liver (mm, < 0 inside)."""

    lobes: list[Ellipsoid]
    wobble: list[tuple[float, np.ndarray, np.ndarray]]  # (amplitude mm, wavenumbers (3,), phases (3,))
    blend_mm: float = 8.0

    def field(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Approximate signed distance (mm) at broadcastable coordinates."""
        vals = []
        for e in self.lobes:
            q = ((x - e.centre[0]) / e.radii[0]) ** 2 + ((y - e.centre[1]) / e.radii[1]) ** 2
            q = q + ((z - e.centre[2]) / e.radii[2]) ** 2
            vals.append((np.sqrt(q) - 1.0) * float(e.radii.mean()))
        k = self.blend_mm
        acc = np.exp(-vals[0] / k)
        for v in vals[1:]:
            acc = acc + np.exp(-v / k)
        f = -k * np.log(acc)
        for amp, kw, ph in self.wobble:
            f = f + amp * np.sin(kw[0] * x + ph[0]) * np.sin(kw[1] * y + ph[1]) * np.sin(kw[2] * z + ph[2])
        return f


@dataclass
class Phantom:
    """One seeded patient: anatomy, tissue volume, and the CT and HV label derived from it."""

    seed: int
    spec: PhantomSpec
    tissue: TissueVolume
    liver: LiverShape
    vessels: dict[HVLabel, list[Tube]]
    confluence_mm: np.ndarray  # (3,) phantom frame: where the HVs join the IVC
    T_phantom_from_ct: np.ndarray  # 4x4
    fat_mm: float
    ct_source: Phantom | None = field(default=None, repr=False)
    """The CT-day phantom when this one is the phantom on the table (drivers/sim/scan_day.py):
    the CT, its labels, the annotation and the targets are that one's."""
    _ct: sitk.Image | None = field(default=None, repr=False)
    _hv: sitk.Image | None = field(default=None, repr=False)
    _annotation: sitk.Image | None = field(default=None, repr=False)

    # -- body surface -------------------------------------------------------------------
    def surface_z_mm(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Top of the body above the table (phantom frame), NaN off the body's footprint."""
        return body_surface_z(self.spec, x_mm, y_mm)

    # -- images --------------------------------------------------------------------------
    @property
    def T_ct_from_phantom(self) -> np.ndarray:
        return invert(self.T_phantom_from_ct)

    def _ct_array_order(self, vol: np.ndarray) -> np.ndarray:
        """Phantom-ordered (x, y, z) array -> SimpleITK's (k, j, i) = (S, P, L) order."""
        return np.ascontiguousarray(vol[::-1, :, ::-1].transpose(0, 2, 1))

    def _ct_geometry(self, image: sitk.Image) -> sitk.Image:
        s = self.spec.ct_spacing_mm
        nx, ny, nz = self.tissue.labels.shape
        corner = self.tissue.origin_mm + np.array([(nx - 1) * s, 0.0, (nz - 1) * s])  # voxel (0,0,0)
        image.SetSpacing((s, s, s))
        image.SetOrigin(tuple(float(v) for v in apply(self.T_ct_from_phantom, corner)))
        image.SetDirection((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
        return image

    def ct_image(self) -> sitk.Image:
        """CT in HU (int16) with Gaussian noise, LPS, identity direction."""
        if self.ct_source is not None:
            return self.ct_source.ct_image()
        if self._ct is None:
            lut = np.zeros(256, dtype=np.float32)
            for t, hu in HU_BY_TISSUE.items():
                lut[int(t)] = hu
            arr = lut[self._ct_array_order(self.tissue.labels)]
            rng = np.random.default_rng([self.seed, 7301])
            arr += rng.standard_normal(arr.shape, dtype=np.float32) * np.float32(self.spec.ct_noise_hu)
            np.clip(arr, -1024, 3000, out=arr)
            self._ct = self._ct_geometry(sitk.GetImageFromArray(arr.astype(np.int16)))
        return self._ct

    def hv_label_image(self) -> sitk.Image:
        """uint8 HV annotation on the CT grid (:class:`HVLabel` values, lumens only)."""
        if self.ct_source is not None:
            return self.ct_source.hv_label_image()
        if self._hv is None:
            lab = self._ct_array_order(self.tissue.labels)
            hv = np.where(lab <= int(HVLabel.PORTAL), lab, 0).astype(np.uint8)
            self._hv = self._ct_geometry(sitk.GetImageFromArray(hv))
        return self._hv

    def annotation_image(self) -> sitk.Image:
        """The HV annotation a radiologist would draw in this CT (the mission's ``hv_label`` input).

        The hepatic and portal veins whole, the IVC only along the liver
        (``annotation_ivc_margin_mm`` either side of the confluence, inferior-superior): the
        veins are the landmark, and nobody traces the IVC down the whole abdomen to annotate
        them. The full label (:meth:`hv_label_image`) stays the simulator's ground truth. An
        annotation with the IVC's full length moves the paper's centroid start of registration
        15-25 mm along inferior-superior; one cropped to 40 mm leaves the grid targets' slices
        without the IVC the US masks show (docs/evaluation-notes.md).
        """
        if self.ct_source is not None:
            return self.ct_source.annotation_image()
        if self._annotation is None:
            hv = self.hv_label_image()
            margin = self.spec.annotation_ivc_margin_mm
            if margin is None:
                self._annotation = hv
            else:
                arr = sitk.GetArrayFromImage(hv)  # (k, j, i) = (S, P, L)
                conf_s = float(apply(self.T_ct_from_phantom, np.asarray(self.confluence_mm))[2])
                s = hv.GetOrigin()[2] + np.arange(arr.shape[0]) * hv.GetSpacing()[2]
                far = (np.abs(s - conf_s) > margin)[:, None, None]
                arr[far & (arr == int(HVLabel.IVC))] = 0
                out = sitk.GetImageFromArray(arr)
                out.CopyInformation(hv)
                self._annotation = out
        return self._annotation

    # -- targets -------------------------------------------------------------------------
    def in_liver_parenchyma(self, points_mm: np.ndarray, clearance_mm: float = 4.0) -> np.ndarray:
        """True where a phantom point is liver tissue at least ``clearance_mm`` from any vessel."""
        p = np.atleast_2d(points_mm)
        ok = self.tissue.lookup(p) == Tissue.LIVER
        all_tubes = [t for tubes in self.vessels.values() for t in tubes]
        return ok & (tube_distance_mm(p, all_tubes) > clearance_mm)

    def default_targets_ct_mm(self) -> np.ndarray:
        """A handful of liver points beside the hepatic veins (CT LPS mm), fixed by the seed."""
        if self.ct_source is not None:
            return self.ct_source.default_targets_ct_mm()
        rng = np.random.default_rng([self.seed, 4242])
        found: list[np.ndarray] = []
        for label in (HVLabel.RHV, HVLabel.MHV, HVLabel.LHV):
            trunk = self.vessels[label][0]
            for frac in (0.5, 0.9):
                c = trunk.points[int(frac * (len(trunk.points) - 1))]
                for _ in range(40):
                    off = rng.normal(size=3) * np.array([4.0, 1.0, 1.0])
                    off *= rng.uniform(10.0, 16.0) / np.linalg.norm(off)
                    p = c + off
                    if self.in_liver_parenchyma(p)[0]:
                        found.append(p)
                        break
        return apply(self.T_ct_from_phantom, np.asarray(found))

    def target_grid_ct_mm(
        self,
        n_lr: int = 10,
        n_is: int = 10,
        span_lr_mm: float = 100.0,
        span_is_mm: float = 20.0,
        depth_mm: float | None = None,
    ) -> np.ndarray:
        """The evaluation's grid (n_lr * n_is, 3) in CT mm: one depth, centred on the liver.

        The grid lies in a plane ``depth_mm`` below the anterior surface at its centre
        (default: the depth of the liver's centroid); the centre is the liver centroid's x
        and the middle of the liver's left-right extent at that depth. Rows run
        inferior-superior (slow), columns left-right (fast).
        """
        if self.ct_source is not None:
            return self.ct_source.target_grid_ct_mm(n_lr, n_is, span_lr_mm, span_is_mm, depth_mm)
        cx, cy, cz = self.liver_centroid_mm
        top = float(self.surface_z_mm(np.array([cx]), np.array([cy]))[0])
        z = cz if depth_mm is None else top - depth_mm
        ys = np.arange(-130.0, 130.0, 0.5)
        inside = self.liver.field(np.full_like(ys, cx), ys, np.full_like(ys, z)) < 0
        y_mid = 0.5 * (ys[inside].min() + ys[inside].max()) if inside.any() else cy
        gy = y_mid + np.linspace(-span_lr_mm / 2, span_lr_mm / 2, n_lr)
        gx = cx + np.linspace(-span_is_mm / 2, span_is_mm / 2, n_is)
        X, Y = np.meshgrid(gx, gy, indexing="ij")
        pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)
        return apply(self.T_ct_from_phantom, pts)

    @functools.cached_property
    def liver_centroid_mm(self) -> np.ndarray:
        """Centroid of the liver (phantom frame), parenchyma and the vessels inside it."""
        lab = self.tissue.labels[::2, ::2, ::2]
        idx = np.argwhere((lab == Tissue.LIVER) | ((lab >= 1) & (lab <= 5)) | (lab == Tissue.VESSEL_WALL))
        s = self.tissue.spacing_mm * 2
        return self.tissue.origin_mm + idx.mean(axis=0) * s


# ---------------------------------------------------------------------------------------
# building


def body_surface_z(spec: PhantomSpec, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
    """Superellipse cross-section, slightly lower toward the body's ends; NaN off the body."""
    x = np.asarray(x_mm, dtype=float)
    y = np.asarray(y_mm, dtype=float)
    half_l = spec.length_mm / 2
    u = (x / half_l) ** 2
    height = spec.height_mm * (1.0 - spec.end_taper * u)
    half_w = spec.width_mm / 2 * (1.0 - 0.5 * spec.end_taper * u)
    r = np.abs(y) / half_w
    n = spec.section_exponent
    with np.errstate(invalid="ignore"):
        z = height * np.power(np.clip(1.0 - r**n, 0.0, None), 1.0 / n)
    return np.where((np.abs(x) <= half_l) & (r < 1.0), z, np.nan)


def _uniform(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1]))


def _unit(v: list[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


def _ribs(spec: PhantomSpec, rng: np.random.Generator, x_limit: float) -> list[Tube]:
    """Ribs as oblique arcs just under the skin of the flanks, descending anteriorly."""
    n = spec.section_exponent
    a, h = spec.width_mm / 2, spec.height_mm
    depth = 11.0 + spec.rib_radius_mm
    tubes: list[Tube] = []
    for side in (-1.0, 1.0):
        x0 = -spec.length_mm / 2 + rng.uniform(8.0, 22.0)
        for _ in range(spec.ribs_per_side):
            if x0 > x_limit:
                break
            phi_top = np.deg2rad(rng.uniform(68.0, 78.0))
            phis = np.linspace(np.deg2rad(15.0), phi_top, 14)
            # superellipse points of the cross-section, then inward along the normal
            yy = a * np.cos(phis) ** (2.0 / n)
            zz = h * np.sin(phis) ** (2.0 / n)
            ty, tz = np.gradient(yy), np.gradient(zz)
            nrm = np.hypot(ty, tz)
            ny_, nz_ = -tz / nrm, ty / nrm  # inward normal (toward the centre)
            yy, zz = yy + depth * ny_, zz + depth * nz_
            travel = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(yy), np.diff(zz)))])
            xx = x0 + 0.35 * travel
            pts = np.stack([xx, side * yy, zz], axis=1)
            tubes.append(Tube(points=pts, radii=np.full(len(pts), spec.rib_radius_mm)))
            x0 += _uniform(rng, spec.rib_spacing_mm)
    return tubes


@functools.lru_cache(maxsize=4)
def make_phantom(seed: int, spec: PhantomSpec | None = None) -> Phantom:
    """Build (or fetch from the in-process cache) the phantom of ``seed``."""
    spec = spec or PhantomSpec()
    rng = np.random.default_rng([int(seed), 1977])
    s = spec.ct_spacing_mm
    m = spec.ct_margin_mm
    lo = np.array([-spec.length_mm / 2 - m, -spec.width_mm / 2 - m, -m])
    hi = np.array([spec.length_mm / 2 + m, spec.width_mm / 2 + m, spec.height_mm + m])
    shape = tuple(int(v) for v in np.ceil((hi - lo) / s).astype(int) + 1)
    xs, ys, zs = (lo[i] + s * np.arange(shape[i]) for i in range(3))
    vol = np.zeros(shape, dtype=np.uint8)

    # body and subcutaneous fat from the heightfield
    top = body_surface_z(spec, xs[:, None], ys[None, :])
    top = np.nan_to_num(top, nan=-1.0).astype(np.float32)
    zz = zs.astype(np.float32)[None, None, :]
    body = (zz < top[:, :, None]) & (zz >= 0)
    fat_mm = _uniform(rng, spec.fat_mm)
    vol[body] = Tissue.BODY
    vol[body & (zz > top[:, :, None] - fat_mm)] = Tissue.FAT

    # anatomy draws
    x_c = _uniform(rng, spec.confluence_x_mm)
    dome = _uniform(rng, spec.dome_above_confluence_mm)
    ivc_y, ivc_z = _uniform(rng, spec.ivc_y_mm), _uniform(rng, spec.ivc_z_mm)
    ivc_r = _uniform(rng, spec.ivc_radius_mm)
    sc = _uniform(rng, spec.liver_scale) * rng.uniform(0.96, 1.04, size=3)
    rx1 = 80.0 * sc[0]
    lobes = [
        Ellipsoid(np.array([x_c - dome + rx1, ivc_y - 40.0, ivc_z + 22.0]), np.array([rx1, 68.0, 58.0]) * [1, sc[1], sc[2]]),
        Ellipsoid(np.array([x_c + 30.0, ivc_y + 45.0, ivc_z + 50.0]), np.array([55.0, 62.0, 30.0]) * sc),
        Ellipsoid(np.array([x_c + 25.0, ivc_y + 5.0, ivc_z + 15.0]), np.array([45.0, 35.0, 35.0]) * sc),
    ]
    wobble = [
        (rng.uniform(2.0, 4.0), rng.uniform(0.02, 0.06, size=3), rng.uniform(0, 2 * np.pi, size=3)) for _ in range(3)
    ]
    liver = LiverShape(lobes=lobes, wobble=wobble)

    # liver inside its bounding box, behind the abdominal wall
    bb_lo = np.min([e.centre - e.radii for e in lobes], axis=0) - 6
    bb_hi = np.max([e.centre + e.radii for e in lobes], axis=0) + 6
    i0 = np.clip(np.floor((bb_lo - lo) / s).astype(int), 0, shape)
    i1 = np.clip(np.ceil((bb_hi - lo) / s).astype(int) + 1, 0, shape)
    sl = tuple(slice(i0[k], i1[k]) for k in range(3))
    fx = xs[sl[0]].astype(np.float32)[:, None, None]
    fy = ys[sl[1]].astype(np.float32)[None, :, None]
    fz = zs[sl[2]].astype(np.float32)[None, None, :]
    wall = max(spec.liver_depth_min_mm, fat_mm + 5.0)
    liver_mask = (liver.field(fx, fy, fz) < 0) & (fz < top[sl[0], sl[1]][:, :, None] - wall) & (fz > 2.0)
    sub = vol[sl]
    sub[liver_mask] = Tissue.LIVER

    def top_at(p: np.ndarray) -> float:
        return float(np.nan_to_num(body_surface_z(spec, p[0], p[1]), nan=-1.0))

    def inside_liver(p: np.ndarray, margin: float = 3.0) -> bool:
        return bool(liver.field(p[0], p[1], p[2]) < -margin) and p[2] < top_at(p) - wall - margin

    # IVC: along x, rising a little toward the heart superior of the dome
    ivc_x = np.linspace(-spec.length_mm / 2 - m, spec.length_mm / 2 + m, 40)
    ivc_pts = np.stack(
        [
            ivc_x,
            ivc_y + 2.0 * np.sin(ivc_x / 60.0 + rng.uniform(0, 6.28)),
            ivc_z + 0.18 * np.clip(x_c - 10.0 - ivc_x, 0.0, None),
        ],
        axis=1,
    )
    ivc = [Tube(points=ivc_pts, radii=np.full(len(ivc_pts), ivc_r))]

    # hepatic veins: roots on the IVC's anterior wall at x_c, fanning anteriorly
    hv: dict[HVLabel, list[Tube]] = {}
    roots = []
    dirs = {
        HVLabel.RHV: ([0.28, -0.80, 0.52], [0.0, -0.75, 0.66]),
        HVLabel.MHV: ([0.32, -0.08, 0.94], [0.0, 0.05, 1.0]),
        HVLabel.LHV: ([0.28, 0.78, 0.56], [0.0, 0.6, 0.8]),
    }
    c_ivc = np.array([x_c, ivc_y, ivc_z])
    for label, (d_prior, root_dir) in dirs.items():
        d = _unit(np.asarray(d_prior) + rng.normal(0, 0.08, size=3))
        root = c_ivc + (ivc_r - 1.0) * _unit(root_dir) + np.array([rng.normal(0, 2.0), 0, 0])
        roots.append(root)
        gens = int(rng.integers(spec.hv_generations[0], spec.hv_generations[1] + 1))
        params = TreeParams(generations=gens, taper=0.8, angle_deg=(20.0, 38.0))
        r0 = _uniform(rng, spec.hv_trunk_radius_mm)
        length = _uniform(rng, spec.hv_trunk_length_mm)
        # the first few mm lie inside the IVC wall: grow without the liver check there
        stub = grow_branch(rng, root, d, 6.0, r0, TreeParams(wiggle_deg=0.0, step_mm=2.0), lambda p: True, 0)
        assert stub is not None
        tree = grow_tree(rng, stub.points[-1], d, length, r0, params, inside_liver)
        hv[label] = [stub, *tree] if tree else [stub]
    confluence = np.mean(roots, axis=0)

    # portal vein: main trunk from inferior-left to the hilum, then right and left trees
    hilum = np.array([x_c + rng.uniform(42.0, 58.0), ivc_y + rng.uniform(5.0, 15.0), ivc_z + rng.uniform(24.0, 32.0)])
    pr = _uniform(rng, spec.portal_trunk_radius_mm)
    main_start = hilum + np.array([45.0, 38.0, -12.0])
    main = Tube(points=np.linspace(main_start, hilum, 12), radii=np.linspace(pr, pr * 0.95, 12))
    portal = [main]
    pparams = TreeParams(generations=2, taper=0.85, angle_deg=(25.0, 45.0), length_ratio=(0.6, 0.85))
    for d_branch, r_frac, length in (([-0.25, -1.0, 0.25], 0.82, 34.0), ([-0.15, 1.0, 0.55], 0.72, 38.0)):
        portal += grow_tree(rng, hilum, _unit(d_branch), length, pr * r_frac, pparams, lambda p: inside_liver(p, 1.0))

    spine_z = _uniform(rng, spec.spine_z_mm)
    aorta_pts = np.stack([ivc_x, np.full_like(ivc_x, 22.0), np.full_like(ivc_x, spine_z + 27.0)], axis=1)
    aorta = [Tube(points=aorta_pts, radii=np.full(len(aorta_pts), 10.0))]

    # walls first, then lumens (the IVC last, so HV roots open into it), then bone
    paint_tubes(vol, lo, s, portal, Tissue.PORTAL_WALL, spec.portal_wall_mm, mode="wall")
    hv_tubes = [t for tubes in hv.values() for t in tubes]
    paint_tubes(vol, lo, s, hv_tubes + ivc + aorta, Tissue.VESSEL_WALL, spec.vessel_wall_mm, mode="wall")
    paint_tubes(vol, lo, s, portal, Tissue.PORTAL, mode="lumen")
    paint_tubes(vol, lo, s, aorta, Tissue.AORTA, mode="lumen")
    for label, tubes in hv.items():
        paint_tubes(vol, lo, s, tubes, Tissue(int(label)), mode="lumen")
    paint_tubes(vol, lo, s, ivc, Tissue.IVC, mode="lumen")

    # spine: vertebral bodies with discs, and the posterior arch
    yi = np.flatnonzero(np.abs(ys) < 18.0)
    zi = np.flatnonzero(np.abs(zs - spine_z) < 18.0)
    ysl, zsl = slice(yi[0], yi[-1] + 1), slice(zi[0], zi[-1] + 1)
    Y = ys[ysl][None, :, None]
    Z = zs[zsl][None, None, :]
    X = xs[:, None, None]
    vert = ((Y / 16.0) ** 2 + ((Z - spine_z) / 14.0) ** 2 < 1.0) & (np.mod(X + rng.uniform(0, 34), 34.0) > 6.0)
    sub = vol[:, ysl, zsl]
    sub[vert & body[:, ysl, zsl]] = Tissue.BONE
    arch = [Tube(points=np.array([[-spec.length_mm / 2, 0, spine_z - 20.0], [spec.length_mm / 2, 0, spine_z - 20.0]]), radii=np.array([6.0, 6.0]))]
    paint_tubes(vol, lo, s, arch, Tissue.BONE)
    paint_tubes(vol, lo, s, _ribs(spec, rng, x_limit=x_c + 60.0), Tissue.BONE)
    vol[~body] = Tissue.AIR

    T_phantom_from_ct = make_T(
        np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.array([0.0, 0.0, 100.0])
    )
    vessels: dict[HVLabel, list[Tube]] = {HVLabel.IVC: ivc, **hv, HVLabel.PORTAL: portal}
    return Phantom(
        seed=int(seed),
        spec=spec,
        tissue=TissueVolume(labels=vol, origin_mm=lo, spacing_mm=s),
        liver=liver,
        vessels=vessels,
        confluence_mm=confluence,
        T_phantom_from_ct=T_phantom_from_ct,
        fat_mm=fat_mm,
    )


# ---------------------------------------------------------------------------------------
# files


class PhantomFiles(BaseModel):
    """Where :func:`write_phantom` put each file."""

    ct: Path
    hv_label: Path
    targets: Path
    description: Path


class TargetsFile(BaseModel):
    """``targets.json``: follow-up targets in CT physical coordinates (LPS, mm)."""

    frame: str = "CT LPS mm"
    targets_ct_mm: list[tuple[float, float, float]]


class PhantomDescription(BaseModel):
    """``phantom.json``: what was built, so a run can be traced back to its phantom."""

    seed: int
    spec: PhantomSpec
    ct_size: tuple[int, int, int]
    ct_spacing_mm: tuple[float, float, float]
    ct_origin_mm: tuple[float, float, float]
    T_phantom_from_ct: list[list[float]]
    confluence_phantom_mm: tuple[float, float, float]
    confluence_ct_mm: tuple[float, float, float]
    fat_mm: float
    hv_labels: dict[str, int]
    frames: str = (
        "phantom: x inferior, y patient left, z anterior, origin on the table under the body centre; "
        "CT: LPS, identity direction"
    )


def write_phantom(phantom: Phantom, out_dir: Path) -> PhantomFiles:
    """Write ct.nii.gz, hv_label.nii.gz (the annotation), targets.json and phantom.json into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = PhantomFiles(
        ct=out_dir / "ct.nii.gz",
        hv_label=out_dir / "hv_label.nii.gz",
        targets=out_dir / "targets.json",
        description=out_dir / "phantom.json",
    )
    ct = phantom.ct_image()
    sitk.WriteImage(ct, str(files.ct), useCompression=True)
    sitk.WriteImage(phantom.annotation_image(), str(files.hv_label), useCompression=True)
    targets = TargetsFile(targets_ct_mm=[tuple(map(float, p)) for p in phantom.default_targets_ct_mm()])
    files.targets.write_text(targets.model_dump_json(indent=2))
    conf_ct = apply(phantom.T_ct_from_phantom, phantom.confluence_mm)
    desc = PhantomDescription(
        seed=phantom.seed,
        spec=phantom.spec,
        ct_size=tuple(int(v) for v in ct.GetSize()),
        ct_spacing_mm=tuple(float(v) for v in ct.GetSpacing()),
        ct_origin_mm=tuple(float(v) for v in ct.GetOrigin()),
        T_phantom_from_ct=phantom.T_phantom_from_ct.tolist(),
        confluence_phantom_mm=tuple(float(v) for v in phantom.confluence_mm),
        confluence_ct_mm=tuple(float(v) for v in conf_ct),
        fat_mm=phantom.fat_mm,
        hv_labels={lab.name: int(lab) for lab in HVLabel},
    )
    files.description.write_text(json.dumps(desc.model_dump(mode="json"), indent=2))
    return files
