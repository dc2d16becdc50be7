"""Difficulty profiles of the digital twin: ``ideal``, ``bench`` (the default), ``bench_cl`` and ``hard``.

A profile gathers every knob that makes the twin easy or hard: where the phantom may lie on
the table, the arm's and force sensor's noise, the tool-calibration error, and the
ultrasound and camera appearance. ``bench`` is the headline and is meant to be as hard as
the paper's bench: a UR5e's built-in F/T sensor (bias of a few newtons, ~0.4 N noise per
sample, slow drift), 0.1 mm repeatability, a hand-measured tool offset that is off by a
couple of millimetres and half a degree, and a phantom placed by hand within +-5 cm and +-5 deg.
``bench`` images through the paper's convex probe (GE Vscan Air CL: a fan, an elevational
slab and the artefacts of real liver scans; drivers/sim/ultrasound.py); ``bench_cl`` is the
same row under the name it had before ``bench`` moved to the fan, and ``bench_linear`` is
``bench``'s world through the linear thin plane it used before.
``world`` adds the phantom's and the CT's physical error sources (tissue drag, slips, the
CT-day deformation, a person's annotation): all off at ``ideal``; their sources are listed
in docs/evaluation-notes.md.

:data:`PROFILES` is the one table: a profile's every section is in its row. The names (and
the command line's ``--profile`` choices) are :mod:`liverfsm.drivers.sim.profile_names`.
"""

from __future__ import annotations

from typing import Callable

from pydantic import BaseModel, ConfigDict, Field

from liverfsm.drivers.sim.annotation import AnnotatorParams
from liverfsm.drivers.sim.camera_render import CameraRenderParams
from liverfsm.drivers.sim.deformation import DeformationParams, DragParams
from liverfsm.drivers.sim.motion import SlipParams
from liverfsm.drivers.sim.profile_names import DEFAULT_PROFILE, PROFILE_NAMES, ProfileName
from liverfsm.drivers.sim.robot import ArmParams
from liverfsm.drivers.sim.scan_day import ScanDayParams
from liverfsm.drivers.sim.ultrasound import UltrasoundParams
from liverfsm.drivers.sim.world import CalibrationError, PlacementRanges, WorldParams

__all__ = ["PROFILES", "PROFILE_NAMES", "ProfileName", "SimProfile", "camera_params_for", "sim_profile", "ultrasound_params_for"]


class SimProfile(BaseModel):
    """Everything that sets the twin's difficulty."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str
    placement: PlacementRanges
    arm: ArmParams
    calibration: CalibrationError
    ultrasound: UltrasoundParams
    camera: CameraRenderParams
    world: WorldParams = Field(default_factory=WorldParams)


VSCAN_AIR_CL: dict[str, object] = dict(
    probe="curvilinear",
    fan_radius_mm=50.0,
    fan_angle_deg=60.0,
    elevation_fwhm_mm=3.0,
    elevation_focus_mm=65.0,
    elevation_spread=0.1,
    speckle_elevation_mm=1.5,
    sidelobe_db=-14.0,
    sidelobe_width_mm=5.0,
    reverberation=0.3,
    reverberation_depth_mm=25.0,
    edge_shadow_db_per_mm=2.0,
    gap_coupling_db=10.0,
)
"""The paper's probe and the artefacts of real liver scans (each knob's source: docs/evaluation-notes.md).

GE Vscan Air CL, convex head, 2-5 MHz (3.5 MHz centre). Its radius of curvature and opening
angle are not published: 50 mm and 60 degrees are typical of abdominal convex arrays and
should be measured on the bench from a frame's fan edges. Elevation slice 3 mm at a 65 mm
lens focus, widening 0.1 mm per mm (Skolnick 1991: 3-8 mm over depth for abdominal probes).
"""
_LINEAR_BENCH_ARTEFACTS = (  # the artefacts the linear bench keeps (the U-Nets of before tolerated these)
    "reverberation", "reverberation_depth_mm", "edge_shadow_db_per_mm")


def _ideal() -> SimProfile:
    """Clean: no noise, no tool error, the phantom nearly where expected, none of the world's errors."""
    return SimProfile(
        name="ideal",
        placement=PlacementRanges(x_mm=(425.0, 435.0), y_mm=(-5.0, 5.0), yaw_deg=(0.0, 0.0)),
        arm=ArmParams(
            force_noise_n=0.0,
            torque_noise_nmm=0.0,
            force_bias_n=0.0,
            force_drift_n_per_sqrt_s=0.0,
            repeatability_mm=0.0,
        ),
        calibration=CalibrationError(probe_offset_mm=0.0, probe_tilt_deg=0.0, camera_offset_mm=0.0, camera_rotation_deg=0.0),
        ultrasound=UltrasoundParams(  # clean, little compression
            noise_db=-60.0,
            tgc_db_per_cm_mhz=0.7,
            dynamic_range_db=60.0,
            deformation=DeformationParams(surface_mm_per_n=0.05),
        ),
        camera=CameraRenderParams(left_band=False),  # noise-free
        world=WorldParams(),
    )


def _bench(name: ProfileName, probe: dict[str, object]) -> SimProfile:
    """The paper's bench; ``probe``: the ultrasound probe's geometry and artefacts.

    ``bench`` (and its older name ``bench_cl``) images through the paper's convex probe with
    every artefact of :data:`VSCAN_AIR_CL` (the fan, the elevation slab, side-lobe clutter,
    coupling loss, out-of-plane speckle decorrelation), since the shipped U-Nets clear issue
    14's 0.90 / 0.85 held-out Dice on it (0.923 / 0.855: liverfsm/vision/weights/README.md).
    ``bench_linear`` is the linear thin plane with only the artefacts the U-Nets of before
    tolerated (reverberation, edge shadows): ``bench`` until 2026-12-15, kept for training
    data, the cross-simulator frames' planes and comparisons.
    """
    return SimProfile(
        name=name,
        placement=PlacementRanges(),
        arm=ArmParams(),
        calibration=CalibrationError(),
        ultrasound=UltrasoundParams(
            **probe,
            noise_db=-38.0,
            clutter=0.35,
            texture=0.06,
            banding_db=0.8,
            gain_jitter_db=2.5,
            echo_jitter=0.12,
            psf_jitter=0.12,
            deformation=DeformationParams(surface_mm_per_n=0.2),
        ),
        camera=CameraRenderParams(  # D405-like noise and lighting
            brightness_jitter=0.08, tint_jitter=0.04, flicker=0.03, rgb_noise=3.0, texture=0.06,
            disparity_noise_px=0.08, dropout=0.005,
        ),
        world=WorldParams(
            drag=DragParams(friction=0.05, friction_per_mm_s=0.002),
            slip=SlipParams(enabled=True, table_friction=0.3),
            scan_day=ScanDayParams(surface_rms_mm=2.0),
            annotator=AnnotatorParams(enabled=True),
        ),
    )


def _hard() -> SimProfile:
    """Everything worse than the bench, imaged through the convex probe with its artefacts."""
    return SimProfile(
        name="hard",
        placement=PlacementRanges(x_mm=(350.0, 510.0), y_mm=(-90.0, 90.0), yaw_deg=(-12.0, 12.0)),
        arm=ArmParams(
            force_noise_n=0.8,
            torque_noise_nmm=30.0,
            force_bias_n=5.0,
            force_drift_n_per_sqrt_s=0.15,
            repeatability_mm=0.3,
            tissue_k1_n_per_mm=0.8,
            tissue_k2_n_per_mm2=0.12,
        ),
        calibration=CalibrationError(probe_offset_mm=2.0, probe_tilt_deg=1.0, camera_offset_mm=3.0, camera_rotation_deg=1.0),
        ultrasound=UltrasoundParams(
            **VSCAN_AIR_CL,
            noise_db=-30.0,
            gain_db=3.0,
            dynamic_range_db=50.0,
            tgc_db_per_cm_mhz=0.6,
            clutter=0.6,
            texture=0.12,
            banding_db=1.5,
            gain_jitter_db=5.0,
            echo_jitter=0.25,
            psf_jitter=0.25,
            deformation=DeformationParams(surface_mm_per_n=0.35, depth_decay_mm=24.0),
        ),
        camera=CameraRenderParams(
            brightness_jitter=0.18, tint_jitter=0.08, flicker=0.06, rgb_noise=6.0, texture=0.12,
            disparity_noise_px=0.15, dropout=0.02, ambient=0.45,
        ),
        world=WorldParams(  # a wet table (spilled gel), a stickier face, a CT from further away
            drag=DragParams(friction=0.1, friction_per_mm_s=0.004),
            slip=SlipParams(enabled=True, table_friction=0.1, translation_mm=0.5, yaw_deg=0.2),
            scan_day=ScanDayParams(surface_rms_mm=4.0),
            annotator=AnnotatorParams(enabled=True, jitter_voxels=1.5, miss_radius_mm=2.0, miss_probability=0.7),
        ),
    )


PROFILES: dict[str, Callable[[], SimProfile]] = {
    "ideal": _ideal,
    "bench": lambda: _bench("bench", VSCAN_AIR_CL),  # the paper's bench through its convex probe
    "bench_cl": lambda: _bench("bench_cl", VSCAN_AIR_CL),  # bench's older name for the same row
    "bench_linear": lambda: _bench("bench_linear", {k: VSCAN_AIR_CL[k] for k in _LINEAR_BENCH_ARTEFACTS}),  # bench's linear thin plane
    "hard": _hard,
}
"""The one profile table: name -> a builder of that profile (fresh objects each call)."""
assert tuple(PROFILES) == PROFILE_NAMES, "the table and profile_names.ProfileName must list the same profiles"


def sim_profile(name: ProfileName = DEFAULT_PROFILE) -> SimProfile:
    """The named profile (fresh objects: callers may modify them)."""
    if name not in PROFILES:
        raise ValueError(f"unknown sim profile {name!r}: expected one of {', '.join(PROFILE_NAMES)}")
    return PROFILES[name]()


def ultrasound_params_for(profile: str) -> UltrasoundParams:
    """The ultrasound section of a profile's row (ValueError for an unknown profile)."""
    if profile not in PROFILES:
        raise ValueError(f"unknown ultrasound profile {profile!r} ({', '.join(PROFILE_NAMES)})")
    return PROFILES[profile]().ultrasound


def camera_params_for(profile: str) -> CameraRenderParams:
    """The camera section of a profile's row (ValueError for an unknown profile)."""
    if profile not in PROFILES:
        raise ValueError(f"unknown camera profile {profile!r} ({', '.join(PROFILE_NAMES)})")
    return PROFILES[profile]().camera
