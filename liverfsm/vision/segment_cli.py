"""``liverfsm segment``: run a shipped or trained HV model on a user's own frames.

How a user checks the models on their own scanner before trusting a mission to them: frames
from a folder of PNG/JPEG files, a video file or a capture device go through exactly the
call the states make (:func:`liverfsm.vision.segment.make_segmenter` and ``segment``; the
branching-point mask reduced to its largest component as HVSearch and Centralize do,
Algorithm 2 line 5), and come out as mask PNGs (0/255, one per frame), an overlay video and
``segment.json`` naming the model and its version (the weights' SHA-256).

The models were trained on 300 x 160 frames of 0.5 mm pixels (150 mm deep, 80 mm wide):
frames of another size are refused unless ``--resize`` says to resample them (which is
only right when the field of view matches).
"""

from __future__ import annotations

import argparse
import datetime as dt
import shlex
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, Field

from liverfsm.vision.frames_io import Frame, FrameSource, FrameSourceError

# What the states do with each model's mask before using it (HVSearch/Centralize: largest
# component of the branching-point mask; Acquire/SliceMatch: the full-vessel mask as is).
LARGEST_COMPONENT_BY_MODEL = {"full": False, "branch": True}
OVERLAY_FOURCC = {".mp4": "mp4v", ".avi": "MJPG"}
BATCH_FRAMES = 16


class FrameResult(BaseModel):
    index: int
    name: str
    mask: str = Field(description="mask PNG, relative to the output folder")
    foreground_px: int


class SegmentReport(BaseModel):
    """``segment.json``: what was segmented, by which model, and whether the run finished."""

    source: str
    source_kind: str
    command: str
    started_utc: str
    model: dict[str, object]
    largest_component: bool
    resized_from: tuple[int, int] | None = Field(None, description="(rows, cols) of the input when --resize resampled it")
    overlay: str
    frames: list[FrameResult] = []
    complete: bool = False
    seconds: float = 0.0


def _weights_check(weights: Path | None, model: str) -> None:
    if weights is None:
        return
    missing = [p for p in (weights / f"{model}.pt", weights / f"{model}.json") if not p.is_file()]
    if missing:
        raise FrameSourceError(f"{weights}: no {model!r} model here (missing {', '.join(p.name for p in missing)})")


def overlay_frame(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """BGR frame with the mask tinted red and outlined (what the overlay video shows)."""
    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    tint = bgr.copy()
    tint[mask] = (0.5 * tint[mask] + np.array([0, 0, 127])).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(tint, contours, -1, (0, 0, 255), 1)
    return tint


def run(args: argparse.Namespace) -> int:
    from liverfsm.vision.segment import largest_component, make_segmenter, segmenter_identity

    weights = Path(args.weights) if args.weights else None
    _weights_check(weights, args.model)
    source = FrameSource(args.source, max_frames=args.max_frames)
    shape = source.frame_shape()
    segmenter = make_segmenter(args.segmenter, args.model, weights_dir=weights)
    identity = segmenter_identity(segmenter)
    assert identity is not None
    want = (identity.frame_rows, identity.frame_cols) if identity.frame_rows and identity.frame_cols else None
    if want and shape and shape != want and not args.resize:
        raise FrameSourceError(
            f"{args.source}: frames are {shape[0]} x {shape[1]} px but the {args.model!r} model takes {want[0]} x {want[1]} "
            f"({identity.pixel_spacing_mm} mm pixels); crop them to that field of view or pass --resize"
        )
    out = Path(args.out) if args.out else Path("logs") / f"segment-{dt.datetime.now(dt.timezone.utc):%Y%m%dT%H%M%SZ}"
    if out.exists() and any(out.iterdir()):
        raise FrameSourceError(f"{out}: output folder is not empty")
    overlay_name = args.overlay
    if Path(overlay_name).suffix.lower() not in OVERLAY_FOURCC:
        raise FrameSourceError(f"--overlay {overlay_name}: the overlay must be {' or '.join(OVERLAY_FOURCC)}")
    (out / "masks").mkdir(parents=True, exist_ok=True)
    lcc = LARGEST_COMPONENT_BY_MODEL[args.model] if args.largest is None else args.largest
    report = SegmentReport(
        source=args.source,
        source_kind=source.kind,
        command="liverfsm " + shlex.join(sys.argv[1:]),
        started_utc=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        model=identity.model_dump(),
        largest_component=lcc,
        overlay=overlay_name,
    )
    writer: cv2.VideoWriter | None = None
    t0 = time.perf_counter()
    pending: list[Frame] = []

    def flush() -> None:
        nonlocal writer
        if not pending:
            return
        first = pending[0].image.shape
        for f in pending:
            if f.image.shape != first or (want and f.image.shape != want and not args.resize):
                got = f.image.shape
                raise FrameSourceError(f"{args.source}: frame {f.index} is {got[0]} x {got[1]} px; expected {(want or first)[0]} x {(want or first)[1]} (or pass --resize)")
        images = np.stack([f.image for f in pending])
        if want and images.shape[1:] != want:
            report.resized_from = tuple(images.shape[1:])
            images = np.stack([cv2.resize(im, (want[1], want[0]), interpolation=cv2.INTER_AREA) for im in images])
        masks = segmenter.segment(images)
        if lcc:
            masks = largest_component(masks)
        for f, image, mask in zip(pending, images, masks):
            rel = f"masks/{f.index:05d}_{f.name}.png"
            cv2.imwrite(str(out / rel), mask.astype(np.uint8) * 255)
            if writer is None:
                fourcc = cv2.VideoWriter.fourcc(*OVERLAY_FOURCC[Path(overlay_name).suffix.lower()])
                writer = cv2.VideoWriter(str(out / overlay_name), fourcc, args.fps or source.fps, (image.shape[1], image.shape[0]), True)
            writer.write(overlay_frame(image, mask))
            report.frames.append(FrameResult(index=f.index, name=f.name, mask=rel, foreground_px=int(mask.sum())))
        pending.clear()
        n = len(report.frames)
        sys.stderr.write(f"\rsegment: {n} frames ({n / max(time.perf_counter() - t0, 1e-9):.1f}/s)")
        sys.stderr.flush()

    code = 0
    try:
        for frame in source:
            pending.append(frame)
            if len(pending) >= BATCH_FRAMES:
                flush()
        flush()
        if not report.frames:
            raise FrameSourceError(f"{args.source}: no frames")
        report.complete = True
    except KeyboardInterrupt:
        code = 130  # everything segmented so far is on disk and in segment.json
    finally:
        if writer is not None:
            writer.release()
        report.seconds = round(time.perf_counter() - t0, 2)
        (out / "segment.json").write_text(report.model_dump_json(indent=1))
        sys.stderr.write("\n")
    ident = identity
    print(
        f"{len(report.frames)} frames segmented by {ident.kind} {ident.model} (version {ident.version}); "
        f"mean foreground {np.mean([r.foreground_px for r in report.frames]) if report.frames else 0:.0f} px; "
        f"masks in {out / 'masks'}, overlay {out / overlay_name}, report {out / 'segment.json'}"
    )
    return code


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``segment SOURCE [--model full|branch] [--weights DIR] [--out DIR] ...`` (entry point ``liverfsm.commands: segment``)."""
    p = subparsers.add_parser(
        "segment",
        help="run an HV segmentation model on a folder of PNG/JPEG frames, a video file or a capture device",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("source", help="folder of PNG/JPEG frames, one image, a video file, or a capture device index (0, 1, ...)")
    p.add_argument("--model", choices=["full", "branch"], default="full", help="full-vessel or branching-point model")
    p.add_argument("--segmenter", choices=["unet", "classical"], default="unet", help="the U-Net or the classical baseline")
    p.add_argument("--weights", default=None, help="folder with <model>.pt and <model>.json (default: the shipped weights)")
    p.add_argument("--out", default=None, help="output folder (default logs/segment-<UTC time>); must be empty")
    p.add_argument("--overlay", default="overlay.mp4", help="overlay video file name in --out (.mp4 or .avi)")
    p.add_argument("--resize", action="store_true", help="area-resample frames of another size to the model's frame size")
    p.add_argument("--largest", action=argparse.BooleanOptionalAction, default=None, help="keep only the largest component (default: as the states do, branch only)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames (a capture device runs until Ctrl-C otherwise)")
    p.add_argument("--fps", type=float, default=None, help="overlay frame rate (default: the video's, else 10)")
    p.set_defaults(func=run)
    return p
