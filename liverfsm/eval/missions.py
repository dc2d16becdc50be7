"""Mission references that mean the same file on every node of a cluster.

A trial's spec (its cache key) names its mission as ``package:NAME.yaml#sha256=DIGEST`` for a
mission shipped in the installed package (``liverfsm.missions``: the checkout's ``missions/``),
or ``/absolute/path.yaml#sha256=DIGEST`` for a file of the user's. The digest of the file's
text changes the key when the mission changes, and lets a worker check its own copy: a worker
runs its copy when the digest matches and otherwise the text the driver shipped with the task.
"""

from __future__ import annotations

import hashlib
import importlib.resources
from pathlib import Path

PACKAGE = "liverfsm.missions"
PACKAGE_PREFIX = "package:"
DIGEST_SEP = "#sha256="
DEFAULT_MISSION = "liver_followup.yaml"


def packaged_missions_dir() -> Path:
    """Where the installed package keeps its missions (a checkout's missions/ when editable)."""
    return Path(str(importlib.resources.files(PACKAGE)))


def find_mission(name: str | Path, relative_to: Path | None = None) -> Path:
    """A mission file: a path (relative to ``relative_to`` or the working directory) or the name
    of a packaged mission (``liver_followup`` or ``liver_followup.yaml``); FileNotFoundError if none."""
    path = Path(name)
    if relative_to is not None and not path.is_absolute():
        path = relative_to / path
    if path.is_file():
        return path.resolve()
    packaged = packaged_missions_dir() / (Path(name).name if str(name).endswith((".yaml", ".yml")) else f"{name}.yaml")
    if len(Path(name).parts) == 1 and packaged.is_file():
        return packaged
    shipped = ", ".join(sorted(p.stem for p in packaged_missions_dir().glob("*.yaml")))
    raise FileNotFoundError(f"mission {str(name)!r}: no such file, nor a packaged mission ({shipped})")


def digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def mission_ref(path: Path) -> str:
    """The portable name of the mission file at ``path``, with its text's digest."""
    path = path.resolve()
    text = path.read_text(encoding="utf-8")
    packaged = packaged_missions_dir().resolve()
    location = f"{PACKAGE_PREFIX}{path.name}" if path.parent == packaged else str(path)
    return f"{location}{DIGEST_SEP}{digest(text)}"


def _split(ref: str) -> tuple[Path, str | None]:
    location, sep, digest_part = ref.rpartition(DIGEST_SEP)
    want: str | None = digest_part
    if not sep:
        location, want = ref, None
    if location.startswith(PACKAGE_PREFIX):
        return packaged_missions_dir() / location[len(PACKAGE_PREFIX):], want
    return Path(location), want


def ref_path(ref: str) -> Path:
    """The file a reference names on this node (it may be absent or differ: see ``localize``)."""
    return _split(ref)[0]


def localize(ref: str, text: str, scratch: Path) -> Path:
    """A file on this node holding the mission ``ref`` names: this node's copy if its digest
    matches, else ``text`` (the driver's copy, shipped with the task) written under ``scratch``.

    A shipped copy lies in ``scratch``, so relative file inputs of a user's mission resolve only
    where the mission's own folder exists (the same path on every node, or a shared file system).
    """
    path, want = _split(ref)
    if want is not None and digest(text) != want:
        raise ValueError(f"mission {ref}: the shipped text's digest is {digest(text)}")
    try:
        if path.is_file() and (want is None or digest(path.read_text(encoding="utf-8")) == want):
            return path
    except (OSError, UnicodeDecodeError):
        pass
    scratch.mkdir(parents=True, exist_ok=True)
    copy = scratch / f"mission-{want or digest(text)}.yaml"
    copy.write_text(text, encoding="utf-8")
    return copy
