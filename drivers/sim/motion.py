"""The phantom's motion on the table: a pose that is a function of the mission clock.

``T_table_from_phantom(t_s)`` is where the phantom lies at mission time ``t_s`` relative to
where it was placed: the composition of every slip that happened up to ``t_s``, then any
periodic terms (none in the current profiles; a ``patient`` profile adds respiration as a
:class:`MotionTerm`, issue #14 point 7). Nothing in the states knows about it: the twin's
drivers render at the pose of the moment and the evaluation's truth is taken there.

Slips (issue #14 point 4). A gel phantom rests on the table by friction. When the horizontal
force the probe puts on it exceeds static friction, ``mu_table * (m g + F_down)``, it slips:
a small random translation along the push and a small yaw. The latch re-arms once the push
has fallen below the threshold again (stick-slip). Sources of each magnitude: the fields'
descriptions and docs/evaluation-notes.md ("Physical error sources of the twin").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.geometry import make_T, rot_z

GRAVITY_M_S2 = 9.81
ZERDINE_DENSITY_G_CM3 = 1.03  # CIRS Zerdine hydrogel (CIRS 057A data sheet: tissue-mimicking, 1.03 g/cm^3)


class SlipParams(BaseModel):
    """Stick-slip of the phantom on the table; ``enabled=False`` keeps it where it was placed."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = Field(False, description="slip events on (off: the phantom never moves)")
    table_friction: float = Field(
        0.3,
        gt=0,
        description="static friction of the phantom's base on the table (plastic on laminate ~0.3-0.4, "
        "wet with spilled gel ~0.1; Gong 2006, Soft Matter 2:544, for hydrogel friction)",
    )
    mass_kg: float | None = Field(
        None, gt=0, description="phantom mass; None: its body volume at Zerdine's 1.03 g/cm^3"
    )
    translation_mm: float = Field(0.3, ge=0, description="std of one slip's travel along the push (issue: tenths of mm to mm)")
    yaw_deg: float = Field(0.1, ge=0, description="std of one slip's yaw about the table normal")


def friction_threshold_n(params: SlipParams, mass_kg: float, down_force_n: float) -> float:
    """Horizontal force at which the phantom starts to slide: mu (m g + F_down)."""
    return params.table_friction * (mass_kg * GRAVITY_M_S2 + max(down_force_n, 0.0))


class MotionTerm(Protocol):
    """A periodic or scripted motion of the phantom (e.g. respiration): a pose per mission time."""

    def T_table_from_phantom(self, t_s: float) -> np.ndarray: ...


@dataclass(frozen=True, slots=True)
class Slip:
    """One slip: at ``t_s`` the phantom moved by ``translation_mm`` (table frame, (x, y)) and ``yaw_rad``."""

    t_s: float
    translation_mm: tuple[float, float]
    yaw_rad: float
    about_mm: tuple[float, float] = (0.0, 0.0)

    def T(self) -> np.ndarray:
        """The slip as a table-frame transform: a yaw about ``about_mm`` (the contact), then the translation."""
        c = np.array([*self.about_mm, 0.0])
        R = rot_z(self.yaw_rad)
        return make_T(R, c - R @ c + np.array([*self.translation_mm, 0.0]))


@dataclass
class PhantomMotion:
    """T_table_from_phantom as a function of mission time; the slips are recorded as they happen.

    The table frame is the robot base here (the phantom's placement is ``T_base_from_placed``).
    """

    slips: list[Slip] = field(default_factory=list)
    terms: list[MotionTerm] = field(default_factory=list)
    version: int = 0  # bumped on every recorded slip (caches of the pose compare it)

    def T_table_from_phantom(self, t_s: float) -> np.ndarray:
        """Where the placed phantom lies at ``t_s``: slips up to then, then the motion terms."""
        T = np.eye(4)
        for s in self.slips:
            if s.t_s <= t_s:
                T = s.T() @ T
        for term in self.terms:
            T = term.T_table_from_phantom(t_s) @ T
        return T

    @property
    def is_static(self) -> bool:
        return not self.slips and not self.terms

    def record(self, slip: Slip) -> None:
        self.slips.append(slip)
        self.version += 1

    def to_json(self) -> list[dict[str, object]]:
        return [
            {"t_s": s.t_s, "translation_mm": list(s.translation_mm), "yaw_rad": s.yaw_rad, "about_mm": list(s.about_mm)}
            for s in self.slips
        ]

    def restore(self, slips: list[dict[str, Any]]) -> None:
        """Put back the slips of a checkpoint (a resumed run continues on the moved phantom).

        ValueError when an entry is not a slip: finite numbers, a travel under 50 mm.
        """
        parsed = []
        try:
            for s in slips:
                t = float(s["t_s"])
                tr = tuple(float(v) for v in s["translation_mm"])
                yaw = float(s["yaw_rad"])
                about = tuple(float(v) for v in s.get("about_mm", (0.0, 0.0)))
                values = (t, *tr, yaw, *about)
                if len(tr) != 2 or len(about) != 2 or not all(math.isfinite(v) for v in values) or math.hypot(*tr) > 50.0:
                    raise ValueError(s)
                parsed.append(Slip(t, tr, yaw, about))
        except (TypeError, KeyError, ValueError, AttributeError) as exc:
            raise ValueError(f"phantom_slips: not a list of slips ({str(exc)[:60]})") from None
        self.slips = parsed
        self.version += 1


class SlipDetector:
    """Watches the horizontal push of the probe on the phantom, tick by tick; draws the slips."""

    def __init__(self, params: SlipParams, mass_kg: float, motion: PhantomMotion, rng: np.random.Generator) -> None:
        self.params = params
        self.mass_kg = float(mass_kg)
        self.motion = motion
        self._rng = rng
        self._armed = True

    def step(self, t_s: float, push_xy_n: tuple[float, float], down_force_n: float, at_xy_mm: tuple[float, float]) -> Slip | None:
        """One tick: ``push_xy_n`` is the horizontal force ON the phantom (base frame). A slip or None."""
        if not self.params.enabled:
            return None
        fx, fy = push_xy_n
        f = math.hypot(fx, fy)
        if f <= friction_threshold_n(self.params, self.mass_kg, down_force_n):
            self._armed = True
            return None
        if not self._armed:
            return None
        self._armed = False
        travel = abs(float(self._rng.normal(0.0, self.params.translation_mm)))
        yaw = float(self._rng.normal(0.0, math.radians(self.params.yaw_deg)))
        slip = Slip(float(t_s), (travel * fx / f, travel * fy / f), yaw, (float(at_xy_mm[0]), float(at_xy_mm[1])))
        self.motion.record(slip)
        return slip
