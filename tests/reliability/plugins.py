"""Plugins that misbehave on purpose, for the fault tests (``module:Class`` references)."""

from __future__ import annotations

from liverfsm.context import Context
from liverfsm.states.acquire import Acquire
from liverfsm.states.motion import rig_of


class ExplodingAcquire(Acquire):
    """Acquire's declarations, but it raises half a second into the sweep with the probe on the body."""

    def run(self, ctx: Context) -> str:
        rig_of(ctx).robot.settle(0.5)
        raise RuntimeError("injected plugin failure in Acquire")
