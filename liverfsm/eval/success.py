"""The success criterion of the paper's target-imaging experiment, and its curve over eps.

For scan range eps the Image state takes frames every 1 mm at r_x - eps, ..., r_x + eps. A
target is found when one image plane lies within 0.5 mm of the target's true plane and the
target is in the field of view. The evaluation images each target once, at r_x, and reads the
true distance d of that plane from the target (summary.json, from the probe's true pose): the
other frames would sit at whole millimetres from it, so some frame lies within 0.5 mm of the
target exactly when d <= eps + 0.5 (for eps on a 0.5 mm grid, where the frames are
symmetric about r_x). The arm's repeatability (0.1 mm on bench) is the only thing the
derivation drops; tests/eval checks it against a real eps = 3 mm sweep.
"""

from __future__ import annotations

import numpy as np

from liverfsm.drivers.sim.scores import FOUND_WITHIN_MM
EPS_CURVE_MM: tuple[float, ...] = tuple(float(e) for e in np.arange(0.0, 10.01, 0.5))
HEADLINE_EPS_MM: tuple[float, ...] = (1.0, 3.0, 5.0, 9.0)


def found_at(plane_distance_mm: float | None, inside: bool, eps_mm: float) -> bool:
    """Would frames every 1 mm over r_x +- eps (eps a multiple of 0.5 mm) have found the target?"""
    if plane_distance_mm is None or not np.isfinite(plane_distance_mm) or not inside:
        return False
    return bool(plane_distance_mm <= eps_mm + FOUND_WITHIN_MM + 1e-9)


def success_curve(distances: list[float | None], inside: list[bool], eps_values: tuple[float, ...] = EPS_CURVE_MM) -> list[float]:
    """Fraction of targets found at each eps (targets the run never reached count as missed)."""
    n = len(distances)
    if n == 0:
        return [float("nan")] * len(eps_values)
    return [sum(found_at(d, ok, e) for d, ok in zip(distances, inside)) / n for e in eps_values]
