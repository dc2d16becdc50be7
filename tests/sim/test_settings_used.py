"""The seed and profile a sim run records in summary.json: the ones the twin was built with."""

from __future__ import annotations

from liverfsm.backend import RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.drivers.sim.backend import SimBackend, SimSettings
from liverfsm.watchdog import Watchdogs

from .test_backend import COARSE


def test_settings_used_are_the_defaults_or_the_command_lines() -> None:
    for options, expected in ((RunOptions(), {"seed": 0, "profile": "bench"}), (RunOptions(seed=5, profile="hard"), {"seed": 5, "profile": "hard"})):
        scope = CancelScope()
        rig = SimBackend.open(SimSettings(phantom=COARSE), options, scope, Watchdogs([], scope))
        try:
            assert rig.settings_used() == expected
        finally:
            rig.close()
