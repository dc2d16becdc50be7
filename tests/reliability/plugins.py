"""Plugins that misbehave on purpose, for the fault tests (``module:Class`` references)."""

from __future__ import annotations

import shutil

import numpy as np
from pydantic import Field

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.plugin import State, StateParams
from liverfsm.states.acquire import Acquire


class ExplodingAcquire(Acquire):
    """Acquire's declarations, but it raises half a second into the sweep with the probe on the body."""

    def run(self, ctx: Context) -> str:
        ctx.require(Rig).robot.settle(0.5)
        raise RuntimeError("injected plugin failure in Acquire")


class WriteArray(State):
    """Writes ``arr`` (a numpy array): guards comparing it must fail as guard errors."""

    outcomes = ("done",)
    writes = ("arr",)

    def run(self, ctx: Context) -> str:
        ctx.set("arr", np.arange(3.0))
        return "done"


class FillParams(StateParams):
    leave_bytes: int = Field(0, ge=0, description="free space to leave on the run directory's filesystem")


class FillDisk(State):
    """Fills the run directory's filesystem (as another process would), leaving ``leave_bytes`` free."""

    Params = FillParams
    outcomes = ("done",)

    def run(self, ctx: Context) -> str:
        run_dir = ctx.recorder.run_dir  # type: ignore[union-attr]
        free = shutil.disk_usage(run_dir).free
        with open(run_dir.parent / "junk.bin", "wb") as fh:
            try:
                chunk = b"\0" * 65536
                todo = max(free - self.params.leave_bytes, 0)  # type: ignore[attr-defined]
                while todo > 0:
                    todo -= fh.write(chunk[: min(len(chunk), todo)])
                    fh.flush()
            except OSError:
                pass
        return "done"
