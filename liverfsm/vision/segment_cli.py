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
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from pydantic import BaseModel, Field

from liverfsm.vision.frames_io import Frame, FrameSource, FrameSourceError

if TYPE_CHECKING:  # the models import torch; the command loads them only when it runs
    from liverfsm.vision.segment import Segmenter, SegmenterIdentity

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
    want = _model_frame_shape(args, shape, identity)
    out = _output_folder(args)
    lcc = LARGEST_COMPONENT_BY_MODEL[args.model] if args.largest is None else args.largest
    report = SegmentReport(
        source=args.source,
        source_kind=source.kind,
        command="liverfsm " + shlex.join(sys.argv[1:]),
        started_utc=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        model=identity.model_dump(),
        largest_component=lcc,
        overlay=args.overlay,
    )
    batches = _BatchWriter(args, segmenter, largest_component if lcc else None, want, out, report, args.fps or source.fps)
    code = 0
    try:
        for frame in source:
            batches.add(frame)
        batches.flush()
        if not report.frames:
            raise FrameSourceError(f"{args.source}: no frames")
        report.complete = True
    except KeyboardInterrupt:
        code = 130  # everything segmented so far is on disk and in segment.json
    finally:
        batches.close()
        report.seconds = round(time.perf_counter() - batches.t0, 2)
        (out / "segment.json").write_text(report.model_dump_json(indent=1))
        sys.stderr.write("\n")
    print(
        f"{len(report.frames)} frames segmented by {identity.kind} {identity.model} (version {identity.version}); "
        f"mean foreground {np.mean([r.foreground_px for r in report.frames]) if report.frames else 0:.0f} px; "
        f"masks in {out / 'masks'}, overlay {out / args.overlay}, report {out / 'segment.json'}"
    )
    return code


def _model_frame_shape(args: argparse.Namespace, shape: tuple[int, int] | None, identity: SegmenterIdentity) -> tuple[int, int] | None:
    """The (rows, cols) the model was trained on (None: any size); frames of another size are
    refused before anything is written unless ``--resize`` says to resample them."""
    want = (identity.frame_rows, identity.frame_cols) if identity.frame_rows and identity.frame_cols else None
    if want and shape and shape != want and not args.resize:
        raise FrameSourceError(
            f"{args.source}: frames are {shape[0]} x {shape[1]} px but the {args.model!r} model takes {want[0]} x {want[1]} "
            f"({identity.pixel_spacing_mm} mm pixels); crop them to that field of view or pass --resize"
        )
    return want


def _output_folder(args: argparse.Namespace) -> Path:
    """``--out`` (default ``logs/segment-<UTC time>``) with its ``masks/`` folder made; refused
    when it is not empty or when ``--overlay`` names no video format we write."""
    out = Path(args.out) if args.out else Path("logs") / f"segment-{dt.datetime.now(dt.timezone.utc):%Y%m%dT%H%M%SZ}"
    if out.exists() and any(out.iterdir()):
        raise FrameSourceError(f"{out}: output folder is not empty")
    if Path(args.overlay).suffix.lower() not in OVERLAY_FOURCC:
        raise FrameSourceError(f"--overlay {args.overlay}: the overlay must be {' or '.join(OVERLAY_FOURCC)}")
    (out / "masks").mkdir(parents=True, exist_ok=True)
    return out


class _BatchWriter:
    """Segments frames in batches of :data:`BATCH_FRAMES` by the call the states make and writes
    each frame's mask PNG, overlay video frame and ``segment.json`` entry as its batch is done.

    ``postprocess`` is applied to each batch's masks (:func:`liverfsm.vision.segment.largest_component`
    for the branch model); ``want`` is the model's (rows, cols), None for any size.
    """

    def __init__(
        self,
        args: argparse.Namespace,
        segmenter: Segmenter,
        postprocess: Callable[[np.ndarray], np.ndarray] | None,
        want: tuple[int, int] | None,
        out: Path,
        report: SegmentReport,
        fps: float,
    ) -> None:
        self.args, self.segmenter, self.postprocess, self.want = args, segmenter, postprocess, want
        self.out, self.report, self.fps = out, report, fps
        self.pending: list[Frame] = []
        self.writer: cv2.VideoWriter | None = None
        self.t0 = time.perf_counter()

    def add(self, frame: Frame) -> None:
        """Queue ``frame``; segment the queue once it holds a batch."""
        self.pending.append(frame)
        if len(self.pending) >= BATCH_FRAMES:
            self.flush()

    def _batch(self) -> np.ndarray:
        """The queued frames as one (n, rows, cols) array at the model's size (area-resampled with
        ``--resize``); a frame of another size than the batch's first is refused with its index."""
        want, first = self.want, self.pending[0].image.shape
        for f in self.pending:
            if f.image.shape != first or (want and f.image.shape != want and not self.args.resize):
                got = f.image.shape
                raise FrameSourceError(f"{self.args.source}: frame {f.index} is {got[0]} x {got[1]} px; expected {(want or first)[0]} x {(want or first)[1]} (or pass --resize)")
        images = np.stack([f.image for f in self.pending])
        if want and images.shape[1:] != want:
            self.report.resized_from = tuple(images.shape[1:])
            images = np.stack([cv2.resize(im, (want[1], want[0]), interpolation=cv2.INTER_AREA) for im in images])
        return images

    def flush(self) -> None:
        """Segment the queued frames (reduced to the largest component where the states do so,
        Algorithm 2 line 5) and write their masks, overlay frames and report entries."""
        if not self.pending:
            return
        images = self._batch()
        masks = self.segmenter.segment(images)
        if self.postprocess is not None:
            masks = self.postprocess(masks)
        for f, image, mask in zip(self.pending, images, masks):
            rel = f"masks/{f.index:05d}_{f.name}.png"
            cv2.imwrite(str(self.out / rel), mask.astype(np.uint8) * 255)
            if self.writer is None:
                fourcc = cv2.VideoWriter.fourcc(*OVERLAY_FOURCC[Path(self.report.overlay).suffix.lower()])
                self.writer = cv2.VideoWriter(str(self.out / self.report.overlay), fourcc, self.fps, (image.shape[1], image.shape[0]), True)
            self.writer.write(overlay_frame(image, mask))
            self.report.frames.append(FrameResult(index=f.index, name=f.name, mask=rel, foreground_px=int(mask.sum())))
        self.pending.clear()
        n = len(self.report.frames)
        sys.stderr.write(f"\rsegment: {n} frames ({n / max(time.perf_counter() - self.t0, 1e-9):.1f}/s)")
        sys.stderr.flush()

    def close(self) -> None:
        """Finish the overlay video (what was written so far stays playable)."""
        if self.writer is not None:
            self.writer.release()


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
