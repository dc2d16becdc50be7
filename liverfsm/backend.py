"""Backends: what builds a run's drivers from the mission's ``drivers:`` settings.

The engine knows only this interface. A backend's ``open`` returns resources (the rig a
liver state uses, or a toy driver in the engine's tests) with a mission clock, a hook that
hears which state is running (the sim uses it to fire faults), and ``close``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock, WallClock
from liverfsm.watchdog import Watchdogs


class RunOptions(BaseModel):
    """Command-line options a backend may use (the sim-only ones are ignored elsewhere)."""

    model_config = ConfigDict(extra="forbid")

    seed: int | None = None
    profile: str | None = None
    faults: list[str] = Field(default_factory=list)
    run_dir: Path | None = None


class Resources:
    """What a backend hands the engine; subclass it or duck-type it."""

    clock: Clock

    def on_state(self, name: str) -> None:
        """Called as each state is entered."""

    def default_inputs(self) -> dict[str, Any]:
        """Input values a backend provides when the mission names none (the sim's phantom)."""
        return {}

    def snapshot(self) -> dict[str, Any]:
        """JSON-able state saved with each checkpoint (e.g. the robot's pose)."""
        return {}

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Restore a snapshot when a run resumes."""

    def settings_used(self) -> dict[str, Any]:
        """What summary.json (and ``liverfsm review``) records as this run's ``seed`` and
        ``profile``: the values the backend resolved, defaults included; empty if it has none."""
        return {}

    def close(self) -> None:
        """Release drivers; called once, also after an abort."""


class Backend(ABC):
    Settings: ClassVar[type[BaseModel]]
    description: ClassVar[str] = ""
    supports_faults: ClassVar[bool] = False  # whether ``--fault`` means anything to it

    @classmethod
    def preflight(cls, settings: BaseModel, states: set[str]) -> list[tuple[tuple[Any, ...], str]]:
        """Problems with valid settings in this mission ((path under ``drivers``, message)); empty if fine."""
        return []

    @classmethod
    @abstractmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        """Build the drivers; raise ValueError with a clear message for bad settings."""


class NoSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")


class NoResources(Resources):
    def __init__(self) -> None:
        self.clock = WallClock()


class NoBackend(Backend):
    """No drivers at all: for missions of pure computation and the engine demo."""

    Settings = NoSettings
    description = "no drivers; wall clock"

    @classmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        return NoResources()
