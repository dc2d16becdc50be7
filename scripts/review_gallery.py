"""README screenshots of a run's recording in the real viewer, its saved layout untouched:
the end of HVSearch, Acquire and SliceMatch and the end of the run.

Run: ``python scripts/review_gallery.py RUN_DIR --out docs/img`` (RUN_DIR from
``liverfsm run missions/liver_followup.yaml --autonomy full --out RUN_DIR``). Needs Xvfb and a
Vulkan driver (see :mod:`liverfsm.viewer_shots`); prints each picture and what its views
report (a view's error, e.g. a missing pinhole, shows up there).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

from liverfsm.viewer_shots import ViewerUnavailable, screenshots_at, virtual_display

PHASES = ("HVSearch", "Acquire", "SliceMatch")
AFTER_S = 0.01
JPEG_QUALITY = 88
SETTLE_S = 8.0  # per visit: on a loaded machine the viewer may still be decoding the last frames ("•••") after 5 s


def phase_times(run_dir: Path) -> list[tuple[str, float]]:
    """(name, mission time s): just after each of PHASES was left (its data complete), then after the run's last event.

    events.jsonl rounds times to the microsecond: 10 ms later is past every row of the moment.
    """
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]
    out = []
    for phase in PHASES:
        left = [e["t_s"] for e in events if e["kind"] == "state_left" and e["state"] == phase]
        if left:
            out.append((phase, float(left[-1]) + AFTER_S))
    out.append(("end", max(float(e["t_s"]) for e in events) + AFTER_S))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    parser.add_argument("--prefix", default="review_")
    args = parser.parse_args(argv)
    rrd = args.run_dir / "run.rrd"
    if not rrd.exists():
        print(f"{rrd}: no recording", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    times = phase_times(args.run_dir)
    shots = [(t, args.out / f"{args.prefix}{name.lower()}.png") for name, t in times]
    try:
        with virtual_display() as display:
            reports = screenshots_at(rrd, shots, display, settle_s=SETTLE_S)
    except ViewerUnavailable as exc:
        print(f"review_gallery: {exc}", file=sys.stderr)
        return 1
    for t, png in shots:
        jpg = png.with_suffix(".jpg")  # a tenth of the PNG's size, for the repository
        cv2.imwrite(str(jpg), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        png.unlink()
        print(f"{jpg}  (mission time {t:.1f} s)")
        for line in reports.get(png, []):
            print(f"  view report: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
