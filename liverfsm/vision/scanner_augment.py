"""Training-time randomisation of what a real scanner varies (issue 16, point 2), so the U-Nets
learn hepatic veins rather than our renderer's look.

The twin draws every lumen pitch black (median grey 8 against liver 132), with speckle about
twice as coarse axially as a C5-2v's and a rectangular field of view; a real scanner fills
lumens with clutter and side lobes 8-30 dB under liver, and users turn gain and dynamic range.
Per sample, on the frame at the network's input size, in this order:

1. back to echo amplitude through the twin's display chain (``twin_dynamic_range_db``);
2. new speckle: the amplitude smoothed (old speckle removed) times a fresh Rayleigh field
   whose grain (axial, lateral) is drawn (``speckle_sigma_px``);
3. side lobes and slice thickness: an anisotropic blur of the amplitude (``blur_sigma_px``);
4. a clutter floor under every dark region (lumen, shadow): ``floor_db`` relative to liver (the
   twin's own lumen echoes sit about 25 dB under liver, so floors below that change little);
5. a depth-gain ramp (a mis-set TGC): ``depth_gain_db`` over the full depth;
6. log compression at a drawn dynamic range and gain (``dynamic_range_db``, ``gain_db``), a grey
   curve (``gamma``) and electronic noise (``noise_grey``);
7. with probability ``fan_p``, a convex array's fan (apex radius, half angle drawn) with a soft
   edge, and with ``contact_edge_p`` one side fading out (partial contact); labels outside the
   fan are dropped, as an annotator could not draw them;
8. outside the frame's own field of view (``fov``: the twin's fan on a convex profile's frames)
   the display stays black, as a scanner's does: no clutter floor, gain or noise there.

Geometry varies across the training data's profiles as well (a linear thin plane, the convex
probe's fan with its elevation slab: ``default_training_params``), so the fan of step 7 is a
second geometry, on linear and convex frames alike.

Ranges: the issue's (floor -8 to -30 dB, gain +-10 dB, dynamic range 40-70 dB) and the C5-2v
geometry (radius 49.6 mm, half angle 37 deg). Frames from the cross-simulator benchmark
(pymust) are never training data.
"""

from __future__ import annotations

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

Range = tuple[float, float]


class ScannerAugmentParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    p: float = Field(0.8, ge=0, le=1, description="share of samples randomised (the rest keep the twin's look)")
    twin_dynamic_range_db: float = Field(55.0, gt=10, description="the twin's log-compression window (UltrasoundParams.dynamic_range_db)")
    twin_liver_grey: float = Field(0.48, gt=0, lt=1, description="where the twin puts liver in the window")
    floor_db: Range = Field((-30.0, -8.0), description="clutter floor relative to liver (issue 16)")
    speckle_sigma_px: Range = Field((0.3, 1.2), description="grain of the new speckle (Gaussian sigma at input size)")
    respeckle_p: float = Field(0.7, ge=0, le=1)
    blur_sigma_px: Range = Field((0.0, 1.0), description="side-lobe / slice-thickness blur, lateral; axial is a third of it")
    depth_gain_db: Range = Field((-8.0, 8.0), description="TGC error from top to bottom of the frame")
    gain_db: Range = Field((-10.0, 10.0))
    dynamic_range_db: Range = Field((40.0, 70.0))
    gamma: Range = Field((0.75, 1.35), description="grey-level curve exponent")
    noise_grey: Range = Field((0.0, 6.0), description="additive noise sigma, grey levels")
    fan_p: float = Field(0.5, ge=0, le=1)
    fan_radius_px: Range = Field((30.0, 55.0), description="apex radius at input size (C5-2v: 49.6 mm = ~42 px at 1.17 mm/px)")
    fan_half_angle_deg: Range = Field((28.0, 40.0))
    fan_edge_px: Range = Field((0.5, 3.0), description="soft edge width")
    contact_edge_p: float = Field(0.2, ge=0, le=1, description="one side of the face out of contact")


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1]))


def _rayleigh_field(rng: np.random.Generator, shape: tuple[int, int], sigma_axial: float, sigma_lateral: float) -> np.ndarray:
    """|complex Gaussian| blurred to a grain, normalised to unit mean: fully developed speckle."""
    re: np.ndarray = rng.standard_normal(shape).astype(np.float32)
    im: np.ndarray = rng.standard_normal(shape).astype(np.float32)
    if sigma_axial > 0.05 or sigma_lateral > 0.05:
        re = cv2.GaussianBlur(re, (0, 0), sigmaX=max(sigma_lateral, 0.05), sigmaY=max(sigma_axial, 0.05))
        im = cv2.GaussianBlur(im, (0, 0), sigmaX=max(sigma_lateral, 0.05), sigmaY=max(sigma_axial, 0.05))
    amp = np.hypot(re, im)
    return amp / max(float(amp.mean()), 1e-6)


def fan_weight(shape: tuple[int, int], radius_px: float, half_angle_rad: float, edge_px: float) -> np.ndarray:
    """Soft mask of a convex array's field of view on a frame whose row 0 touches the array's apex."""
    rows, cols = shape
    r = np.arange(rows, dtype=np.float32)[:, None] + radius_px
    c = np.arange(cols, dtype=np.float32)[None, :] - cols / 2.0
    dist = np.hypot(r, c)
    lateral = (half_angle_rad - np.abs(np.arctan2(c, r))) * dist  # px inside the fan's side edge
    return (1.0 / (1.0 + np.exp(-lateral / max(edge_px, 1e-3)))).astype(np.float32)


def scanner_augment(
    image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, p: ScannerAugmentParams, fov: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One randomised (image uint8, mask bool) pair; the mask loses what falls outside a fan.

    ``fov``: the frame's field of view (bool, the image's shape; None: all of it), kept black outside.
    """
    if rng.random() >= p.p:
        return image, mask
    rows, cols = image.shape
    dr0 = p.twin_dynamic_range_db
    liver_db0 = p.twin_liver_grey * dr0 - dr0  # liver's level re the window top
    amp: np.ndarray = 10.0 ** ((image.astype(np.float32) / 255.0 * dr0 - dr0 - liver_db0) / 20.0)  # liver = 1
    amp[image <= 1] = 0.0  # below the twin's window: no echo known (the floor below fills it)
    if rng.random() < p.respeckle_p:
        smooth = cv2.GaussianBlur(amp, (0, 0), 1.2)
        s_lat = _u(rng, p.speckle_sigma_px)
        amp = smooth * _rayleigh_field(rng, (rows, cols), s_lat * float(rng.uniform(0.5, 1.0)), s_lat)
    blur = _u(rng, p.blur_sigma_px)
    if blur > 0.05:
        amp = cv2.GaussianBlur(amp, (0, 0), sigmaX=blur, sigmaY=max(blur / 3.0, 0.05))
    floor = 10.0 ** (_u(rng, p.floor_db) / 20.0)
    amp = np.sqrt(amp**2 + (floor * _rayleigh_field(rng, (rows, cols), 0.6, 1.0)) ** 2)
    ramp_db = _u(rng, p.depth_gain_db) * np.linspace(0.0, 1.0, rows, dtype=np.float32)[:, None]
    dr = _u(rng, p.dynamic_range_db)
    db = 20.0 * np.log10(np.maximum(amp, 1e-6)) + ramp_db + _u(rng, p.gain_db) + liver_db0 * dr / dr0
    grey = np.clip((db + dr) / dr, 0.0, 1.0) ** _u(rng, p.gamma) * 255.0
    grey = grey + rng.normal(0.0, _u(rng, p.noise_grey), grey.shape)
    out_mask = mask
    if rng.random() < p.fan_p:
        w = fan_weight((rows, cols), _u(rng, p.fan_radius_px), np.deg2rad(_u(rng, p.fan_half_angle_deg)), _u(rng, p.fan_edge_px))
        if rng.random() < p.contact_edge_p:  # one side of the face lifts: its rays fade out
            side = np.linspace(0.0, 1.0, cols, dtype=np.float32)[None, :]
            cut = float(rng.uniform(0.1, 0.35))
            fade = 1.0 / (1.0 + np.exp(-((side if rng.random() < 0.5 else 1.0 - side) - cut) / 0.03))
            w = w * fade
        grey = grey * w
        out_mask = mask & (w > 0.5)
    if fov is not None:
        grey = np.where(fov, grey, 0.0)
    return np.clip(grey, 0, 255).astype(np.uint8), out_mask
