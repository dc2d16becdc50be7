"""``liverfsm review RUN_DIR``: what a run did, then its recording in the viewer.

Prints the summary a person wants before opening the recording (outcome, each state's
outcome, attempts and durations, watchdog trips, then each domain section, such as
registration and targets, in the order the states reported them), then opens run.rrd in the
rerun viewer where a display is available, or prints the command that opens it. Reads only the run directory's files: domain-free.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence, TextIO

from liverfsm.record import Summary


def load_summary(run_dir: Path) -> Summary:
    path = Path(run_dir) / "summary.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir}: not a run directory (no summary.json)")
    return Summary.model_validate_json(path.read_text())


def _num(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        return f"{value:.3g}"
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, (int, float)) for v in value):
        return "[" + ", ".join(_num(v) for v in value) + "]"
    return str(value)


def _flat(section: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for key, value in section.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out += _flat(value, name + ".")
        else:
            out.append((name, value))
    return out


def _table(rows: Sequence[Mapping[str, Any]], out: TextIO, indent: str = "  ") -> None:
    """Scalar columns only (lists of numbers up to 3 long count as scalars: points)."""
    def shown(v: Any) -> bool:
        return not isinstance(v, (dict, list, tuple)) or (isinstance(v, (list, tuple)) and len(v) <= 3)

    keys: list[str] = []
    for row in rows:
        keys += [k for k, v in row.items() if shown(v) and k not in keys]
    cells = [[_num(row.get(k, "")) for k in keys] for row in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    print(indent + "  ".join(k.ljust(w) for k, w in zip(keys, widths)), file=out)
    for c in cells:
        print(indent + "  ".join(v.ljust(w) for v, w in zip(c, widths)), file=out)


def _options(options: Mapping[str, Any]) -> str:
    """The backend's options as given (``seed 3  profile bench  ``); none given: nothing."""
    return "".join(f"{k} {','.join(map(str, v)) if isinstance(v, list) else v}  " for k, v in options.items())


def print_summary(run_dir: Path, out: TextIO | None = None) -> Summary:
    """The run's summary as text on ``out`` (stdout by default); ``liverfsm run`` ends with it too."""
    out = out if out is not None else sys.stdout
    s = load_summary(run_dir)
    print(f"run {run_dir}: {s.mission}  outcome {s.outcome}  exit {s.exit_code}  final state {s.final_state}", file=out)
    if s.reason:
        print(f"  reason: {s.reason}", file=out)
    wall = f"{s.wall_s:.1f} s" if s.wall_s is not None else "?"
    mission_t = f"{s.mission_time_s:.1f} s" if s.mission_time_s is not None else "?"
    print(f"  backend {s.backend}  {_options(s.backend_options)}mission time {mission_t}  wall {wall}", file=out)
    print(f"states ({len(s.states)}):", file=out)
    width = max([len(r.name) for r in s.states] + [5])
    for r in s.states:
        duration = f"{r.duration_s:8.2f} s" if r.duration_s is not None else "   (running)"
        wall_s = f"  wall {r.wall_s:.2f} s" if r.wall_s is not None else ""
        reason = f"  ({r.reason})" if r.reason else ""
        print(f"  {r.name.ljust(width)}  {str(r.outcome):<16} x{r.attempts}  {duration}{wall_s}{reason}", file=out)
    if s.trips:
        print(f"watchdog trips ({len(s.trips)}):", file=out)
        for t in s.trips:
            print(f"  t={t.get('t_s', 0):.3f} s  {t.get('monitor')}: {_num(t.get('value'))} > {_num(t.get('limit'))}  {t.get('detail', '')}", file=out)
    for key, value in s.sections().items():
        if value is None or value == [] or value == {}:  # nothing reported (an older summary.json's empty defaults)
            continue
        if isinstance(value, Mapping):
            print(f"{key}:", file=out)
            for name, v in _flat(value):
                print(f"  {name}: {_num(v)}", file=out)
        elif isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
            print(f"{key} ({len(value)}):", file=out)
            _table(value, out)
        else:
            print(f"{key}:\n  {_num(value)}", file=out)
    return s


def has_display(env: Mapping[str, str] | None = None, platform: str | None = None) -> bool:
    """A desktop to open a viewer window on (X11/Wayland on Linux; macOS and Windows always)."""
    env = os.environ if env is None else env
    platform = sys.platform if platform is None else platform
    if platform == "darwin" or platform.startswith("win"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def viewer_command(rrd: Path) -> list[str]:
    """The rerun CLI next to this Python (the venv's), else the one on PATH."""
    local = Path(sys.executable).with_name("rerun")
    exe = str(local) if local.exists() else (shutil.which("rerun") or "rerun")
    return [exe, str(rrd)]


def review(run_dir: Path, open_viewer: bool = True, out: TextIO | None = None) -> int:
    out = out if out is not None else sys.stdout
    print_summary(run_dir, out)
    rrd = Path(run_dir) / "run.rrd"
    if not rrd.exists():
        print("no recording (the run used --no-record)", file=out)
        return 0
    print(f"recording: {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)", file=out)
    cmd = viewer_command(rrd)
    if open_viewer and has_display():
        subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        print("opened in the rerun viewer", file=out)
    else:
        print("open it with: " + " ".join(cmd), file=out)
    return 0


def cmd_review(args: argparse.Namespace) -> int:
    return review(Path(args.run_dir), open_viewer=not args.no_viewer)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("review", help="print a run's summary and open its recording")
    p.add_argument("run_dir", help="a run directory (with summary.json, run.rrd)")
    p.add_argument("--no-viewer", action="store_true", help="print the command to open the recording instead of opening it")
    p.set_defaults(func=cmd_review)
