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
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel

from liverfsm.drivers.sim.phantom_anatomy import (
    Ellipsoid,
    HVLabel,
    LiverShape,
    PhantomSpec,
    Range,
    Tissue,
    body_surface_z,
)
from liverfsm.drivers.sim.phantom_build import build_anatomy
from liverfsm.drivers.sim.vessels import Tube, tube_distance_mm

__all__ = [
    "Ellipsoid", "HVLabel", "LiverShape", "Phantom", "PhantomFiles", "PhantomSpec", "Range", "Tissue", "TissueVolume",
    "body_surface_z", "make_phantom", "write_phantom",
]  # fmt: skip
from liverfsm.geometry import apply, invert, make_T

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


@functools.lru_cache(maxsize=4)
def make_phantom(seed: int, spec: PhantomSpec | None = None) -> Phantom:
    """Build (or fetch from the in-process cache) the phantom of ``seed`` (drivers/sim/phantom_build.py)."""
    spec = spec or PhantomSpec()
    a = build_anatomy(seed, spec)
    T_phantom_from_ct = make_T(
        np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.array([0.0, 0.0, 100.0])
    )
    return Phantom(
        seed=int(seed),
        spec=spec,
        tissue=TissueVolume(labels=a.labels, origin_mm=a.origin_mm, spacing_mm=a.spacing_mm),
        liver=a.liver,
        vessels=a.vessels,
        confluence_mm=a.confluence_mm,
        T_phantom_from_ct=T_phantom_from_ct,
        fat_mm=a.fat_mm,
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
