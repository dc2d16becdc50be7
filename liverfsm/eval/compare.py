"""Two evaluations' figures side by side: what differs between their results.json, times left out.

An evaluation is deterministic from its seeds: two runs of one configuration, from scratch or
from the cache, with any executor or number of workers, give the same figures bit for bit.
What may differ is how long it took and where and how it ran, so :func:`figures` leaves out

- every wall-clock and CPU time: a key that contains ``wall`` (``wall_s``, ``states_wall_s``,
  ``trial_wall_s``, ...) or is ``cpu_s``;
- the configuration's fields of where and how it ran (:data:`RUN_FIELDS`: the output folder,
  the executor and its workers, ...), which the figures do not depend on.

Everything else, mission-clock durations included, must be equal. From the command line::

    python -m liverfsm.eval.compare logs/eval-a logs/eval-b

prints each leaf that differs (its path, both values) and exits 0 when the figures are equal,
1 when they differ, 2 when a file cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Iterator

from liverfsm.eval.runner import ExecutorOptions

RUN_FIELDS = frozenset({"out", "doc", "command", "fresh", "report_only", "plots", *ExecutorOptions.model_fields})
"""``config`` fields that say where and how an evaluation ran, not what it computed."""


def is_time(key: str) -> bool:
    """A wall-clock or CPU time: a key naming ``wall``, or ``cpu_s``."""
    return "wall" in key or key == "cpu_s"


def figures(doc: Any, _path: str = "") -> Any:
    """results.json (parsed) without its times and the config's run fields: what must not differ."""
    if isinstance(doc, dict):
        return {
            k: figures(v, f"{_path}.{k}")
            for k, v in doc.items()
            if not is_time(k) and not (_path == ".config" and k in RUN_FIELDS)
        }
    if isinstance(doc, list):
        return [figures(v, _path) for v in doc]
    return doc


def _leaves(doc: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _leaves(v, f"{path}.{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _leaves(v, f"{path}[{i}]")
        if not doc:
            yield path, []
    else:
        yield path, doc


_MISSING = "(absent)"


def differences(a: Any, b: Any) -> list[tuple[str, Any, Any]]:
    """(path, value in a, value in b) of every leaf of the figures that differs, in path order."""
    la, lb = dict(_leaves(figures(a))), dict(_leaves(figures(b)))
    return [(p, la.get(p, _MISSING), lb.get(p, _MISSING)) for p in sorted(la.keys() | lb.keys()) if la.get(p, _MISSING) != lb.get(p, _MISSING)]


def load(path: Path) -> Any:
    """A results.json, or the one in an evaluation's --out folder; ValueError names the file and what is wrong."""
    file = path / "results.json" if path.is_dir() else path
    try:
        return json.loads(file.read_text())
    except OSError as exc:
        raise ValueError(f"{file}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{file}:{exc.lineno}: not JSON: {exc.msg}") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m liverfsm.eval.compare", description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path, help="results.json, or an evaluation's --out folder")
    p.add_argument("b", type=Path, help="the other one")
    args = p.parse_args(argv)
    try:
        a, b = load(args.a), load(args.b)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    diffs = differences(a, b)
    for path, va, vb in diffs:
        print(f"{path}: {va!r} != {vb!r}")
    n = sum(1 for _ in _leaves(figures(a)))
    print(f"{len(diffs)} of {n} figures differ (times and the config's run fields left out)" if diffs else f"identical: all {n} figures equal (times and the config's run fields left out)")
    return 1 if diffs else 0


if __name__ == "__main__":
    raise SystemExit(main())
