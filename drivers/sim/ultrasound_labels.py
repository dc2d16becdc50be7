"""The labels an annotator could draw on a B-mode frame (acoustic shadows hide vessels)."""

from __future__ import annotations

import cv2
import numpy as np

from liverfsm.drivers.sim.phantom import Tissue
from liverfsm.fan import FanGeometry


def visible_labels(labels: np.ndarray, fan: FanGeometry | None = None, spacing_mm: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
    """A label frame as an annotator would draw it on the B-mode image.

    Beyond bone or air along a beam line (a rib's shadow, gas, a column off the body) no
    echo returns, so nobody could mark a vessel there: such pixels are relabelled as plain
    body tissue. Segmentation datasets and evaluations use these labels; the simulator's
    own label frames keep the anatomy. A linear probe's beam lines are the columns; a convex
    probe's (``fan``, frames of ``spacing_mm``) run radially, so its shadows fan out.
    """
    blocked = (labels == Tissue.BONE) | (labels == Tissue.AIR)
    if fan is None:
        shadow = np.cumsum(blocked, axis=0) > 0
    else:
        rows, cols = labels.shape
        s_row, s_col = spacing_mm
        y, z = fan.beam_yz(rows, cols, s_row)
        col = ((cols / 2.0 - 0.5) - y / s_col).astype(np.float32)
        row = (z / s_row - 0.5).astype(np.float32)
        beam = cv2.remap(blocked.astype(np.uint8), col, row, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        beam_shadow = (np.cumsum(beam, axis=0) > 0).astype(np.uint8)
        map_line, map_sample = fan.scan_conversion_maps((rows, cols), spacing_mm, cols, s_row)
        shadow = cv2.remap(beam_shadow, map_line, map_sample, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    out = labels.copy()
    out[shadow & (labels >= Tissue.IVC) & (labels <= Tissue.PORTAL)] = Tissue.BODY
    return out
