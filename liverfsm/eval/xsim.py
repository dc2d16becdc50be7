"""Frames of the twin's anatomy rendered by an independent physics simulator (pymust, the Python
port of MUST/SIMUS), for the cross-simulator segmentation benchmark (issue 16, point 1).

The twin supplies only the anatomy: the tissue codes on the probe's image plane at a pose and
force (``UltrasoundSim.render_stages(...).labels``, compression included) and the labels an
annotator would draw (``visible_labels``). Everything acoustic is pymust's: point scatterers
on that plane, a C5-2v convex array (pymust's own ``getparam('C5-2v')``: 128 elements,
0.508 mm pitch, 49.57 mm radius, 3.57 MHz), one unsteered diverging transmit, SIMUS
pressure fields with frequency-dependent attenuation, RF -> IQ and delay-and-sum onto our
frame's pixel grid (300 x 160 at 0.5 mm: column cols/2 under the array's centre, row 0 at its
apex element), then our display chain (time-gain compensation of the stated attenuation, log
compression over a dynamic range, a gain) to uint8. Pixels outside the fan are 0.

Stated tissue values (this renderer's own, not the twin's): the scatterer density is uniform
(``density_per_mm2``; echogenicity is in the amplitude), Gaussian reflection coefficients of
standard deviation ``AMPLITUDES``: liver 1 (0 dB reference), blood 0.01 (-40 dB: blood
backscatters 30-50 dB below liver at 3-5 MHz, Shung & Thieme, Ultrasonic scattering in
biological tissues, 1993), fat 0.5, body wall 0.7, vessel wall 1.4, portal wall 3 (the
echogenic portal triad), bone 4 at its surface. Shadows and coupling along rays: a scatterer
beyond bone (x 0.05) or air (x 0) on its ray from the array's centre of curvature is
attenuated; an uncoupled column (air under the face) leaves its whole ray dark.
Frames rendered here are test data only: never train on them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

AMPLITUDES: dict[str, float] = {
    "AIR": 0.0, "GEL": 0.0,
    "IVC": 0.01, "RHV": 0.01, "MHV": 0.01, "LHV": 0.01, "PORTAL": 0.01, "AORTA": 0.01,
    "LIVER": 1.0, "BODY": 0.7, "FAT": 0.5, "VESSEL_WALL": 1.4, "PORTAL_WALL": 3.0, "BONE": 4.0,
}
BEYOND_BONE = 0.05
BEYOND_AIR = 0.0


class XsimParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    density_per_mm2: float = Field(0.5, gt=0, description="scatterers per mm^2 of image plane inside the fan")
    max_depth_mm: float = Field(130.0, gt=0, description="scatterers are placed down to this depth")
    attenuation_db_cm_mhz: float = Field(0.5, ge=0, description="pymust's frequency-dependent attenuation (liver: 0.5)")
    db_thresh: float = Field(-30.0, lt=0, description="SIMUS: frequency components below this are skipped")
    element_splitting: int = Field(1, ge=1, description="SIMUS: sub-elements per element")


@dataclass
class XsimFrame:
    envelope: np.ndarray  # (rows, cols) float32, TGC applied, before log compression; 0 outside the fan
    fan: np.ndarray  # (rows, cols) bool
    labels: np.ndarray  # (rows, cols) uint8 tissue codes of the plane (the twin's)
    n_scatterers: int


def fan_mask(shape: tuple[int, int], spacing_mm: tuple[float, float], radius_mm: float, half_angle_rad: float) -> np.ndarray:
    """Pixels of our frame grid inside a convex array's field of view."""
    x, z = pixel_xz_mm(shape, spacing_mm)
    theta = np.arctan2(x, z + radius_mm)
    return (np.abs(theta) <= half_angle_rad) & (np.hypot(x, z + radius_mm) >= radius_mm)


def pixel_xz_mm(shape: tuple[int, int], spacing_mm: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(x lateral, z depth) of every pixel, as liverfsm.geometry.T_probe_from_image places them."""
    rows, cols = shape
    z = np.arange(rows, dtype=float)[:, None] * spacing_mm[0] * np.ones((1, cols))
    x = (np.arange(cols, dtype=float)[None, :] - cols / 2.0) * spacing_mm[1] * np.ones((rows, 1))
    return x, z


def _ray_attenuation(labels: np.ndarray, x: np.ndarray, z: np.ndarray, radius_mm: float, sx: np.ndarray, sz: np.ndarray, tissue: Any) -> np.ndarray:
    """Per-scatterer factor from what lies between it and the array along its ray."""
    theta_px = np.arctan2(x, z + radius_mm)
    r_px = np.hypot(x, z + radius_mm)
    bins = np.linspace(theta_px.min(), theta_px.max(), 721)
    b_px = np.clip(np.digitize(theta_px, bins), 0, len(bins))
    first_bone = np.full(len(bins) + 1, np.inf)
    first_air = np.full(len(bins) + 1, np.inf)
    bin_rad = float(bins[1] - bins[0])
    pixel = 0.5 * float(np.hypot(x[0, 1] - x[0, 0], z[min(1, len(z) - 1), 0] - z[0, 0]) or 0.5)
    for code, first in ((tissue.BONE, first_bone), (tissue.AIR, first_air)):
        sel = labels == code
        b, r = b_px[sel], r_px[sel]
        span = np.ceil(pixel / np.maximum(r, 1e-6) / bin_rad).astype(int)  # bins a pixel's width covers at its range
        for d in range(-int(span.max(initial=0)), int(span.max(initial=0)) + 1):
            ok = np.abs(d) <= span
            np.minimum.at(first, np.clip(b[ok] + d, 0, len(bins)), r[ok])
    b_s = np.clip(np.digitize(np.arctan2(sx, sz + radius_mm), bins), 0, len(bins))
    r_s = np.hypot(sx, sz + radius_mm)
    factor = np.ones(len(sx))
    factor[r_s > first_bone[b_s] + 1.0] = BEYOND_BONE  # the bone's own surface (first mm) still echoes
    factor[r_s > first_air[b_s]] = BEYOND_AIR
    return factor


def ray_visible(labels: np.ndarray, spacing_mm: tuple[float, float], radius_mm: float = 49.57) -> np.ndarray:
    """Pixels whose ray from the convex array's centre of curvature meets no bone or air first.

    The cross-simulator benchmark's truth: what an annotator could see on a pymust frame (the
    twin's own ``visible_labels`` follows the twin's straight columns instead).
    """
    from liverfsm.drivers.sim.phantom import Tissue

    x, z = pixel_xz_mm(labels.shape, spacing_mm)
    factor = _ray_attenuation(labels, x, z, radius_mm, x.ravel(), z.ravel(), Tissue).reshape(labels.shape)
    return factor > 0.5


def render_xsim(labels: np.ndarray, spacing_mm: tuple[float, float], rng: np.random.Generator, params: XsimParams | None = None) -> XsimFrame:
    """One pymust frame of a tissue-code plane (rows = depth from the array's apex, cols lateral)."""
    import pymust  # optional dependency (install.sh installs it)

    from liverfsm.drivers.sim.phantom import Tissue

    p = params or XsimParams()
    probe = pymust.getparam("C5-2v")
    probe.fs = 4 * probe.fc
    probe.attenuation = p.attenuation_db_cm_mhz
    radius_mm = float(probe.radius) * 1e3
    half_angle = (probe.Nelements - 1) / 2.0 * float(probe.pitch) / float(probe.radius)
    shape = labels.shape
    x, z = pixel_xz_mm(shape, spacing_mm)
    fan = fan_mask(shape, spacing_mm, radius_mm, half_angle)
    region = fan & (z <= p.max_depth_mm)
    area_mm2 = float(region.sum()) * spacing_mm[0] * spacing_mm[1]
    n = max(1, int(round(p.density_per_mm2 * area_mm2)))
    # uniform scatterers in the fan: draw in the bounding box, keep those inside
    xs_all = rng.uniform(x[region].min(), x[region].max() + spacing_mm[1], 3 * n)
    zs_all = rng.uniform(0.0, p.max_depth_mm, 3 * n)
    r_idx = np.clip(np.rint(zs_all / spacing_mm[0]).astype(int), 0, shape[0] - 1)
    c_idx = np.clip(np.rint(xs_all / spacing_mm[1] + shape[1] / 2.0).astype(int), 0, shape[1] - 1)
    inside = region[r_idx, c_idx]
    xs, zs, r_idx, c_idx = xs_all[inside][:n], zs_all[inside][:n], r_idx[inside][:n], c_idx[inside][:n]
    amp_lut = np.zeros(256)
    for name, a in AMPLITUDES.items():
        amp_lut[int(Tissue[name])] = a
    codes = labels[r_idx, c_idx]
    rc = rng.standard_normal(len(xs)) * amp_lut[codes] * _ray_attenuation(labels, x, z, radius_mm, xs, zs, Tissue)

    options = pymust.utils.Options()
    options.dBThresh = p.db_thresh
    options.ElementSplitting = p.element_splitting
    options.WaitBar = False
    txdel = np.zeros((1, probe.Nelements))  # all elements at once: the convex face's diverging wave
    rf, _ = pymust.simus(xs * 1e-3, zs * 1e-3, rc, txdel, probe, options)
    iq = pymust.rf2iq(rf, probe)
    das = pymust.dasmtx(iq, x * 1e-3, z * 1e-3, txdel, probe)
    env = np.abs(das @ iq.flatten(order="F")).reshape(shape, order="F")
    # the scanner's TGC: undo the two-way attenuation at the centre frequency
    env = env * 10.0 ** (2.0 * p.attenuation_db_cm_mhz * (probe.fc / 1e6) * (np.hypot(x, z + radius_mm) - radius_mm) / 10.0 / 20.0)
    env = np.where(fan, env, 0.0).astype(np.float32)
    return XsimFrame(envelope=env, fan=fan, labels=labels, n_scatterers=len(xs))


def display(envelope: np.ndarray, fan: np.ndarray, reference: float, gain_db: float = 0.0, dynamic_range_db: float = 60.0) -> np.ndarray:
    """Our display chain: dB re ``reference`` plus the gain, mapped over the dynamic range to 0-255."""
    db = 20.0 * np.log10(np.maximum(envelope, 1e-12) / reference) + gain_db
    grey = 255.0 * (db + dynamic_range_db) / dynamic_range_db
    return np.where(fan, np.clip(grey, 0, 255), 0).astype(np.uint8)


def liver_reference(envelope: np.ndarray, labels: np.ndarray, fan: np.ndarray, liver_grey: float = 132.0, dynamic_range_db: float = 60.0) -> float:
    """The reference level that puts the median liver envelope at ``liver_grey`` (the twin's liver median)."""
    from liverfsm.drivers.sim.phantom import Tissue

    liver = envelope[(labels == Tissue.LIVER) & fan & (envelope > 0)]
    level = float(np.median(liver)) if liver.size else float(np.median(envelope[fan & (envelope > 0)]))
    return level / 10.0 ** ((liver_grey / 255.0 * dynamic_range_db - dynamic_range_db) / 20.0)
