"""Greyscale B-mode frames from what a user has: a folder of PNG/JPEG files, a video file or a
capture device (a frame grabber on the scanner's video output), checked before use.

Every problem is a :class:`FrameSourceError` (a ValueError, so the CLI exits 2) whose message
starts with the path it is about.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class FrameSourceError(ValueError):
    """A source that cannot give frames (missing, empty, unreadable, mixed sizes)."""


@dataclass(frozen=True)
class Frame:
    index: int
    name: str  # file stem for image folders, frame_<index> for video and devices
    image: np.ndarray  # (rows, cols) uint8


def to_grey(image: np.ndarray) -> np.ndarray:
    """uint8 (rows, cols) from a grey, BGR or BGRA frame as OpenCV decodes it."""
    if image.dtype != np.uint8:
        raise FrameSourceError(f"frames must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise FrameSourceError(f"unsupported frame shape {image.shape}")


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameSourceError(f"{path}: not an image OpenCV can read")
    try:
        return to_grey(image)
    except FrameSourceError as exc:
        raise FrameSourceError(f"{path}: {exc}") from None


class FrameSource:
    """Iterates :class:`Frame` s from a folder, an image file, a video file or a device index."""

    def __init__(self, spec: str, max_frames: int | None = None) -> None:
        self.spec = spec
        self.max_frames = max_frames
        self.fps = 10.0
        self.kind: str
        self._files: list[Path] = []
        self._capture: cv2.VideoCapture | None = None
        self._stream_shape: tuple[int, int] | None = None
        if spec.isascii() and spec.isdigit() and not Path(spec).exists():  # "¹".isdigit() is True
            self.kind = "device"
            self._capture = cv2.VideoCapture(int(spec))
            if not self._capture.isOpened():
                raise FrameSourceError(f"capture device {spec}: cannot be opened")
            self.fps = float(self._capture.get(cv2.CAP_PROP_FPS)) or self.fps
            return
        path = Path(spec)
        if not path.exists():
            raise FrameSourceError(f"{path}: no such file or folder")
        if path.is_dir():
            self.kind = "folder"
            entries = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
            self._files = [p for p in entries if p.suffix.lower() in IMAGE_SUFFIXES]
            others = [p.name for p in entries if p.suffix.lower() not in IMAGE_SUFFIXES]
            if others:
                raise FrameSourceError(f"{path}: not PNG/JPEG frames: {', '.join(others[:5])}{' ...' if len(others) > 5 else ''}")
            if not self._files:
                raise FrameSourceError(f"{path}: no PNG/JPEG frames in the folder")
            return
        if path.suffix.lower() in IMAGE_SUFFIXES:
            self.kind = "image"
            self._files = [path]
            return
        self.kind = "video"
        self._capture = cv2.VideoCapture(str(path))
        ok, first = self._capture.read() if self._capture.isOpened() else (False, None)
        if not ok or first is None:
            raise FrameSourceError(f"{path}: not an image or a video OpenCV can read")
        self.fps = float(self._capture.get(cv2.CAP_PROP_FPS)) or self.fps
        self._stream_shape = to_grey(first).shape
        self._capture.set(cv2.CAP_PROP_POS_FRAMES, 0)

    def frame_shape(self) -> tuple[int, int] | None:
        """The frames' common (rows, cols): every image file decoded once, a video's first frame.

        A folder is refused whole before any mask is written: one unreadable or differently
        sized file is named with its path. None for a capture device (known at its first frame).
        """
        if not self._files:
            return self._stream_shape
        shape: tuple[int, int] | None = None
        for f in self._files:
            img = read_image(f)
            if shape is None:
                shape = img.shape
            elif img.shape != shape:
                raise FrameSourceError(f"{f}: frame is {img.shape[0]} x {img.shape[1]} px, the folder's first frame {shape[0]} x {shape[1]}")
        return shape

    def __iter__(self) -> Iterator[Frame]:
        limit = self.max_frames if self.max_frames is not None else (1 << 62)
        if self._files:
            for i, f in enumerate(self._files[:limit]):
                yield Frame(i, f.stem, read_image(f))
            return
        assert self._capture is not None
        i = 0
        try:
            while i < limit:
                ok, image = self._capture.read()
                if not ok or image is None:
                    break
                yield Frame(i, f"frame_{i:05d}", to_grey(image))
                i += 1
        finally:
            self._capture.release()
