"""Test doubles of the robot's outside dependencies: simple surfaces and a recording monitor."""

from __future__ import annotations

from typing import Any

import numpy as np

from liverfsm.drivers.base import RobotTick
from liverfsm.drivers.sim.robot import SimArm
from liverfsm.watchdog import Monitor, Trip


class Slab:
    """A flat block of tissue of height ``top_mm`` over |x|, |y| < half_mm; table elsewhere."""

    def __init__(self, top_mm: float = 100.0, half_mm: float = 1000.0, x0_mm: float = 0.0) -> None:
        self.top_mm, self.half_mm, self.x0_mm = top_mm, half_mm, x0_mm

    def surface_z_mm(self, x_mm: Any, y_mm: Any) -> Any:
        x = np.asarray(x_mm, dtype=float) - self.x0_mm
        y = np.asarray(y_mm, dtype=float)
        on = (np.abs(x) < self.half_mm) & (np.abs(y) < self.half_mm)
        return np.where(on, self.top_mm, np.nan)


class EllipticCylinder:
    """A body along x with an elliptic cross-section: half-width ``a_mm``, height ``b_mm``."""

    def __init__(self, a_mm: float = 130.0, b_mm: float = 170.0) -> None:
        self.a_mm, self.b_mm = a_mm, b_mm

    def surface_z_mm(self, x_mm: Any, y_mm: Any) -> Any:
        y = np.asarray(y_mm, dtype=float) + 0.0 * np.asarray(x_mm, dtype=float)
        u = 1.0 - (y / self.a_mm) ** 2
        return np.where(u > 0, self.b_mm * np.sqrt(np.clip(u, 0.0, None)), np.nan)


class ArmRecorder(Monitor):
    """Never trips; records the arm's true normal force and the tick time on every robot tick."""

    description = "test: records the true force"

    def __init__(self, arm: SimArm) -> None:
        super().__init__("recorder", Monitor.Params())
        self.arm = arm
        self.t_s: list[float] = []
        self.force_n: list[float] = []
        self.tcp_z: list[float] = []

    def check(self, sample: Any) -> Trip | None:
        if isinstance(sample, RobotTick):
            self.t_s.append(sample.t_s)
            self.force_n.append(self.arm.contact_force_n())
            self.tcp_z.append(float(sample.tcp_mm[2]))
        return None
