"""Every knob of the B-mode simulator (:class:`UltrasoundParams`) and the tissues' acoustics.

The profile table (drivers/sim/profiles.py) sets them per difficulty profile; each knob's
source is its description and docs/evaluation-notes.md.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from liverfsm.drivers.sim.deformation import DeformationParams
from liverfsm.fan import FanGeometry


class TissueAcoustics(BaseModel):
    """Impedance (MRayl), attenuation (dB/cm/MHz) and scattering amplitude (liver = 1)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    impedance: float = Field(gt=0)
    attenuation: float = Field(ge=0)
    scatter: float = Field(ge=0)


def default_acoustics() -> dict[str, TissueAcoustics]:
    """Per-tissue values keyed by :class:`Tissue` name."""
    A = TissueAcoustics
    blood = A(impedance=1.61, attenuation=0.18, scatter=0.015)
    return {
        "AIR": A(impedance=0.0004, attenuation=1.64, scatter=0.0),
        "IVC": blood,
        "RHV": blood,
        "MHV": blood,
        "LHV": blood,
        "PORTAL": blood,
        "AORTA": blood,
        "LIVER": A(impedance=1.65, attenuation=0.7, scatter=1.0),
        "BODY": A(impedance=1.62, attenuation=0.6, scatter=0.55),
        "FAT": A(impedance=1.38, attenuation=0.63, scatter=0.35),
        "VESSEL_WALL": A(impedance=1.75, attenuation=1.09, scatter=1.1),
        "PORTAL_WALL": A(impedance=1.99, attenuation=1.09, scatter=3.2),
        "BONE": A(impedance=7.8, attenuation=5.0, scatter=1.5),
        "GEL": A(impedance=1.50, attenuation=0.05, scatter=0.0),
    }


class UltrasoundParams(BaseModel):
    """Every knob of the B-mode simulator; the profile table (drivers/sim/profiles.py) sets them per profile."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    spacing_mm: tuple[float, float] = Field((0.5, 0.5), description="pixel spacing (row, col)")
    fov_width_mm: float = Field(80.0, gt=0)
    fov_depth_mm: float = Field(150.0, gt=0)
    frequency_mhz: float = Field(3.5, gt=0)
    gain_db: float = Field(0.0, description="overall gain")
    dynamic_range_db: float = Field(55.0, gt=10, description="log compression window")
    liver_grey: float = Field(0.48, gt=0, lt=1, description="where liver at unit gain sits in the window")
    tgc_db_per_cm_mhz: float = Field(0.65, ge=0, description="time-gain compensation rate (two-way applied)")
    reflection_gain: float = Field(10.0, ge=0, description="specular echo per unit amplitude reflection")
    psf_axial_mm: float = Field(0.4, gt=0, description="axial PSF sigma")
    psf_lateral_mm: float = Field(0.9, gt=0, description="lateral PSF sigma at the focus")
    psf_lateral_far_mm: float = Field(1.8, gt=0, description="lateral PSF sigma far from the focus")
    focus_depth_mm: float = Field(60.0, gt=0)
    speckle_lattice_mm: float = Field(0.5, gt=0, description="scatterer field lattice (speckle grain)")
    display_smoothing_px: float = Field(0.7, ge=0, description="the scanner's post-log smoothing (sigma, pixels)")
    noise_db: float = Field(-40.0, description="electronic noise relative to liver echo")
    clutter: float = Field(0.0, ge=0, description="near-field reverberation haze (relative to liver)")
    clutter_depth_mm: float = Field(8.0, gt=0)
    texture: float = Field(0.0, ge=0, description="low-frequency echogenicity variation of tissue")
    banding_db: float = Field(0.0, ge=0, description="lateral gain non-uniformity (std, dB)")
    contact_force_n: float = Field(1.0, ge=0, description="below this force: no contact, blank frame")
    full_coupling_force_n: float = Field(6.0, gt=0, description="force at which coupling is complete")
    weak_coupling_db: float = Field(25.0, ge=0, description="signal loss at first contact")
    gel_mm: float = Field(4.0, ge=0, description="largest skin gap under the face still coupled by gel")
    gain_jitter_db: float = Field(0.0, ge=0, description="per-session gain variation (std)")
    echo_jitter: float = Field(0.0, ge=0, description="per-session relative echogenicity variation (std)")
    psf_jitter: float = Field(0.0, ge=0, description="per-session relative speckle size variation (std)")
    # the probe's geometry (GE Vscan Air CL: convex array, 2-5 MHz; radius and angle not published)
    probe: Literal["linear", "curvilinear"] = Field("linear", description="linear: rectangular frame; curvilinear: a fan")
    fan_radius_mm: float = Field(50.0, gt=0, description="curvilinear: radius of curvature of the array")
    fan_angle_deg: float = Field(60.0, gt=0, lt=150, description="curvilinear: opening angle of the fan")
    fan_lines: int = Field(160, ge=16, le=1024, description="curvilinear: scan lines over the fan")
    # elevational beam (slice thickness; Skolnick 1991: 3-8 mm for abdominal probes)
    elevation_fwhm_mm: float = Field(0.0, ge=0, description="slab FWHM at the elevation focus (0: a thin plane)")
    elevation_focus_mm: float = Field(65.0, gt=0, description="depth of the fixed elevation (lens) focus")
    elevation_spread: float = Field(0.1, ge=0, description="FWHM growth per mm away from the elevation focus")
    speckle_elevation_mm: float = Field(0.0, ge=0, description="scatterer lattice along the slab's normal (0: speckle_lattice_mm)")
    # image artefacts
    sidelobe_db: float = Field(-120.0, le=0, description="integrated side-lobe level of the lateral PSF (lumen clutter)")
    sidelobe_width_mm: float = Field(3.0, gt=0, description="lateral reach (sigma) of the side-lobe pedestal")
    reverberation: float = Field(0.0, ge=0, lt=1, description="echo of a near-field interface per extra round trip to the face")
    reverberation_depth_mm: float = Field(25.0, gt=0, description="interfaces shallower than this reverberate (skin, fat)")
    edge_shadow_db_per_mm: float = Field(0.0, ge=0, description="loss per mm a beam runs along a vessel's lateral wall")
    edge_shadow_max_db: float = Field(12.0, ge=0, description="cap of the edge shadow")
    gap_coupling_db: float = Field(0.0, ge=0, description="loss of a scan line whose face is gel_mm off the skin")
    deformation: DeformationParams = Field(default_factory=DeformationParams)
    acoustics: dict[str, TissueAcoustics] = Field(default_factory=default_acoustics)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(round(self.fov_depth_mm / self.spacing_mm[0])), int(round(self.fov_width_mm / self.spacing_mm[1])))

    @property
    def fan(self) -> FanGeometry | None:
        """The curvilinear probe's field of view (None for a linear probe)."""
        if self.probe != "curvilinear":
            return None
        return FanGeometry(radius_mm=self.fan_radius_mm, angle_deg=self.fan_angle_deg, depth_mm=self.fov_depth_mm)
