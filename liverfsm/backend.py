"""Backends: what builds a run's drivers from the mission's ``drivers:`` settings.

The engine knows only this interface. A backend's ``open`` returns resources (the rig a
liver state uses, or a toy driver in the engine's tests) with a mission clock, a hook that
hears which state is running (the sim uses it to fire faults), and ``close``.

A backend owns its command-line options: its ``Options`` model (a :class:`BackendOptions`)
declares the flags (the sim's ``--seed``, ``--profile``, ``--fault``), reads them back and
checks them against the mission. ``liverfsm run`` finds the option models through the
``liverfsm.backend_options`` entry-point group (keyed like ``liverfsm.backends``), so it can
declare the flags without importing any backend's drivers; :class:`RunOptions` carries the
values a user gave, opaque to the core, to the backend's ``open``.
"""

from __future__ import annotations

import argparse
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, Callable, ClassVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock, WallClock
from liverfsm.watchdog import Watchdogs


class BackendOptions(BaseModel):
    """A backend's command-line options: none here; a backend subclasses it and names it ``Options``."""

    model_config = ConfigDict(extra="forbid")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """Declare this backend's flags on ``liverfsm run``'s parser."""

    @classmethod
    def values_from(cls, args: argparse.Namespace) -> dict[str, Any]:
        """The values of this backend's flags that the user gave (none given: empty)."""
        return {}

    @classmethod
    def unusable(cls, values: dict[str, Any], backend: str) -> list[str]:
        """Problem lines for these values given to a mission of another ``backend`` (ignored if none)."""
        return []

    def problems(self, states: list[str]) -> list[str]:
        """Problem lines for these options with a mission of these states (empty if fine)."""
        return []


class RunOptions(BaseModel):
    """How ``liverfsm run`` (or the evaluation) starts a run: the backend's options, the run folder."""

    model_config = ConfigDict(extra="forbid")

    backend: dict[str, Any] = Field(default_factory=dict, description="the backend's options as given (its Options model's fields)")
    run_dir: Path | None = None

    @model_validator(mode="before")
    @classmethod
    def _sim_fields_of_older_run_files(cls, data: Any) -> Any:
        """run.json written before the backends owned their options had seed/profile/faults at the top."""
        if isinstance(data, dict) and {"seed", "profile", "faults"} & set(data):
            data = dict(data)
            old = {k: data.pop(k) for k in ("seed", "profile", "faults") if k in data}
            data["backend"] = {**{k: v for k, v in old.items() if v not in (None, [])}, **data.get("backend", {})}
        return data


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

    def tap_frames(self, listener: Callable[[Any], None]) -> None:
        """Hand every probe frame to ``listener`` too (the run's observers); nothing without a probe."""

    def close(self) -> None:
        """Release drivers; called once, also after an abort."""


class Backend(ABC):
    Settings: ClassVar[type[BaseModel]]
    Options: ClassVar[type[BackendOptions]] = BackendOptions
    description: ClassVar[str] = ""

    @classmethod
    def options(cls, run: RunOptions) -> BackendOptions:
        """This backend's options from a run's (ValueError naming the bad one)."""
        return cls.Options.model_validate(run.backend)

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
