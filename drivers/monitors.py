"""Watchdog monitors on the drivers' samples: force, workspace, probe frame stall, black frames.

The engine knows no sample types (see :mod:`liverfsm.watchdog`); these monitors do. Each
looks at the samples it understands, ignores the rest, and is cheap enough to run at 500 Hz:
plain float arithmetic, no allocation unless it trips. The lead registers them under the
names ``force_limit``, ``workspace``, ``frame_stall`` and ``black_frames``.
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import Field, model_validator

from liverfsm.drivers.base import FORCE_NORM_N, ProbeTick, RobotTick
from liverfsm.drivers.safety import MAX_CONTACT_FORCE_N, workspace_problems
from liverfsm.watchdog import Monitor, MonitorParams, Trip


class ForceLimitParams(MonitorParams):
    max_force_n: float = Field(
        MAX_CONTACT_FORCE_N, gt=0, le=MAX_CONTACT_FORCE_N, description="largest zeroed contact force norm allowed (N; safety cap 45)"
    )


class ForceLimit(Monitor[ForceLimitParams]):
    """Trips when the zeroed contact force norm exceeds a limit on any control tick."""

    description = "contact force norm above max_force_n on any robot control tick"

    def __init__(self, name: str, params: ForceLimitParams) -> None:
        super().__init__(name, params)
        self._limit = float(params.max_force_n)

    def limits(self) -> dict[str, float]:
        return {FORCE_NORM_N: self._limit}

    def check(self, sample: Any) -> Trip | None:
        if type(sample) is not RobotTick:
            return None
        f0, f1, f2 = sample.force_n.tolist()
        norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if norm <= self._limit:
            return None
        return Trip(
            monitor=self.name,
            value=norm,
            limit=self._limit,
            t_s=sample.t_s,
            detail=f"{self.name}: contact force {norm:.1f} N > {self._limit:g} N",
        )


class WorkspaceBoxParams(MonitorParams):
    min_mm: tuple[float, float, float] = Field((150.0, -450.0, 0.0), description="lower corner, base frame (mm)")
    max_mm: tuple[float, float, float] = Field((850.0, 450.0, 900.0), description="upper corner, base frame (mm)")

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceBoxParams:
        if any(lo >= hi for lo, hi in zip(self.min_mm, self.max_mm)):
            raise ValueError(f"workspace min_mm {self.min_mm} must be below max_mm {self.max_mm} on every axis")
        problems = workspace_problems(self.min_mm, self.max_mm)
        if problems:
            raise ValueError("; ".join(problems))
        return self


class WorkspaceBox(Monitor[WorkspaceBoxParams]):
    """Trips when the TCP leaves a box in the base frame (a wrong transform must not drive the arm away)."""

    description = "TCP outside the box [min_mm, max_mm] in the base frame"

    def __init__(self, name: str, params: WorkspaceBoxParams) -> None:
        super().__init__(name, params)
        self._lo = tuple(float(v) for v in params.min_mm)
        self._hi = tuple(float(v) for v in params.max_mm)

    def check(self, sample: Any) -> Trip | None:
        if type(sample) is not RobotTick:
            return None
        p = sample.tcp_mm.tolist()
        lo, hi = self._lo, self._hi
        for i in range(3):
            if p[i] < lo[i] or p[i] > hi[i]:
                axis = "xyz"[i]
                limit = lo[i] if p[i] < lo[i] else hi[i]
                return Trip(
                    monitor=self.name,
                    value=p[i],
                    limit=limit,
                    t_s=sample.t_s,
                    detail=f"{self.name}: TCP {axis} = {p[i]:.1f} mm outside [{lo[i]:g}, {hi[i]:g}] mm",
                )
        return None


class FrameStallParams(MonitorParams):
    max_age_s: float = Field(1.0, gt=0, description="longest time without a new probe frame (s)")


class FrameStall(Monitor[FrameStallParams]):
    """Trips when the probe's newest frame is older than ``max_age_s`` (a frozen or lost feed)."""

    description = "no new probe frame for more than max_age_s seconds"

    def check(self, sample: Any) -> Trip | None:
        if type(sample) is not ProbeTick:
            return None
        age = sample.t_s - sample.frame_t_s
        limit = self.params.max_age_s
        if age <= limit:
            return None
        return Trip(
            monitor=self.name,
            value=age,
            limit=limit,
            t_s=sample.t_s,
            detail=f"{self.name}: newest probe frame is {age:.2f} s old (> {limit:g} s)",
        )


class BlackFramesParams(MonitorParams):
    min_mean_intensity: float = Field(3.0, ge=0, le=255, description="a frame darker than this is black")
    frames: int = Field(10, ge=1, description="consecutive black frames that trip")


class BlackFrames(Monitor[BlackFramesParams]):
    """Trips after ``frames`` consecutive frames darker than ``min_mean_intensity`` (a dead feed).

    One dark frame is normal (the probe lifted off the body for a moment); a run of them
    means the feed is dead or the probe lost contact for good. The same frame delivered twice
    (equal capture times) counts once.
    """

    description = "frames consecutive probe frames with mean intensity below min_mean_intensity"

    def __init__(self, name: str, params: BlackFramesParams) -> None:
        super().__init__(name, params)
        self._run = 0
        self._last_frame_t: float | None = None

    def check(self, sample: Any) -> Trip | None:
        if type(sample) is not ProbeTick:
            return None
        if sample.frame_t_s == self._last_frame_t:
            return None
        self._last_frame_t = sample.frame_t_s
        if sample.mean_intensity >= self.params.min_mean_intensity:
            self._run = 0
            return None
        self._run += 1
        if self._run < self.params.frames:
            return None
        return Trip(
            monitor=self.name,
            value=float(self._run),
            limit=float(self.params.frames),
            t_s=sample.t_s,
            detail=(
                f"{self.name}: {self._run} consecutive probe frames with mean intensity "
                f"{sample.mean_intensity:.1f} < {self.params.min_mean_intensity:g}"
            ),
        )
