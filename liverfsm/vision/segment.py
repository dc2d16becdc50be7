"""Hepatic-vein segmentation of B-mode frames: the U-Net models, a classical baseline, and
the largest-connected-component filter of Algorithm 2 line 5.

Every segmenter takes uint8 frames (a batch ``(n, rows, cols)`` or one ``(rows, cols)``)
and returns boolean masks of the same shape, at the input resolution, so the states that
call them (HVSearch, Acquire, SliceMatch) never see the network's working size.
"""

from __future__ import annotations

import hashlib
import warnings
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

import cv2
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.vision.metrics import OverlapMetrics
from liverfsm.vision.unet import UNet, UNetConfig

if TYPE_CHECKING:
    from liverfsm.drivers.base import UsFrame

ModelName = Literal["full", "branch"]
WEIGHTS_PACKAGE = "liverfsm.vision"  # weights/ is package data of liverfsm.vision (pyproject)


@runtime_checkable
class Segmenter(Protocol):
    """Frames in, hepatic-vein masks out (bool, same shape as the frames)."""

    def segment(self, images: np.ndarray) -> np.ndarray: ...


def _as_batch(images: np.ndarray) -> tuple[np.ndarray, bool]:
    arr = np.asarray(images)
    if arr.ndim == 2:
        return arr[None], True
    if arr.ndim != 3:
        raise ValueError(f"expected (rows, cols) or (n, rows, cols) frames, got shape {arr.shape}")
    return arr, False


def segment_frame(segmenter: Segmenter, frame: "UsFrame") -> np.ndarray:
    """A frame's vessel mask, empty outside the probe's field of view (a convex probe's fan).

    The states segment through this, so no model's guess in the black corners of a fan
    frame counts toward an area, a centroid, a stacked volume or a slice score.
    """
    return np.asarray(segmenter.segment(frame.image), dtype=bool) & frame.signal_mask()


def largest_component(mask: np.ndarray, connectivity: int = 8) -> np.ndarray:
    """Keep only the largest 8-connected component of a 2D mask (or of each mask in a batch).

    The paper's Algorithm 2 line 5: small spurious clusters must not count toward the
    HV-found area threshold or pull the centroid used for centralisation.
    """
    arr = np.asarray(mask)
    if arr.ndim == 3:
        return np.stack([largest_component(m, connectivity) for m in arr])
    m8 = (arr != 0).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m8, connectivity=connectivity)
    if n <= 1:
        return np.zeros(arr.shape, dtype=bool)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == biggest


class EpochRecord(BaseModel):
    """One training epoch as the metadata file keeps it."""

    epoch: int
    train_loss: float
    val_precision: float
    val_recall: float
    val_dice: float
    seconds: float


class SegmenterMeta(BaseModel):
    """The metadata file written beside a weights file (``<name>.json``)."""

    model_config = ConfigDict(extra="forbid")

    name: ModelName
    unet: UNetConfig
    input_rows: int = Field(description="network input height, pixels")
    input_cols: int = Field(description="network input width, pixels")
    frame_rows: int = Field(description="frame height the model was trained on")
    frame_cols: int = Field(description="frame width the model was trained on")
    pixel_spacing_mm: tuple[float, float] = Field(description="(row, col) spacing of the training frames")
    intensity_scale: float = 1.0 / 255.0
    threshold: float = Field(0.5, description="foreground probability threshold")
    # provenance: what the weights came from and how well they did on validation
    data_manifest_hash: str = ""
    val_metrics: OverlapMetrics | None = None
    n_params: int = 0
    epochs_run: int = 0
    train_seconds: float = 0.0
    command: str = ""
    history: list[EpochRecord] = []


def preprocess(batch: np.ndarray, rows: int, cols: int, scale: float) -> np.ndarray:
    """uint8 frames -> float32 (n, 1, rows, cols) network input (area-averaged, scaled)."""
    out = np.empty((batch.shape[0], 1, rows, cols), dtype=np.float32)
    for i, frame in enumerate(batch):
        if frame.shape != (rows, cols):
            frame = cv2.resize(frame, (cols, rows), interpolation=cv2.INTER_AREA)
        out[i, 0] = frame
    out *= scale
    return out


class SegmenterIdentity(BaseModel):
    """Which model produced a mask: what ``liverfsm segment`` and reports record beside it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["unet", "classical"]
    model: ModelName
    version: str = Field(description="first 16 hex digits of the weights file's SHA-256; 'classical' for the baseline")
    weights: str = Field("", description="weights file the U-Net was loaded from ('' for the package's or the baseline)")
    data_manifest_hash: str = ""
    epochs_run: int = 0
    val_dice: float | None = None
    frame_rows: int | None = Field(None, description="frame size the model was trained on (None: any)")
    frame_cols: int | None = None
    pixel_spacing_mm: tuple[float, float] | None = None


class UNetSegmenter:
    """A trained U-Net behind the Segmenter interface; loads a state_dict + metadata json."""

    def __init__(self, net: UNet, meta: SegmenterMeta, weights_sha256: str = "", weights_path: str = "") -> None:
        self.net = net.eval()
        self.meta = meta
        self.weights_sha256 = weights_sha256
        self.weights_path = weights_path

    @classmethod
    def from_files(cls, pt: str | Path, json_path: str | Path) -> "UNetSegmenter":
        from liverfsm.vision.dataset import file_sha256

        meta = SegmenterMeta.model_validate_json(Path(json_path).read_text())
        net = UNet(meta.unet)
        state = torch.load(Path(pt), map_location="cpu", weights_only=True)
        net.load_state_dict(state)
        return cls(net, meta, weights_sha256=file_sha256(Path(pt)), weights_path=str(pt))

    def identity(self) -> SegmenterIdentity:
        m = self.meta
        return SegmenterIdentity(
            kind="unet",
            model=m.name,
            version=self.weights_sha256[:16],
            weights=self.weights_path,
            data_manifest_hash=m.data_manifest_hash,
            epochs_run=m.epochs_run,
            val_dice=None if m.val_metrics is None else round(m.val_metrics.dice, 4),
            frame_rows=m.frame_rows,
            frame_cols=m.frame_cols,
            pixel_spacing_mm=m.pixel_spacing_mm,
        )

    @classmethod
    def from_package(cls, name: ModelName) -> "UNetSegmenter":
        """The shipped weights, read from the installed package (not a source checkout path)."""
        root = resources.files(WEIGHTS_PACKAGE) / "weights"
        with resources.as_file(root / f"{name}.pt") as pt, resources.as_file(root / f"{name}.json") as js:
            seg = cls.from_files(pt, js)
        seg.weights_path = ""
        return seg

    def probabilities(self, images: np.ndarray) -> np.ndarray:
        """Foreground probability at the network's input size, float32 (n, in_rows, in_cols)."""
        batch, _ = _as_batch(images)
        x = torch.from_numpy(preprocess(batch, self.meta.input_rows, self.meta.input_cols, self.meta.intensity_scale))
        with torch.inference_mode():
            logits = self.net(x)
            prob = torch.softmax(logits, dim=1)[:, 1]
        return prob.numpy()

    def segment(self, images: np.ndarray) -> np.ndarray:
        batch, single = _as_batch(images)
        prob = self.probabilities(batch)
        rows, cols = batch.shape[1:]
        out = np.empty(batch.shape, dtype=bool)
        for i, p in enumerate(prob):
            if p.shape != (rows, cols):
                p = cv2.resize(p, (cols, rows), interpolation=cv2.INTER_LINEAR)
            out[i] = p > self.meta.threshold
        return out[0] if single else out


class ClassicalParams(BaseModel):
    """Threshold-and-morphology settings; lengths in mm so they hold at any pixel spacing."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    pixel_spacing_mm: float = 0.5
    smooth_mm: float = Field(2.0, description="median filter size that evens out speckle")
    dark_fraction: float = Field(0.55, description="a pixel is anechoic below this fraction of the tissue level")
    tissue_fraction: float = Field(0.25, description="columns/regions below this fraction of the frame median count as no signal")
    open_mm: float = 1.5
    close_mm: float = 2.0
    min_area_mm2: float = 30.0
    max_area_mm2: float = 2500.0
    min_solidity: float = 0.5
    min_depth_mm: float = 6.0
    border_margin_mm: float = 1.0


class ClassicalSegmenter:
    """Dark anechoic regions inside bright tissue, filtered by size and shape.

    A baseline and the fallback when no weights ship: it cannot tell hepatic from portal
    veins (both are anechoic), so its precision is the floor the U-Nets must beat.
    With ``largest_only`` it returns only the biggest region (a crude branch-point stand-in).
    """

    def __init__(self, params: ClassicalParams | None = None, largest_only: bool = False) -> None:
        self.params = params or ClassicalParams()
        self.largest_only = largest_only

    def _px(self, mm: float) -> int:
        return max(1, int(round(mm / self.params.pixel_spacing_mm)))

    def _odd(self, mm: float) -> int:
        k = self._px(mm)
        return k if k % 2 == 1 else k + 1

    def _segment_one(self, frame: np.ndarray) -> np.ndarray:
        p = self.params
        img = np.asarray(frame, dtype=np.uint8)
        smooth = cv2.medianBlur(img, self._odd(p.smooth_mm))
        smooth = cv2.GaussianBlur(smooth, (0, 0), self._px(p.smooth_mm) / 2.0)
        # tissue level: a robust bright level of the frame (dark vessels and shadows excluded)
        signal = smooth[smooth > 0]
        if signal.size == 0:
            return np.zeros(img.shape, dtype=bool)
        tissue_level = float(np.percentile(signal, 75))
        if tissue_level < 5.0:
            return np.zeros(img.shape, dtype=bool)
        # local tissue brightness: the dark region must sit inside tissue, not in a shadow
        big = cv2.GaussianBlur(smooth.astype(np.float32), (0, 0), self._px(10.0))
        inside = big > p.tissue_fraction * tissue_level
        dark = (smooth < p.dark_fraction * tissue_level) & inside
        dark[: self._px(p.min_depth_mm)] = False
        m: np.ndarray = dark.astype(np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self._odd(p.open_mm),) * 2))
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self._odd(p.close_mm),) * 2))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        px_area = p.pixel_spacing_mm**2
        margin = self._px(p.border_margin_mm)
        rows = m.shape[0]
        keep = np.zeros(n, dtype=bool)
        for i in range(1, n):
            x, y, w, h, area = stats[i]
            area_mm2 = area * px_area
            if not (p.min_area_mm2 <= area_mm2 <= p.max_area_mm2):
                continue
            # regions reaching the bottom are shadows or the end of the signal (vessels cut by
            # the image's sides are kept: the field of view often cuts the IVC or a trunk)
            if y + h > rows - margin:
                continue
            comp = (labels[y : y + h, x : x + w] == i).astype(np.uint8)
            contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            hull_area = cv2.contourArea(cv2.convexHull(np.vstack(contours)))
            if hull_area > 0 and area / hull_area < p.min_solidity:
                continue
            keep[i] = True
        mask = keep[np.asarray(labels, dtype=np.intp)]
        return largest_component(mask) if self.largest_only else mask

    def segment(self, images: np.ndarray) -> np.ndarray:
        batch, single = _as_batch(images)
        out = np.stack([self._segment_one(f) for f in batch])
        return out[0] if single else out

    def identity(self) -> SegmenterIdentity:
        spacing = self.params.pixel_spacing_mm
        return SegmenterIdentity(kind="classical", model="branch" if self.largest_only else "full", version="classical", pixel_spacing_mm=(spacing, spacing))


def segmenter_identity(segmenter: Segmenter) -> SegmenterIdentity | None:
    """The identity of a segmenter that knows it (the U-Net and the classical baseline)."""
    fn = getattr(segmenter, "identity", None)
    return fn() if callable(fn) else None


def package_weights_exist(name: ModelName) -> bool:
    root = resources.files(WEIGHTS_PACKAGE) / "weights"
    return (root / f"{name}.pt").is_file() and (root / f"{name}.json").is_file()


def package_weights_digest(name: ModelName) -> str | None:
    """The first 16 hex digits of the SHA-256 of the shipped ``<name>.pt`` (None: none shipped)."""
    if not package_weights_exist(name):
        return None
    data = (resources.files(WEIGHTS_PACKAGE) / "weights" / f"{name}.pt").read_bytes()
    return hashlib.sha256(data).hexdigest()[:16]


def make_segmenter(kind: Literal["unet", "classical"], model: ModelName, weights_dir: Path | None = None) -> Segmenter:
    """The segmenter a state asks for; the classical baseline (with a warning) when no weights exist.

    ``weights_dir`` holds ``<model>.pt`` and ``<model>.json``; by default the package's shipped ones.
    """
    if kind == "classical":
        return ClassicalSegmenter(largest_only=model == "branch")
    if kind != "unet":
        raise ValueError(f"unknown segmenter kind {kind!r}")
    if weights_dir is not None:
        pt, js = Path(weights_dir) / f"{model}.pt", Path(weights_dir) / f"{model}.json"
        if pt.is_file() and js.is_file():
            return UNetSegmenter.from_files(pt, js)
    elif package_weights_exist(model):
        return UNetSegmenter.from_package(model)
    warnings.warn(
        f"no weights for the {model!r} U-Net in {weights_dir or 'the package'}; falling back to the classical baseline",
        RuntimeWarning,
        stacklevel=2,
    )
    return ClassicalSegmenter(largest_only=model == "branch")
