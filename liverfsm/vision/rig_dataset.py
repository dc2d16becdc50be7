"""Datasets a rig collects itself (a GridScan on the sim or the bench), in the format
``liverfsm train`` reads (:mod:`liverfsm.vision.dataset`: ``manifest.json`` + npz shards).

A grid scan writes one shard per grid row as the row finishes and rewrites the manifest, so a
run stopped early keeps every finished row. Shards start unlabelled (``labels: none``);
hand labels (``liverfsm dataset import``) or auto-labels (the AutoLabel state) rewrite a
shard's masks, and with them its SHA-256 and the manifest's hash.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from liverfsm.vision.dataset import MANIFEST_NAME, LabelSource, Manifest, Shard, file_sha256, read_manifest

RIG_ARRAYS = ("images", "full", "branch", "confidence", "forces_n", "T_base_from_probe", "times_s")


def _write_manifest(dataset_dir: Path, manifest: Manifest) -> Manifest:
    m = manifest.model_copy(update={"n_frames": sum(s.n_frames for s in manifest.shards), "hash": Manifest.content_hash(manifest.params, manifest.shards)})
    tmp = dataset_dir / (MANIFEST_NAME + ".tmp")
    tmp.write_text(m.model_dump_json(indent=2))
    tmp.replace(dataset_dir / MANIFEST_NAME)
    return m


def _shard_record(dataset_dir: Path, name: str, arrays: dict[str, np.ndarray], session: int, backend: str, row: int, labels: LabelSource) -> Shard:
    path = dataset_dir / name
    np.savez_compressed(path, **arrays)
    full, branch = arrays["full"], arrays["branch"]
    return Shard(
        file=name,
        seed=session,
        profile=backend,
        placement=row,
        n_frames=len(arrays["images"]),
        n_full_positive=int(full.reshape(len(full), -1).any(axis=1).sum()) if len(full) else 0,
        n_branch_positive=int(branch.reshape(len(branch), -1).any(axis=1).sum()) if len(branch) else 0,
        sha256=file_sha256(path),
        labels=labels,
    )


class RigDatasetWriter:
    """Appends grid rows to a rig dataset folder (created empty, or an existing rig dataset)."""

    def __init__(self, dataset_dir: str | Path, frame_shape: tuple[int, int], spacing_mm: tuple[float, float], session: int, backend: str) -> None:
        self.dir = Path(dataset_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.session = session
        self.backend = backend
        self.t0 = time.perf_counter()
        if (self.dir / MANIFEST_NAME).is_file():
            m = read_manifest(self.dir)
            if m.origin != "rig" or (m.frame_rows, m.frame_cols) != tuple(frame_shape):
                raise ValueError(f"{self.dir}: holds a {m.origin} dataset of {m.frame_rows} x {m.frame_cols} frames; cannot add {frame_shape} rig frames")
            self.manifest = m
        else:
            self.manifest = Manifest(
                origin="rig",
                frame_rows=int(frame_shape[0]),
                frame_cols=int(frame_shape[1]),
                pixel_spacing_mm=(float(spacing_mm[0]), float(spacing_mm[1])),
                shards=[],
                n_frames=0,
                seconds=0.0,
                hash="",
            )

    def add_row(self, row: int, images: list[np.ndarray], poses: list[np.ndarray], forces_n: list[float], times_s: list[float]) -> Shard:
        n = len(images)
        shape = (n, self.manifest.frame_rows, self.manifest.frame_cols)
        arrays: dict[str, Any] = {
            "images": np.stack(images).astype(np.uint8) if n else np.zeros(shape, np.uint8),
            "full": np.zeros(shape, bool),
            "branch": np.zeros(shape, bool),
            "confidence": np.full(n, np.nan),
            "forces_n": np.asarray(forces_n, float),
            "T_base_from_probe": np.asarray(poses, float).reshape(n, 4, 4),
            "times_s": np.asarray(times_s, float),
        }
        name = f"session{self.session}_row{row:03d}.npz"
        shard = _shard_record(self.dir, name, arrays, self.session, self.backend, row, "none")
        self.manifest = _write_manifest(
            self.dir,
            self.manifest.model_copy(update={"shards": [s for s in self.manifest.shards if s.file != name] + [shard], "seconds": round(time.perf_counter() - self.t0, 2)}),
        )
        return shard


def add_truth_labels(dataset_dir: str | Path, labels_by_time: dict[float, np.ndarray]) -> Manifest:
    """Store the twin's truth label of each frame beside it (``truth_labels``), found by the
    frame's capture time (``times_s``); for scoring auto-labels only, never trained on."""
    d = Path(dataset_dir)
    m = read_manifest(d)
    shards = []
    for shard in m.shards:
        arrays = load_shard(d, shard)
        times = [float(t) for t in arrays["times_s"]]
        missing = [t for t in times if t not in labels_by_time]
        if missing:
            raise ValueError(f"{d / shard.file}: no truth label for the frames at {missing[:3]} s")
        shape = arrays["images"].shape
        arrays["truth_labels"] = np.stack([labels_by_time[t] for t in times]).astype(np.uint8) if times else np.zeros(shape, np.uint8)
        shards.append(_shard_record(d, shard.file, arrays, shard.seed, shard.profile, shard.placement, shard.labels))
    return _write_manifest(d, m.model_copy(update={"shards": shards}))


def load_shard(dataset_dir: str | Path, shard: Shard) -> dict[str, np.ndarray]:
    with np.load(Path(dataset_dir) / shard.file) as z:
        return {k: z[k] for k in z.files}


def relabel_shard(dataset_dir: str | Path, shard: Shard, full: np.ndarray, branch: np.ndarray, confidence: np.ndarray, labels: LabelSource) -> Manifest:
    """Replace a rig shard's masks (hand labels or auto-labels); the manifest's hash follows."""
    d = Path(dataset_dir)
    arrays = load_shard(d, shard)
    if "full" not in arrays:
        raise ValueError(f"{d / shard.file}: a twin shard; its labels are the twin's truth")
    if full.shape != arrays["images"].shape or branch.shape != arrays["images"].shape or confidence.shape != (len(full),):
        raise ValueError(f"{d / shard.file}: masks {full.shape} do not match the frames {arrays['images'].shape}")
    arrays.update(full=full.astype(bool), branch=branch.astype(bool), confidence=np.asarray(confidence, float))
    new = _shard_record(d, shard.file, arrays, shard.seed, shard.profile, shard.placement, labels)
    m = read_manifest(d)
    return _write_manifest(d, m.model_copy(update={"shards": [new if s.file == shard.file else s for s in m.shards]}))
