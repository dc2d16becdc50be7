"""The sim backend's command-line options (``--seed``, ``--profile``, ``--fault``) and their model.

A light module (no numpy, no twin): ``liverfsm run`` declares these through the
``liverfsm.backend_options`` entry-point group before it knows which backend a mission uses,
without importing the twin. :class:`~liverfsm.drivers.sim.backend.SimBackend` names the same
class as its ``Options``.
"""

from __future__ import annotations

import argparse
from typing import Any

from pydantic import Field

from liverfsm.backend import BackendOptions
from liverfsm.drivers.sim.faults import parse_fault
from liverfsm.drivers.sim.profile_names import PROFILE_NAMES, ProfileName


class SimOptions(BackendOptions):
    """What the command line may change in a sim mission's ``drivers:`` settings."""

    seed: int | None = Field(None, description="overrides drivers.seed: the phantom, its placement, the tool errors, the noise")
    profile: ProfileName | None = Field(None, description="overrides drivers.profile")
    faults: list[str] = Field(default_factory=list, description="KIND@STATE faults added to drivers.faults")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seed", type=int, help="sim: phantom and placement seed")
        parser.add_argument("--profile", choices=PROFILE_NAMES, help="sim: difficulty profile")
        parser.add_argument("--fault", action="append", metavar="KIND@STATE", help="sim: inject a fault while STATE runs; repeatable")

    @classmethod
    def values_from(cls, args: argparse.Namespace) -> dict[str, Any]:
        given = {"seed": args.seed, "profile": args.profile, "faults": list(args.fault or [])}
        return {k: v for k, v in given.items() if v not in (None, [])}

    @classmethod
    def unusable(cls, values: dict[str, Any], backend: str) -> list[str]:
        """``--fault`` on a backend without fault injection would silently never fire (``--seed`` and
        ``--profile`` mean nothing there either, and are ignored)."""
        faults = values.get("faults") or []
        return [f"--fault #1: {faults[0]}: backend {backend!r} injects no faults (only the sim does)"] if faults else []

    def problems(self, states: list[str]) -> list[str]:
        """``--fault KIND@STATE`` naming a state the mission lacks would silently never fire."""
        out = []
        for n, text in enumerate(self.faults, start=1):  # a malformed one is reported when the backend opens
            _, at, rest = text.partition("@")
            state = rest.split("+", 1)[0].split("=", 1)[0].strip()
            if at and state != "*" and state not in states:
                out.append(f"--fault #{n}: {text}: state {state!r} is not in the mission (states: {', '.join(states)})")
        return out

    def settings_updates(self, settings_faults: list[Any]) -> dict[str, Any]:
        """These options as updates to the mission's sim settings."""
        updates: dict[str, Any] = {}
        if self.seed is not None:
            updates["seed"] = self.seed
        if self.profile is not None:
            updates["profile"] = self.profile
        if self.faults:
            updates["faults"] = [*settings_faults, *(parse_fault(f) for f in self.faults)]
        return updates
