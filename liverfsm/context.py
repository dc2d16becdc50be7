"""The context: the typed blackboard that states read and write, and its checkpoints.

States declare the keys they read and write; the mission check refuses a read that no
earlier state can have written, and at run time a state may set only the keys it declared.
Values must be of kinds a checkpoint can store without pickles: JSON scalars, lists and
mappings of them, numpy arrays, pydantic models and SimpleITK images.
"""

from __future__ import annotations

import json
import re
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel

from liverfsm.cancel import CancelScope
from liverfsm.clock import Clock

if TYPE_CHECKING:
    from liverfsm.observe import Observers, Section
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
        observers: "Observers | None" = None,
    ) -> None:
        self.clock = clock
        self.scope = scope
        self.recorder = recorder
        self.resources = resources
        self.observers = observers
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

    def report(self, key: str, section: "Section") -> "Section":
        """Put a section (a model, or a list of models) into summary.json under ``key``.

        The model is the writing module's own (``RegistrationReport``, ``TargetResult``); the
        run's observers see it first and may extend it (the sim adds its errors against the
        truth). Returns what was stored; fields that are None are left out of the file.
        """
        if self.observers is not None:
            section = self.observers.report(self, key, section)
        if self.recorder is not None:
            if isinstance(section, BaseModel):
                doc: Any = section.model_dump(mode="json", exclude_none=True)
            else:
                doc = [item.model_dump(mode="json", exclude_none=True) for item in section]
            self.recorder.set_section(key, doc)
        return section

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


def save_values(values: dict[str, Any], folder: Path, also: dict[str, str] | None = None) -> None:
    """Write a checkpoint: ``context.json`` plus arrays and images beside it, and the documents
    in ``also`` (``state.json``), all or nothing.

    Everything is written to staging names first (``blobs.tmp/``, ``*.tmp``); only then are
    they renamed into place, which needs no space. A write that fails (disk full) leaves the
    previous checkpoint whole, and raises.
    """
    import shutil

    folder.mkdir(parents=True, exist_ok=True)
    blobs, staging, old = folder / "blobs", folder / "blobs.tmp", folder / "blobs.old"
    documents = {"context.json": "", **(also or {})}
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    counter = iter(range(10**9))

    def encode(value: Any) -> Any:
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            name = f"a{next(counter)}.npy"
            np.save(staging / name, value, allow_pickle=False)
            return {"__ndarray__": f"blobs/{name}"}
        if isinstance(value, sitk.Image):
            name = f"i{next(counter)}.mha"
            sitk.WriteImage(value, str(staging / name), useCompression=True)
            return {"__image__": f"blobs/{name}"}
        if isinstance(value, BaseModel):
            cls = type(value)
            return {"__model__": f"{cls.__module__}:{cls.__qualname__}", "data": value.model_dump(mode="json")}
        if isinstance(value, (list, tuple)):
            return [encode(v) for v in value]
        if isinstance(value, dict):
            return {"__dict__": {k: encode(v) for k, v in value.items()}}
        raise ContextError(f"cannot checkpoint {type(value).__name__}")

    try:
        documents["context.json"] = json.dumps({k: encode(v) for k, v in values.items()}, indent=1)
        for name, text in documents.items():
            (folder / f"{name}.tmp").write_text(text)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        for name in documents:
            (folder / f"{name}.tmp").unlink(missing_ok=True)
        raise
    # commit: renames only
    shutil.rmtree(old, ignore_errors=True)
    if blobs.exists():
        blobs.rename(old)
    staging.rename(blobs)
    for name in documents:
        (folder / f"{name}.tmp").replace(folder / name)
    shutil.rmtree(old, ignore_errors=True)


BLOB_NAME = re.compile(r"^blobs/[ai][0-9]{1,9}\.(npy|mha)$")


class CheckpointError(ValueError):
    """A checkpoint that does not belong to this mission or holds what no state of it writes."""


def known_model(name: str) -> type[BaseModel]:
    """The pydantic model ``module:Qualname`` among the classes already loaded (nothing is imported).

    A checkpoint can only name models that the mission's plugins brought in: its context.json
    cannot make the program import anything.
    """
    module, _, qual = name.partition(":")
    seen: set[type] = set()
    stack: list[type] = [BaseModel]
    while stack:
        cls = stack.pop()
        if cls in seen:
            continue
        seen.add(cls)
        if cls.__module__ == module and cls.__qualname__ == qual:
            return cls
        stack.extend(cls.__subclasses__())
    raise CheckpointError(f"names model {name[:80]!r}, which no loaded plugin defines")


def load_values(
    folder: Path, allowed: set[str] | None = None, refused: set[str] = frozenset(), ignored: list[str] | None = None  # type: ignore[assignment]
) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_values`.

    Only regular files inside ``folder/blobs`` named as :func:`save_values` names them are
    read; models are resolved with :func:`known_model`. A key in ``refused`` (an input: inputs
    are reloaded and checked, never restored) is a CheckpointError; with ``allowed``, any other
    key outside it (one no state of the mission writes, say a variant's extra output) is not
    restored, and listed in ``ignored``.
    """
    from liverfsm.files import read_regular_text, require_regular

    where = folder / "context.json"
    doc = json.loads(read_regular_text(where))
    if not isinstance(doc, dict):
        raise CheckpointError(f"{where}:1: not a mapping of context keys")
    blobs = (folder / "blobs").resolve()

    def blob(ref: Any) -> Path:
        if not isinstance(ref, str) or not BLOB_NAME.match(ref):
            raise CheckpointError(f"{where}:1: blob {str(ref)[:60]!r} is not a checkpoint blob name")
        path = (folder / ref).resolve()
        if path.parent != blobs:
            raise CheckpointError(f"{where}:1: blob {ref!r} lies outside {folder}/blobs")
        try:
            require_regular(path)
        except ValueError as exc:
            raise CheckpointError(f"{where}:1: blob {ref!r}: {str(exc).split(': ', 1)[-1]}") from None
        return path

    def decode(value: Any) -> Any:
        if isinstance(value, list):
            return [decode(v) for v in value]
        if isinstance(value, dict):
            if "__ndarray__" in value:
                return np.load(blob(value["__ndarray__"]), allow_pickle=False)
            if "__image__" in value:
                return sitk.ReadImage(str(blob(value["__image__"])))
            if "__model__" in value:
                try:
                    return known_model(str(value["__model__"])).model_validate(value.get("data"))
                except CheckpointError as exc:
                    raise CheckpointError(f"{where}:1: {exc}") from None
            if "__dict__" in value:
                return {k: decode(v) for k, v in value["__dict__"].items()}
            raise CheckpointError(f"{where}:1: a mapping without a type tag")
        return value

    bad = sorted(set(doc) & set(refused))
    if bad:
        raise CheckpointError(f"{where}:1: keys {', '.join(repr(k[:40]) for k in bad[:5])} are inputs; a checkpoint cannot set them")
    keep = set(doc) if allowed is None else set(doc) & allowed
    if ignored is not None:
        ignored.extend(sorted(set(doc) - keep))
    return {k: decode(v) for k, v in doc.items() if k in keep}
