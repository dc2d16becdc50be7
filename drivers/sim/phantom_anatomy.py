"""What a phantom is made of: tissue and HV label codes, the build's spec (the ranges a seed
draws from), the implicit liver shape and the body's top surface. Phantom frame, mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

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
