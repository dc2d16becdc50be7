"""The mission file: pydantic models, loading with file:line errors, and the checks that run
before anything moves.

A mission names its drivers (a backend and its settings), its inputs, its watchdogs, an
initial state, a safe state, and its states: each a plugin with params, an outcome -> next
state map, an optional guard, retry policy, timeout and operator approval, or a terminal.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from liverfsm.backend import Backend, NoSettings
from liverfsm.guard import Guard, GuardError
from liverfsm.plugin import (
    Input,
    Registry,
    RegistryError,
    State,
    backend_registry,
    input_registry,
    monitor_registry,
    state_registry,
)
from liverfsm.routes import GUARD_FAILED, TIMEOUT, Route, routes, successors
from liverfsm.yamlsource import Document, Problem, SourceError, apply_overrides, dotted, load_document

NAME_PATTERN = r"^[A-Za-z][A-Za-z0-9_]*$"
# Mappings a --set may create when the file leaves them out.
OPTIONAL_SECTIONS = frozenset({"params", "on", "retry", "drivers", "inputs"})


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class MissionInfo(Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="used in the run directory's name")
    version: str | int = 1
    description: str = ""


class DriversSpec(BaseModel):
    """``backend`` picks the driver set; every other key is that backend's settings."""

    model_config = ConfigDict(extra="allow")
    backend: str = Field("none", description="sim | hardware | none | module:Class")


class WatchdogSpec(Strict):
    monitor: str = Field(description="monitor name (entry point liverfsm.watchdogs) or module:Class")
    name: str | None = Field(None, description="label in events and the recording; defaults to monitor")
    params: dict[str, Any] = Field(default_factory=dict)


class RetrySpec(Strict):
    max: int = Field(0, ge=0, le=100, description="extra attempts after the first")
    on: list[str] = Field(default_factory=list, description="outcomes (and 'timeout', 'guard_failed') that retry")
    backoff_s: float = Field(0.0, ge=0, le=3600, description="wait before the first retry (mission clock)")
    backoff_factor: float = Field(1.0, ge=1, le=10, description="each further wait is this much longer")
    exhausted: str | None = Field(
        None, description="where to go when retries run out (default: the outcome's own 'on' route, else the safe state)"
    )

    def delay_s(self, retry_number: int) -> float:
        """Wait before retry ``retry_number`` (1-based)."""
        return self.backoff_s * self.backoff_factor ** (retry_number - 1)


class StateSpec(Strict):
    plugin: str | None = Field(None, description="plugin name or module:Class; absent for terminals")
    params: dict[str, Any] = Field(default_factory=dict)
    on: dict[str, str] = Field(default_factory=dict, description="outcome -> next state")
    guard: str | None = Field(None, description="post-condition; false turns the outcome into 'guard_failed'")
    retry: RetrySpec | None = None
    timeout_s: float | None = Field(None, gt=0, le=86400)
    approve: bool = Field(False, description="wait for the operator before entering (supervised autonomy)")
    terminal: Literal["success", "failure"] | None = None
    description: str = ""


class Mission(Strict):
    mission: MissionInfo
    drivers: DriversSpec = Field(default_factory=DriversSpec)
    inputs: dict[str, Any] = Field(default_factory=dict)
    watchdogs: list[WatchdogSpec] = Field(default_factory=list)
    initial: str
    safe_state: str
    safe_timeout_s: float = Field(60.0, gt=0, le=3600, description="the safe state's timeout if it sets none")
    states: dict[str, StateSpec]

    @field_validator("states")
    @classmethod
    def _names(cls, states: dict[str, StateSpec]) -> dict[str, StateSpec]:
        import re

        for name in states:
            if not re.match(NAME_PATTERN, name):
                raise ValueError(f"state name {name!r} must match {NAME_PATTERN}")
        if not states:
            raise ValueError("a mission needs at least one state")
        return states


@dataclass
class ResolvedState:
    """A state with its plugin class and validated params (terminals have neither)."""

    name: str
    spec: StateSpec
    plugin: type[State] | None = None
    params: BaseModel | None = None
    guard: Guard | None = None


@dataclass
class LoadedMission:
    """A mission that passed every check, ready for the engine."""

    document: Document
    model: Mission
    states: dict[str, ResolvedState]
    backend: Any
    backend_settings: BaseModel
    monitors: list[tuple[str, Any, BaseModel]]
    inputs: dict[str, tuple[type[Input], BaseModel]]
    base_dir: str = "."

    @property
    def name(self) -> str:
        return self.model.mission.name

    def routes(self) -> list[Route]:
        """The mission's routing table (:func:`liverfsm.routes.routes`)."""
        return routes(self.model)


def _pydantic_message(err: Mapping[str, Any]) -> str:
    msg = str(err.get("msg", "invalid"))
    kind = err.get("type", "")
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "required key is missing"
    for prefix, repl in (("Input should be", "must be"), ("Value error, ", ""), ("Assertion failed, ", "")):
        if msg.startswith(prefix):
            msg = repl + msg[len(prefix):]
    return msg[0].lower() + msg[1:] if msg else msg


def _validation_problems(doc: Document, exc: ValidationError, prefix: tuple[Any, ...]) -> list[Problem]:
    problems = []
    for err in exc.errors():
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith(("function-", "json-"))))
        problems.append(doc.problem((*prefix, *loc), _pydantic_message(err)))
    return problems


def load_mission(
    path: str | Path,
    overrides: list[str] | None = None,
    backend_override: str | None = None,
) -> LoadedMission:
    """Read, override and check a mission; raise SourceError with every problem found."""
    doc = load_document(path)
    if overrides:
        apply_overrides(doc, overrides, creatable=OPTIONAL_SECTIONS)
    if backend_override is not None and isinstance(doc.data, dict):
        drivers = doc.data.setdefault("drivers", {})
        if isinstance(drivers, dict):
            drivers["backend"] = backend_override
            doc.overrides[("drivers", "backend")] = f"--backend {backend_override}"
    return check_document(doc, base_dir=str(Path(path).resolve().parent))


def check_document(doc: Document, base_dir: str = ".") -> LoadedMission:
    if not isinstance(doc.data, dict):
        raise SourceError([Problem(f"{doc.file}:1", "", "a mission file must be a mapping at the top level")])
    try:
        model = Mission.model_validate(doc.data)
    except ValidationError as exc:
        raise SourceError(_validation_problems(doc, exc, ())) from None
    return _check_semantics(doc, model, base_dir)


def _check_semantics(doc: Document, model: Mission, base_dir: str) -> LoadedMission:
    problems: list[Problem] = []
    names = set(model.states)
    if model.initial not in names:
        problems.append(doc.problem(("initial",), f"state {model.initial!r} is not defined"))
    if model.safe_state not in names:
        problems.append(doc.problem(("safe_state",), f"state {model.safe_state!r} is not defined"))
    registry = state_registry(base_dir)
    states = {name: _check_state(doc, model, ResolvedState(name, spec), registry, problems) for name, spec in model.states.items()}
    if not any(s.terminal == "success" for s in model.states.values()):
        problems.append(doc.problem(("states",), "no state is 'terminal: success'"))
    safe = model.states.get(model.safe_state)
    if safe is not None and safe.terminal is not None:
        problems.append(doc.problem(("safe_state",), "the safe state must be a plugin state (it retracts), not a terminal"))
    if safe is not None and safe.approve:
        problems.append(doc.problem(("states", model.safe_state, "approve"), "the safe state never waits for approval"))

    backend, backend_settings = _check_backend(doc, model, problems, base_dir)
    if backend is not None:
        problems.extend(_check_requires(doc, model, states, backend))
    monitors = _check_monitors(doc, model, problems, base_dir)
    inputs = _check_inputs(doc, model, base_dir, problems)

    if not problems:
        table = routes(model)
        problems.extend(_check_reachability(doc, model, table))
        problems.extend(_check_reads(doc, model, table, states, set(inputs)))
    if problems:
        raise SourceError(problems)
    return LoadedMission(doc, model, states, backend, backend_settings, monitors, inputs, base_dir)


def _check_state(doc: Document, model: Mission, rs: ResolvedState, registry: Registry[type[State]], problems: list[Problem]) -> ResolvedState:
    """One state's checks: its routes, plugin, params, guard, outcomes and retry (adds to ``problems``)."""
    name, spec, where = rs.name, rs.spec, ("states", rs.name)
    if spec.terminal is not None:
        for key in ("plugin", "on", "retry", "guard", "timeout_s"):
            if getattr(spec, key):
                problems.append(doc.problem((*where, key), f"a terminal state takes no {key!r}"))
        if spec.params:
            problems.append(doc.problem((*where, "params"), "a terminal state takes no params"))
        return rs
    _check_destinations(doc, model, name, spec, problems)
    if spec.plugin is None:
        problems.append(doc.problem(where, "needs a 'plugin' (or 'terminal: success|failure')"))
        return rs
    try:
        rs.plugin = registry.get(spec.plugin)
    except RegistryError as exc:
        problems.append(doc.problem((*where, "plugin"), str(exc)))
        return rs
    try:
        rs.params = rs.plugin.Params.model_validate(spec.params)
    except ValidationError as exc:
        problems.extend(_validation_problems(doc, exc, (*where, "params")))
    if spec.guard is not None:
        try:
            rs.guard = Guard.parse(spec.guard)
        except GuardError as exc:
            problems.append(doc.problem((*where, "guard"), f"bad guard: {exc}"))
    _check_outcomes(doc, model, rs, problems)
    if rs.params is not None:
        for message in rs.plugin.preflight(rs.params, model.inputs):
            problems.append(doc.problem((*where, "params"), message))
        if name == model.safe_state:
            _check_safe_timeout(doc, model, rs, problems)
    return rs


def _check_destinations(doc: Document, model: Mission, name: str, spec: StateSpec, problems: list[Problem]) -> None:
    """Each ``on`` route names a state; the safe state routes only to terminals."""
    for outcome, dest in spec.on.items():
        where = ("states", name, "on", outcome)
        if dest not in model.states:
            problems.append(doc.problem(where, f"transition to undefined state {dest!r}"))
        if name == model.safe_state and dest == name:
            problems.append(doc.problem(where, "the safe state cannot re-enter itself"))
        elif name == model.safe_state and dest in model.states and model.states[dest].terminal is None:
            problems.append(doc.problem(where, f"the safe state must end the run: {dest!r} is not a terminal (route it to a terminal state)"))


def _check_outcomes(doc: Document, model: Mission, rs: ResolvedState, problems: list[Problem]) -> None:
    """Every outcome the state can produce is routed or retried, and every one it names exists."""
    assert rs.plugin is not None
    name, spec, where = rs.name, rs.spec, ("states", rs.name)
    declared = set(rs.plugin.outcomes)
    extra = {GUARD_FAILED} if spec.guard else set()
    allowed = declared | extra | {TIMEOUT}
    for outcome in spec.on:
        if outcome not in allowed:
            problems.append(
                doc.problem((*where, "on", outcome), f"plugin {spec.plugin!r} has no outcome {outcome!r} (it declares {', '.join(sorted(declared))})")
            )
    retry_on = set(spec.retry.on) if spec.retry else set()
    for i, outcome in enumerate(spec.retry.on if spec.retry else []):
        if outcome not in allowed:
            problems.append(doc.problem((*where, "retry", "on", i), f"plugin {spec.plugin!r} has no outcome {outcome!r}"))
    if spec.retry and spec.retry.exhausted is not None and spec.retry.exhausted not in model.states:
        problems.append(doc.problem((*where, "retry", "exhausted"), f"undefined state {spec.retry.exhausted!r}"))
    if spec.retry and name == model.safe_state and spec.retry.max > 0:
        problems.append(doc.problem((*where, "retry"), "the safe state cannot retry itself"))
    for outcome in sorted((declared | extra) - set(spec.on) - retry_on):
        problems.append(doc.problem((*where, "on"), f"outcome {outcome!r} is not mapped to a next state"))
    for outcome in sorted(retry_on - set(spec.on)):
        if spec.retry and spec.retry.max == 0:
            problems.append(doc.problem((*where, "retry", "max"), f"outcome {outcome!r} only retries but max is 0"))


def _check_safe_timeout(doc: Document, model: Mission, rs: ResolvedState, problems: list[Problem]) -> None:
    """The safe state's timeout leaves its plugin the time of a full retract."""
    assert rs.plugin is not None and rs.params is not None
    spec = rs.spec
    floor_s = rs.plugin.min_timeout_s(rs.params)
    timeout_s = spec.timeout_s or model.safe_timeout_s
    if timeout_s < floor_s:
        key = ("states", rs.name, "timeout_s") if spec.timeout_s else ("safe_timeout_s",)
        problems.append(
            doc.problem(key, f"the safe state's timeout {timeout_s:g} s is below {floor_s:.3g} s, the time {spec.plugin!r} needs for a full retract")
        )


def _check_backend(doc: Document, model: Mission, problems: list[Problem], base_dir: str) -> tuple[Any, BaseModel]:
    name = model.drivers.backend
    settings_raw = {k: v for k, v in (model.drivers.model_extra or {}).items()}
    try:
        backend = backend_registry(base_dir).get(name)
    except RegistryError as exc:
        problems.append(doc.problem(("drivers", "backend"), str(exc)))
        return None, NoSettings()
    try:
        settings = backend.Settings.model_validate(settings_raw)
    except ValidationError as exc:
        problems.extend(_validation_problems(doc, exc, ("drivers",)))
        return backend, NoSettings()
    for path, message in backend.preflight(settings, set(model.states)):
        problems.append(doc.problem(("drivers", *path), message))
    return backend, settings


def _check_requires(doc: Document, model: Mission, states: dict[str, ResolvedState], backend: type[Backend]) -> list[Problem]:
    """Each plugin's ``requires`` against what the backend provides (a rig state under ``backend: none``)."""
    out = []
    for name, rs in states.items():
        for need in rs.plugin.requires if rs.plugin is not None else ():
            if need not in backend.provides:
                provided = ", ".join(backend.provides) or "nothing"
                out.append(
                    doc.problem(
                        ("states", name, "plugin"),
                        f"plugin {rs.spec.plugin!r} requires a {need!r}, which backend {model.drivers.backend!r} does not provide (it provides {provided})",
                    )
                )
    return out


def _check_monitors(doc: Document, model: Mission, problems: list[Problem], base_dir: str) -> list[tuple[str, Any, BaseModel]]:
    registry = monitor_registry(base_dir)
    out = []
    seen: set[str] = set()
    for i, spec in enumerate(model.watchdogs):
        where = ("watchdogs", i)
        try:
            cls = registry.get(spec.monitor)
        except RegistryError as exc:
            problems.append(doc.problem((*where, "monitor"), str(exc)))
            continue
        try:
            params = cls.Params.model_validate(spec.params)
        except ValidationError as exc:
            problems.extend(_validation_problems(doc, exc, (*where, "params")))
            continue
        label = spec.name or spec.monitor
        if label in seen:
            problems.append(doc.problem((*where, "name"), f"two watchdogs are called {label!r}"))
        seen.add(label)
        out.append((label, cls, params))
    return out


def _check_inputs(doc: Document, model: Mission, base_dir: str, problems: list[Problem]) -> dict[str, tuple[type[Input], BaseModel]]:
    registry = input_registry()
    out: dict[str, tuple[type[Input], BaseModel]] = {}
    for key, raw in model.inputs.items():
        where = ("inputs", key)
        try:
            cls = registry.get(key)
        except RegistryError as exc:
            problems.append(doc.problem(where, str(exc)))
            continue
        try:
            spec = cls.Spec.model_validate(raw)
        except ValidationError as exc:
            problems.extend(_validation_problems(doc, exc, where))
            continue
        messages = cls.preflight(spec, base_dir)
        for message in messages:
            problems.append(doc.problem(where, message))
        out[key] = (cls, spec)
    clean = {k: v for k, v in out.items() if not any(p.path == dotted(("inputs", k)) for p in problems)}
    for key, (cls, spec) in clean.items():
        for message in cls.cross_preflight(spec, base_dir, {k: s for k, (_, s) in clean.items() if k != key}):
            problems.append(doc.problem(("inputs", key), message))
    return out


def _check_reachability(doc: Document, model: Mission, table: list[Route]) -> list[Problem]:
    nexts = successors(table)
    seen = {model.initial}
    queue = deque([model.initial])
    while queue:
        for nxt in nexts[queue.popleft()]:
            if nxt not in seen:
                seen.add(nxt)
                queue.append(nxt)
    return [doc.problem(("states", n), f"state {n!r} is unreachable from {model.initial!r}") for n in model.states if n not in seen]


def _check_reads(doc: Document, model: Mission, table: list[Route], states: dict[str, ResolvedState], inputs: set[str]) -> list[Problem]:
    """A state may read only keys that some state before it (or an input) can have written."""
    problems: list[Problem] = []
    nexts = successors(table)
    # keys possibly written on some path from the initial state into each state
    written: dict[str, set[str]] = {n: set() for n in model.states}
    written_at_entry = {model.initial: set(inputs)}
    queue = deque([model.initial])
    while queue:
        name = queue.popleft()
        entry = written_at_entry[name]
        rs = states[name]
        out = entry | (set(rs.plugin.writes) if rs.plugin else set())
        written[name] = out
        for nxt in nexts[name]:
            before = written_at_entry.get(nxt)
            after = out | before if before is not None else set(out)
            if before is None or after != before:
                written_at_entry[nxt] = after
                queue.append(nxt)
    for name, rs in states.items():
        if rs.plugin is None:
            continue
        available = written_at_entry.get(name, set(inputs))
        wanted = [(k, ("states", name, "plugin")) for k in rs.plugin.reads]
        if rs.guard is not None:
            written_by_self = available | set(rs.plugin.writes)
            wanted += [(k, ("states", name, "guard")) for k in rs.guard.keys() if k not in written_by_self]
        for key, where in wanted:
            if key not in available:
                problems.append(doc.problem(where, f"reads context key {key!r} that no earlier state or input writes"))
    return problems
