"""Trapezoidal linear motion in Cartesian space, sampled at the control tick.

A UR ``moveL`` accelerates at a constant rate to the requested tool speed, cruises, and
decelerates to stop on the goal; short moves never reach the cruise speed (a triangular
profile). The sim robot and the fake UR controller both sample that profile once per control
tick, so a move takes the time it would take on the arm. Pure functions, no state.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from liverfsm.geometry import matrix_from_rotvec, rotvec_from_matrix

# A pure rotation is timed as if a point this far from the TCP moved at the requested speed,
# so an orientation-only move still takes a sensible, finite time.
ROTATION_LEVER_MM = 100.0


def trapezoid_duration_s(distance_mm: float, speed_mm_s: float, accel_mm_s2: float) -> float:
    """Time a trapezoidal (or triangular) profile needs to travel ``distance_mm`` from rest to rest."""
    _check_limits(speed_mm_s, accel_mm_s2)
    d = abs(float(distance_mm))
    if d == 0.0:
        return 0.0
    d_ramps = speed_mm_s * speed_mm_s / accel_mm_s2  # distance of both ramps at full speed
    if d >= d_ramps:
        return 2.0 * speed_mm_s / accel_mm_s2 + (d - d_ramps) / speed_mm_s
    return 2.0 * math.sqrt(d / accel_mm_s2)


def trapezoid_arc_mm(distance_mm: float, speed_mm_s: float, accel_mm_s2: float, dt_s: float) -> np.ndarray:
    """Path length travelled at each tick ``dt, 2 dt, ...`` of the profile; the last is exactly the distance.

    Vectorised so a 500 Hz move costs one NumPy call, not one Python step per tick. A
    distance of zero gives an empty array (nothing to do).
    """
    if dt_s <= 0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    d = abs(float(distance_mm))
    total = trapezoid_duration_s(d, speed_mm_s, accel_mm_s2)
    if total == 0.0:
        return np.zeros(0)
    n = max(1, math.ceil(total / dt_s - 1e-9))
    t = np.arange(1, n + 1, dtype=float) * dt_s
    v_peak = min(speed_mm_s, math.sqrt(d * accel_mm_s2))
    t_acc = v_peak / accel_mm_s2
    d_acc = 0.5 * accel_mm_s2 * t_acc * t_acc
    t_dec = total - t_acc
    s = np.where(
        t <= t_acc,
        0.5 * accel_mm_s2 * t * t,
        np.where(
            t <= t_dec,
            d_acc + v_peak * (t - t_acc),
            d - 0.5 * accel_mm_s2 * np.square(np.maximum(total - t, 0.0)),
        ),
    )
    s = np.clip(s, 0.0, d)
    s[-1] = d
    return s


def linear_path_length_mm(T_start: np.ndarray, T_goal: np.ndarray) -> float:
    """The length the profile is timed over: the TCP's straight-line distance, or the
    rotation at :data:`ROTATION_LEVER_MM` when the TCP does not translate."""
    d = float(np.linalg.norm(T_goal[:3, 3] - T_start[:3, 3]))
    if d > 1e-9:
        return d
    angle = float(np.linalg.norm(rotvec_from_matrix(T_start[:3, :3].T @ T_goal[:3, :3])))
    return angle * ROTATION_LEVER_MM


def linear_profile(
    T_start: np.ndarray,
    T_goal: np.ndarray,
    speed_mm_s: float,
    accel_mm_s2: float,
    dt_s: float,
) -> Iterator[np.ndarray]:
    """Yield the 4x4 TCP pose at each tick of a trapezoidal straight-line move.

    The position moves along the segment at the trapezoid's arc length; the rotation is
    slerped over the same fraction of the path (so a fixed orientation stays exactly fixed).
    The first yielded pose is one tick after the start, the last is exactly ``T_goal``; a move
    to the start pose yields nothing.
    """
    T_start = np.asarray(T_start, dtype=float)
    T_goal = np.asarray(T_goal, dtype=float)
    length = linear_path_length_mm(T_start, T_goal)
    arc = trapezoid_arc_mm(length, speed_mm_s, accel_mm_s2, dt_s)
    if arc.size == 0:
        return
    p0, p1 = T_start[:3, 3], T_goal[:3, 3]
    R0 = T_start[:3, :3]
    rv = rotvec_from_matrix(R0.T @ T_goal[:3, :3])
    rotates = float(np.linalg.norm(rv)) > 1e-12
    for k, s in enumerate(arc):
        f = s / length
        T = np.eye(4)
        if k == arc.size - 1:
            T[:] = T_goal
        else:
            T[:3, 3] = p0 + f * (p1 - p0)
            T[:3, :3] = R0 @ matrix_from_rotvec(f * rv) if rotates else R0
        yield T


def _check_limits(speed_mm_s: float, accel_mm_s2: float) -> None:
    if not (speed_mm_s > 0 and math.isfinite(speed_mm_s)):
        raise ValueError(f"speed must be positive and finite, got {speed_mm_s}")
    if not (accel_mm_s2 > 0 and math.isfinite(accel_mm_s2)):
        raise ValueError(f"acceleration must be positive and finite, got {accel_mm_s2}")
