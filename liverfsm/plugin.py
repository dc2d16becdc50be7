"""State plugins and the registries that find them.

A state plugin is a class generic in its pydantic params model (``class Hover(State[HoverParams])``
types ``self.params`` as ``HoverParams`` and sets ``Params``), with the outcomes it may return,
the context keys it reads and writes, the resources it requires of the backend, and
``run(ctx) -> outcome``. Plugins are found three ways: the engine's own built-ins, installed
packages through an entry-point group, and ``module:Class`` references to a user's own module
(importable, or a file or package in the mission file's folder). The same registry mechanism
finds watchdog monitors, backends, mission inputs, run observers and CLI commands, so the engine
imports nothing from ``states/`` or ``drivers/``. docs/writing-a-state.md shows a whole plugin.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
import typing
from abc import ABC, abstractmethod
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

from pydantic import BaseModel, ConfigDict

if TYPE_CHECKING:
    from liverfsm.backend import Backend
    from liverfsm.context import Context
    from liverfsm.watchdog import Monitor


class StateParams(BaseModel):
    """Base of every plugin's Params: unknown keys and NaN/inf are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)


P = TypeVar("P", bound=BaseModel)


def params_model_of(cls: type, generic_base: type) -> type[BaseModel] | None:
    """The params model ``cls`` names in its own header (``class X(generic_base[XParams])``), if any."""
    for base in cls.__dict__.get("__orig_bases__", ()):
        origin = typing.get_origin(base)
        if isinstance(origin, type) and issubclass(origin, generic_base):
            args = typing.get_args(base)
            if args and isinstance(args[0], type) and issubclass(args[0], BaseModel):
                return args[0]
    return None


def bind_params_model(cls: type, generic_base: type) -> None:
    """Set ``cls.Params`` from the class header's type argument; refuse a ``Params`` that differs."""
    model = params_model_of(cls, generic_base)
    if model is None:
        return
    own = cls.__dict__.get("Params")
    if own is not None and own is not model:
        raise TypeError(f"{cls.__qualname__}: Params = {own.__name__} but the class is {generic_base.__name__}[{model.__name__}]")
    setattr(cls, "Params", model)


class State(ABC, Generic[P]):
    """A unit of mission work, generic in its params model ``P`` (``self.params: P``).

    Subclasses name ``P`` in their header (which sets ``Params``) and declare ``outcomes``,
    ``reads``, ``writes`` and ``requires`` (what the backend must provide: ``("rig",)`` for a
    robot rig, which the mission check refuses under a backend without one). ``run`` must do
    its moving and sensing through the drivers on the context, so that a cancelled token stops
    it at its next driver call.
    """

    Params: ClassVar[type[BaseModel]] = StateParams
    outcomes: ClassVar[tuple[str, ...]] = ("done",)
    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[str, ...]] = ()
    requires: ClassVar[tuple[str, ...]] = ()
    description: ClassVar[str] = ""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        bind_params_model(cls, State)

    def __init__(self, name: str, params: P) -> None:
        self.name = name
        self.params: P = params

    @classmethod
    def preflight(cls, params: P, inputs: dict[str, Any]) -> list[str]:
        """Checks that need more than the Params model (files, inputs); messages, empty if fine."""
        return []

    @classmethod
    def min_timeout_s(cls, params: P) -> float:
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
    """Names -> classes from built-ins and an entry-point group, plus ``module:Class`` references.

    With ``base_dir`` (the mission file's folder), a ``module:Class`` whose module is not
    importable is loaded from a file or package of that name there.
    """

    def __init__(
        self, group: str, base: type | None = None, builtins: dict[str, str] | None = None, base_dir: str | Path | None = None
    ) -> None:
        self.group = group
        self.base = base
        self.base_dir = Path(base_dir) if base_dir is not None else None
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
        obj = _import_object(target, ref, self.base_dir if ":" in ref else None)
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


FROM_FOLDER = "__liverfsm_mission_folder__"  # marks a module loaded from a mission's folder


def _load_from_folder(top: str, folder: Path) -> None:
    """Load the top-level module ``top`` from ``folder`` (``top.py`` or ``top/__init__.py``) into
    ``sys.modules``, so ``import_module`` finds it and its submodules.

    Nothing happens if neither file exists, or if ``top`` is importable without the folder (an
    installed or standard module is never shadowed). A module of that name loaded from another
    mission's folder before is replaced, with its submodules. ``sys.path`` is left alone.
    """
    package, file = folder / top / "__init__.py", folder / f"{top}.py"
    is_package = package.is_file()
    if not is_package and not file.is_file():
        return
    path = (package if is_package else file).resolve()
    loaded = sys.modules.get(top)
    if loaded is not None:
        if not hasattr(loaded, FROM_FOLDER) or getattr(loaded, FROM_FOLDER) == str(path):
            return
        for name in [n for n in sys.modules if n == top or n.startswith(top + ".")]:
            del sys.modules[name]
    elif importlib.util.find_spec(top) is not None:
        return
    spec = importlib.util.spec_from_file_location(top, path, submodule_search_locations=[str(path.parent)] if is_package else None)
    if spec is None or spec.loader is None:
        return
    module = importlib.util.module_from_spec(spec)
    setattr(module, FROM_FOLDER, str(path))
    sys.modules[top] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[top]
        raise


def _import_object(target: str, ref: str, base_dir: Path | None = None) -> Any:
    module_name, _, attr = target.partition(":")
    why = check_module_name(module_name.strip())
    if why is not None:
        raise RegistryError(f"cannot import {ref!r}: {why}")
    if attr and not all(part.isidentifier() and not part.startswith("_") for part in attr.split(".")):
        raise RegistryError(f"cannot import {ref!r}: {attr!r} is not a public dotted name")
    try:
        if base_dir is not None:
            _load_from_folder(module_name.split(".")[0], base_dir)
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


def state_registry(base_dir: str | Path | None = None) -> Registry[type[State[Any]]]:
    return Registry(STATE_GROUP, State, builtins={"wait": "liverfsm.builtin_states:Wait", "log": "liverfsm.builtin_states:Log"}, base_dir=base_dir)


def monitor_registry(base_dir: str | Path | None = None) -> "Registry[type[Monitor[Any]]]":
    from liverfsm.watchdog import Monitor

    return Registry(MONITOR_GROUP, Monitor, base_dir=base_dir)


def backend_registry(base_dir: str | Path | None = None) -> "Registry[type[Backend]]":
    from liverfsm.backend import Backend

    return Registry(BACKEND_GROUP, Backend, builtins={"none": "liverfsm.backend:NoBackend"}, base_dir=base_dir)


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
