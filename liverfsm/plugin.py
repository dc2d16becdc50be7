"""State plugins and the registries that find them.

A state plugin is a class with a pydantic ``Params`` model, the outcomes it may return, the
context keys it reads and writes, and ``run(ctx) -> outcome``. Plugins are found three ways:
the engine's own built-ins, installed packages through an entry-point group, and
``module:Class`` references to a user's own module. The same registry mechanism finds
watchdog monitors, backends, mission inputs, run observers and CLI commands, so the engine imports nothing
from ``states/`` or ``drivers/``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

from pydantic import BaseModel, ConfigDict

if TYPE_CHECKING:
    from liverfsm.context import Context


class StateParams(BaseModel):
    """Base of every plugin's Params: unknown keys and NaN/inf are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)


class State(ABC):
    """A unit of mission work. Subclasses declare ``Params``, ``outcomes``, ``reads``, ``writes``.

    ``run`` must do its moving and sensing through the drivers on the context, so that a
    cancelled token stops it at its next driver call.
    """

    Params: ClassVar[type[BaseModel]] = StateParams
    outcomes: ClassVar[tuple[str, ...]] = ("done",)
    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[str, ...]] = ()
    description: ClassVar[str] = ""

    def __init__(self, name: str, params: BaseModel) -> None:
        self.name = name
        self.params = params

    @classmethod
    def preflight(cls, params: BaseModel, inputs: dict[str, Any]) -> list[str]:
        """Checks that need more than the Params model (files, inputs); messages, empty if fine."""
        return []

    @classmethod
    def min_timeout_s(cls, params: BaseModel) -> float:
        """The shortest timeout this state may run under as the safe state (a full retract)."""
        return 0.0

    @abstractmethod
    def run(self, ctx: "Context") -> str:
        """Do the work; return one of ``outcomes``."""


class Input(ABC):
    """A mission input (``inputs:`` section): validated and checked before the run, loaded at start."""

    Spec: ClassVar[type[BaseModel]]
    description: ClassVar[str] = ""

    @classmethod
    def preflight(cls, spec: BaseModel, base_dir: str) -> list[str]:
        """Problems with the input (missing files, empty labels); empty if fine."""
        return []

    @classmethod
    def cross_preflight(cls, spec: BaseModel, base_dir: str, others: dict[str, BaseModel]) -> list[str]:
        """Problems between this input and the mission's others (``others``: their specs by key)."""
        return []

    @classmethod
    @abstractmethod
    def load(cls, spec: BaseModel, base_dir: str, resources: Any, loaded: dict[str, Any]) -> Any:
        """The value put into the context under the input's name.

        ``loaded`` holds the inputs loaded before this one (mission order), for checks that
        span inputs (targets inside the CT). Raise ValueError for bad input: the run stops
        with exit status 2 before anything moves.
        """


T = TypeVar("T")

STATE_GROUP = "liverfsm.states"
MONITOR_GROUP = "liverfsm.watchdogs"
BACKEND_GROUP = "liverfsm.backends"
BACKEND_OPTIONS_GROUP = "liverfsm.backend_options"  # a backend's command-line options, keyed like BACKEND_GROUP
INPUT_GROUP = "liverfsm.inputs"
COMMAND_GROUP = "liverfsm.commands"
OBSERVER_GROUP = "liverfsm.observers"


class RegistryError(LookupError):
    """A name or ``module:Class`` reference that does not resolve."""


class Registry(Generic[T]):
    """Names -> classes from built-ins and an entry-point group, plus ``module:Class`` references."""

    def __init__(self, group: str, base: type | None = None, builtins: dict[str, str] | None = None) -> None:
        self.group = group
        self.base = base
        self._builtins = dict(builtins or {})
        self._loaded: dict[str, T] = {}

    def names(self) -> list[str]:
        found = set(self._builtins)
        found.update(ep.name for ep in importlib.metadata.entry_points(group=self.group))
        return sorted(found)

    def get(self, ref: str) -> T:
        if ref in self._loaded:
            return self._loaded[ref]
        target = self._resolve_target(ref)
        obj = _import_object(target, ref)
        if self.base is not None and not (isinstance(obj, type) and issubclass(obj, self.base)):
            raise RegistryError(f"{ref!r} is not a {self.base.__name__} subclass")
        self._loaded[ref] = obj
        return obj

    def _resolve_target(self, ref: str) -> str:
        if ":" in ref:
            return ref
        if ref in self._builtins:
            return self._builtins[ref]
        for ep in importlib.metadata.entry_points(group=self.group):
            if ep.name == ref:
                return ep.value
        known = ", ".join(self.names()) or "none"
        raise RegistryError(f"unknown {self.group.split('.')[-1][:-1]} {ref!r} (known: {known})")


def check_module_name(module_name: str) -> str | None:
    """Why ``module_name`` may not be imported from a mission (None: it may).

    A mission's ``module:Class`` is imported as an absolute, dotted module name of Python
    identifiers; ``__main__`` (a package's command line: ``venv.__main__`` would run venv) and
    relative or empty names are refused. The module still runs its top-level code when
    imported: name only modules you trust (docs/reliability.md).
    """
    if not module_name:
        return "the module name is empty"
    if module_name.startswith("."):
        return f"relative module name {module_name!r}; name the module absolutely"
    parts = module_name.split(".")
    if not all(p.isidentifier() for p in parts):
        return f"{module_name!r} is not a dotted module name"
    if "__main__" in parts:
        return f"{module_name!r}: a __main__ module runs a program when imported"
    return None


def _import_object(target: str, ref: str) -> Any:
    module_name, _, attr = target.partition(":")
    why = check_module_name(module_name.strip())
    if why is not None:
        raise RegistryError(f"cannot import {ref!r}: {why}")
    if attr and not all(part.isidentifier() and not part.startswith("_") for part in attr.split(".")):
        raise RegistryError(f"cannot import {ref!r}: {attr!r} is not a public dotted name")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise RegistryError(f"cannot import module {module_name!r} for {ref!r}: {' '.join(str(exc).split())[:200]}") from None
    obj: Any = module
    for part in attr.split(".") if attr else []:
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise RegistryError(f"module {module_name!r} has no {attr!r} (for {ref!r})") from None
    return obj


def state_registry() -> Registry[type[State]]:
    return Registry(STATE_GROUP, State, builtins={"wait": "liverfsm.builtin_states:Wait", "log": "liverfsm.builtin_states:Log"})


def monitor_registry() -> "Registry[Any]":
    from liverfsm.watchdog import Monitor

    return Registry(MONITOR_GROUP, Monitor)


def backend_registry() -> "Registry[Any]":
    from liverfsm.backend import Backend

    return Registry(BACKEND_GROUP, Backend, builtins={"none": "liverfsm.backend:NoBackend"})


def backend_options_registry() -> "Registry[Any]":
    """Each backend's options model (light modules: ``liverfsm run`` declares their flags at start)."""
    from liverfsm.backend import BackendOptions

    return Registry(BACKEND_OPTIONS_GROUP, BackendOptions)


def observer_registry() -> "Registry[Any]":
    from liverfsm.observe import Observer

    return Registry(OBSERVER_GROUP, Observer)


def input_registry() -> Registry[type[Input]]:
    return Registry(INPUT_GROUP, Input)


def command_entry_points() -> list[importlib.metadata.EntryPoint]:
    return list(importlib.metadata.entry_points(group=COMMAND_GROUP))
