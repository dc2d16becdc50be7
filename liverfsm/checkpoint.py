"""A run's checkpoint: where a resumed run continues, and the context values it restores.

After every completed state (not an abort) the engine writes ``checkpoint/state.json`` (a
:class:`Checkpoint`) and the values the states made (:func:`liverfsm.context.save_values`),
all or nothing. :func:`read_checkpoint` takes one back only if it belongs to the mission
(:func:`mission_identity`) and holds only what the mission's states write.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from liverfsm.context import CheckpointError, load_values, save_values
from liverfsm.files import FileProblem, read_regular_text

if TYPE_CHECKING:
    from liverfsm.mission import LoadedMission

CHECKPOINT_DIR = "checkpoint"


class BadInput(Exception):
    """An input or checkpoint that failed to load (located as file:line); the run stops before anything moves."""


class Checkpoint(BaseModel):
    """checkpoint/state.json: where a resumed run continues, and the mission it belongs to."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mission: str = Field(max_length=200)
    mission_version: str = Field(max_length=200)
    mission_hash: str = Field(pattern=r"^[0-9a-f]{64}$", description="mission_identity() of the run that wrote it")
    completed: str = Field(max_length=200)
    outcome: str = Field(max_length=200)
    next_state: str = Field(max_length=200)
    t_s: float = Field(ge=0, le=1e7, description="mission clock (s); a run is hours, not centuries")
    snapshot: dict[str, Any] = {}


def mission_identity(mission: "LoadedMission") -> str:
    """What binds a checkpoint to its mission: name, version, drivers and inputs (sha256).

    States, routes and params are left out on purpose: a resume may fix a param or stop
    elsewhere (``--set``), and the evaluation resumes one prefix with several variants; it
    may not swap the mission, the rig or the patient's data under a checkpoint.
    """
    m = mission.model
    doc = {"name": m.mission.name, "version": str(m.mission.version), "drivers": m.drivers.model_dump(mode="json"), "inputs": m.inputs}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def write_checkpoint(folder: Path, mission: "LoadedMission", completed: str, outcome: str, nxt: str, t_s: float, snapshot: dict[str, Any], values: dict[str, Any]) -> None:
    """state.json and the states' values, all or nothing (the previous checkpoint stays on failure)."""
    m = mission.model
    point = Checkpoint(
        mission=m.mission.name,
        mission_version=str(m.mission.version),
        mission_hash=mission_identity(mission),
        completed=completed,
        outcome=outcome,
        next_state=nxt,
        t_s=t_s,
        snapshot=snapshot,
    )
    save_values(values, folder, also={"state.json": point.model_dump_json(indent=1)})


def read_checkpoint(
    folder: Path, mission: "LoadedMission", input_keys: set[str], check_next: bool, ignored: list[str]
) -> tuple[Checkpoint, dict[str, Any]]:
    """The checkpoint, refused (BadInput, exit 2) unless it is this mission's and holds only
    what this mission's states write, every model validated. ``check_next``: its next state must
    be one of the mission's (not when the resume names where to start). Keys that some other
    mission's state wrote (a variant's plugin) are not restored but listed in ``ignored``."""
    where = folder / "state.json"
    try:
        point = Checkpoint.model_validate_json(read_regular_text(where))
    except FileProblem as exc:
        raise BadInput(str(exc)) from None
    except ValidationError as exc:
        raise BadInput(f"{where}:1: {one_line(exc)[:300]}") from None
    m = mission.model
    mine = (m.mission.name, str(m.mission.version), mission_identity(mission))
    theirs = (point.mission, point.mission_version, point.mission_hash)
    if theirs != mine:
        what = "mission" if theirs[:2] != mine[:2] else "drivers or inputs"
        raise BadInput(
            f"{where}:1: checkpoint of mission {point.mission!r} version {point.mission_version!r} does not match "
            f"{m.mission.name!r} version {m.mission.version!r} (the {what} differ)"
        )
    if check_next and point.next_state not in mission.states:
        raise BadInput(f"{where}:1: state {point.next_state[:60]!r} is not in mission {m.mission.name!r}")
    writes = {k for rs in mission.states.values() if rs.plugin for k in rs.plugin.writes} - input_keys
    try:
        values = load_values(folder, allowed=writes, refused=input_keys, ignored=ignored)
    except (CheckpointError, FileProblem, ValidationError, ValueError, OSError, RuntimeError) as exc:
        text = one_line(exc)
        raise BadInput(text[:300] if text.startswith(str(folder)) else f"{folder / 'context.json'}:1: {text[:300]}") from None
    return point, values


def one_line(exc: BaseException) -> str:
    """A pydantic error (``--seed -1`` reaching the backend's settings) as one line, not a report."""
    if isinstance(exc, ValidationError):
        return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors())
    return " ".join(str(exc).split())
