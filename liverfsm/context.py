"""The context: the typed blackboard that states read and write, and its checkpoints.

States declare the keys they read and write; the mission check refuses a read that no
earlier state can have written, and at run time a state may set only the keys it declared.
Values must be of kinds a checkpoint can store without pickles: JSON scalars, lists and
mappings of them, numpy arrays, pydantic models and SimpleITK images.
"""

from __future__ import annotations

import importlib
import json
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock

if TYPE_CHECKING:
    from liverfsm.record import RunRecorder

_MISSING = object()


class ContextError(KeyError):
    """A read of a key that is not there, or a write a state did not declare."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "context error"


class Context:
    """Values by key, plus what every state needs: clock, cancel scope, recorder, resources."""

    def __init__(
        self,
        clock: Clock,
        scope: CancelScope,
        recorder: "RunRecorder | None" = None,
        resources: Any = None,
        values: dict[str, Any] | None = None,
    ) -> None:
        self.clock = clock
        self.scope = scope
        self.recorder = recorder
        self.resources = resources
        self._values: dict[str, Any] = dict(values or {})
        # Who runs and what it may write, per thread: the engine binds each state's worker, so
        # an abandoned worker finishing late cannot unbind (or write for) the next state.
        self._binding = threading.local()

    # -- values -----------------------------------------------------------------------------
    def get(self, key: str, default: Any = _MISSING) -> Any:
        if key in self._values:
            return self._values[key]
        if default is not _MISSING:
            return default
        raise ContextError(f"context has no {key!r} (has: {', '.join(sorted(self._values)) or 'nothing'})")

    def __getitem__(self, key: str) -> Any:
        return self.get(key)

    def __contains__(self, key: str) -> bool:
        return key in self._values

    def keys(self) -> list[str]:
        return sorted(self._values)

    def set(self, key: str, value: Any) -> None:
        self.scope.check()  # a cancelled (or abandoned) state writes nothing more
        writable = getattr(self._binding, "writable", None)
        if writable is not None and key not in writable:
            raise ContextError(f"state {self.state_name!r} wrote {key!r} but declares writes {sorted(writable)}")
        check_storable(value, key)
        self._values[key] = value

    def values(self) -> dict[str, Any]:
        return dict(self._values)

    # -- what a state does besides values ---------------------------------------------------
    def check(self) -> None:
        """Raise Cancelled if the running state's time is up or it was stopped."""
        self.scope.check()

    def log(self, message: str, level: str = "INFO") -> None:
        if self.recorder is not None:
            self.recorder.log_text(message, level=level, state=self.state_name)

    @property
    def state_name(self) -> str | None:
        return getattr(self._binding, "state", None)

    @property
    def attempt(self) -> int:
        """1 on a state's first try, 2 on its first retry, ... (a retry may try another start)."""
        return getattr(self._binding, "attempt", 0)

    def bind(self, state: str | None, writes: Iterable[str] | None, attempt: int = 0) -> None:
        """Engine only: bind the calling thread to a state, its attempt and its declared writes."""
        self._binding.state = state
        self._binding.writable = set(writes) if writes is not None else None
        self._binding.attempt = attempt


def check_storable(value: Any, where: str = "value") -> None:
    if value is None or isinstance(value, (bool, int, float, str, np.ndarray, BaseModel, sitk.Image, np.generic)):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            check_storable(item, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, item in value.items():
            if not isinstance(k, str):
                raise ContextError(f"{where}: mapping keys must be strings, got {k!r}")
            check_storable(item, f"{where}.{k}")
        return
    raise ContextError(f"{where}: a {type(value).__name__} cannot be checkpointed; use a pydantic model, array or image")


def save_values(values: dict[str, Any], folder: Path) -> None:
    """Write a checkpoint: ``context.json`` plus arrays and images beside it (atomic rename)."""
    folder.mkdir(parents=True, exist_ok=True)
    blobs = folder / "blobs"
    blobs.mkdir(exist_ok=True)
    counter = iter(range(10**9))

    def encode(value: Any) -> Any:
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            name = f"a{next(counter)}.npy"
            np.save(blobs / name, value, allow_pickle=False)
            return {"__ndarray__": f"blobs/{name}"}
        if isinstance(value, sitk.Image):
            name = f"i{next(counter)}.mha"
            sitk.WriteImage(value, str(blobs / name), useCompression=True)
            return {"__image__": f"blobs/{name}"}
        if isinstance(value, BaseModel):
            cls = type(value)
            return {"__model__": f"{cls.__module__}:{cls.__qualname__}", "data": value.model_dump(mode="json")}
        if isinstance(value, (list, tuple)):
            return [encode(v) for v in value]
        if isinstance(value, dict):
            return {"__dict__": {k: encode(v) for k, v in value.items()}}
        raise ContextError(f"cannot checkpoint {type(value).__name__}")

    doc = {k: encode(v) for k, v in values.items()}
    tmp = folder / "context.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(folder / "context.json")


def load_values(folder: Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_values`."""
    doc = json.loads((folder / "context.json").read_text())

    def decode(value: Any) -> Any:
        if isinstance(value, list):
            return [decode(v) for v in value]
        if isinstance(value, dict):
            if "__ndarray__" in value:
                return np.load(folder / value["__ndarray__"], allow_pickle=False)
            if "__image__" in value:
                return sitk.ReadImage(str(folder / value["__image__"]))
            if "__model__" in value:
                module, _, qual = value["__model__"].partition(":")
                cls: Any = importlib.import_module(module)
                for part in qual.split("."):
                    cls = getattr(cls, part)
                if not (isinstance(cls, type) and issubclass(cls, BaseModel)):
                    raise ContextError(f"checkpoint names {value['__model__']!r}, which is not a pydantic model")
                return cls.model_validate(value["data"])
            if "__dict__" in value:
                return {k: decode(v) for k, v in value["__dict__"].items()}
        return value

    return {k: decode(v) for k, v in doc.items()}
