"""What the fake UR controller moves: the arm it drives (:class:`ArmModel`), the motion sources
its control script starts (moveL's sampled profile, a brake, speedL, servoL) and a flat
surface to touch when no phantom is placed. Stepped once per controller tick (mm, s).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class ArmModel(Protocol):
    """What the fake needs of an arm: the twin's SimArm (TCP = calibrated probe tip, mm)."""

    protective_stop: bool
    protective_stop_detail: str

    def pose(self) -> np.ndarray: ...

    def set_pose(self, T_base_from_tcp: np.ndarray) -> None: ...

    def advance(self, dt_s: float) -> None: ...

    def wrench(self) -> np.ndarray:
        """(6,) raw force/torque on the tool in the base frame (N, N*mm)."""

    def unlock(self) -> None: ...

    def trigger_protective_stop(self, detail: str) -> None: ...

    def set_external_force(self, force_n: np.ndarray) -> None: ...

    def finish_move(self) -> None: ...



class Motion(Protocol):
    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        """Next commanded TCP pose and whether the motion has finished."""


class LinearMotion:
    def __init__(self, poses: list[np.ndarray]) -> None:
        self.poses = poses
        self.i = 0

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        if self.i >= len(self.poses):
            return T_now, True
        T = self.poses[self.i]
        self.i += 1
        return T, self.i >= len(self.poses)


class DecelMotion:
    """Brake along the current direction of travel at ``decel`` (stopl, protective stop)."""

    def __init__(self, v_mm_s: np.ndarray, decel_mm_s2: float) -> None:
        self.v = np.asarray(v_mm_s, dtype=float)[:3].copy()
        self.decel = max(decel_mm_s2, 1e-6)

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        speed = float(np.linalg.norm(self.v))
        if speed < 1e-9:
            return T_now, True
        new_speed = max(0.0, speed - self.decel * dt)
        v_avg = self.v * (0.5 * (speed + new_speed) / speed)
        self.v = self.v * (new_speed / speed)
        T = T_now.copy()
        T[:3, 3] += v_avg * dt
        return T, new_speed <= 0.0


class SpeedMotion:
    """speedl: ramp the tool velocity toward a target at an acceleration, until stopped."""

    def __init__(self, v_now: np.ndarray, target: np.ndarray, accel_mm_s2: float) -> None:
        self.v = np.asarray(v_now, dtype=float)[:3].copy()
        self.target = np.asarray(target, dtype=float)[:3].copy()
        self.accel = max(accel_mm_s2, 1e-6)

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        dv = self.target - self.v
        n = float(np.linalg.norm(dv))
        if n > self.accel * dt:
            dv *= self.accel * dt / n
        v_old = self.v.copy()
        self.v = self.v + dv
        T = T_now.copy()
        T[:3, 3] += 0.5 * (v_old + self.v) * dt
        return T, False


class ServoMotion:
    """servoL: track a streamed target pose (speed-limited; the client streams each tick)."""

    def __init__(self, target: np.ndarray, max_speed_mm_s: float) -> None:
        self.target = target
        self.max_step = max_speed_mm_s

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        d = self.target[:3, 3] - T_now[:3, 3]
        n = float(np.linalg.norm(d))
        T = self.target.copy()
        if n > self.max_step * dt:
            T[:3, 3] = T_now[:3, 3] + d * (self.max_step * dt / n)
        return T, False


class PlaneSurface:
    """A flat body top ``z = z_mm + slope_x * (x - x0_mm)``: the fake's surface when no phantom is placed.

    A slope makes a force hold meaningful: a position-only move along x would lose or gain
    depth, and so force, as the paper's bench did (21.6 N -> 14.6 N over a scan).
    """

    def __init__(self, z_mm: float, slope_x: float = 0.0, x0_mm: float = 0.0) -> None:
        self.z_mm = float(z_mm)
        self.slope_x = float(slope_x)
        self.x0_mm = float(x0_mm)

    def surface_z_mm(self, x_mm: float | np.ndarray, y_mm: float | np.ndarray) -> float | np.ndarray:
        z = self.z_mm + self.slope_x * (np.asarray(x_mm, dtype=float) - self.x0_mm)
        return z if np.ndim(z) else float(z)
