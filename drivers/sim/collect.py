"""The segmentation networks' training data, swept from the digital twin.

The paper's robot took an axial frame at every node of a uniform grid on the phantom's
surface and the authors annotated each frame by hand; here the twin's label frames (as an
annotator could draw them, :func:`visible_labels`) are the annotation. One shard per
(seed, profile, placement) in the dataset format of :mod:`liverfsm.vision.dataset`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from liverfsm.drivers.sim.deformation import DeformationParams, surface_push_mm
from liverfsm.drivers.sim.phantom import Phantom, make_phantom
from liverfsm.drivers.sim.profiles import ultrasound_params_for
from liverfsm.drivers.sim.ultrasound import UltrasoundSim, visible_labels
from liverfsm.vision.dataset import (
    MANIFEST_NAME,
    CollectParams,
    Manifest,
    Placement,
    Shard,
    branch_mask,
    file_sha256,
    grid_positions_xy,
    probe_pose_on_surface,
)


def collect_dataset(
    out_dir: str | Path,
    seeds: list[int],
    profiles: list[str] | None = None,
    grid: tuple[int, int] = (50, 50),
    spacing_mm: tuple[float, float] = (2.0, 2.0),
    placements: list[Placement] | None = None,
    force_range_n: tuple[float, float] = (10.0, 30.0),
    branch_radius_mm: float = 25.0,
    keep_empty_fraction: float = 1.0,
    rng_seed: int = 0,
    progress: bool = True,
) -> Manifest:
    """Sweep the probe over a grid centred above the confluence on each phantom; store frames + labels.

    One shard per (seed, profile, placement). The force at each node is drawn uniformly from
    ``force_range_n`` (deterministic from ``rng_seed``), so the models see the compression range.
    """
    params = CollectParams(
        seeds=list(seeds),
        profiles=list(profiles or ["bench"]),
        grid=grid,
        spacing_mm=spacing_mm,
        placements=list(placements or [Placement()]),
        force_range_n=force_range_n,
        branch_radius_mm=branch_radius_mm,
        keep_empty_fraction=keep_empty_fraction,
        rng_seed=rng_seed,
    )
    return collect(out_dir, params, progress=progress)


def collect(out_dir: str | Path, params: CollectParams, progress: bool = True) -> Manifest:
    """:func:`collect_dataset` from a ready :class:`CollectParams` (the CLI's default dataset)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    shards: list[Shard] = []
    frame_shape: tuple[int, int] | None = None
    spacing: tuple[float, float] = (0.5, 0.5)
    for seed in params.seeds:
        phantom = make_phantom(seed)
        for profile in params.profiles:
            us_params = ultrasound_params_for(profile)
            for k, placement in enumerate(params.placements):
                sim = UltrasoundSim(phantom, us_params, seed=seed * 1000 + k)
                frames = _sweep(sim, phantom, params, seed, profile, k, placement, progress)
                frame_shape = frames["images"][0].shape if frames["images"] else frame_shape
                shards.append(_write_shard(out, params, seed, profile, k, frames))
                spacing = tuple(float(s) for s in getattr(us_params, "pixel_spacing_mm", (0.5, 0.5)))  # type: ignore[assignment]
    if frame_shape is None:
        raise ValueError("the sweep kept no frames")
    manifest = Manifest(
        params=params,
        frame_rows=int(frame_shape[0]),
        frame_cols=int(frame_shape[1]),
        pixel_spacing_mm=spacing,
        shards=shards,
        n_frames=sum(s.n_frames for s in shards),
        seconds=round(time.perf_counter() - t_start, 2),
        hash=Manifest.content_hash(params, shards),
    )
    (out / MANIFEST_NAME).write_text(manifest.model_dump_json(indent=2))
    return manifest


def pressed_probe_pose(phantom: Phantom, x: float, y: float, yaw_rad: float, force_n: float, deformation: DeformationParams) -> np.ndarray:
    """T_phantom_from_probe of a probe pressed into the skin at (x, y) with ``force_n``, pointing down.

    The face stands ``surface_push_mm(force_n)`` below the undeformed skin, as the arm's press puts
    it (bench: 4 mm at 20 N) and as the ultrasound simulator's compression field assumes. A pose
    on the undeformed skin instead images a gel gap of that depth under the face, and no line
    couples once the gap passes the gel's 4 mm (above 20 N on ``bench``): black frames.
    """
    T = probe_pose_on_surface(phantom, x, y, yaw_rad)
    T[2, 3] -= surface_push_mm(force_n, deformation)
    return T


def _sweep(
    sim: UltrasoundSim,
    phantom: Phantom,
    params: CollectParams,
    seed: int,
    profile: str,
    k: int,
    placement: Placement,
    progress: bool,
) -> dict[str, list[Any]]:
    """One shard's frames: the grid around the confluence at this placement, a random force at each node."""
    confluence = np.asarray(phantom.confluence_mm, dtype=float)
    rng = np.random.default_rng([params.rng_seed, seed, k, sum(map(ord, profile))])
    center = confluence[:2] + np.array([placement.dx_mm, placement.dy_mm])
    xy = grid_positions_xy(center, params.grid, params.spacing_mm, placement.yaw_rad)
    frames: dict[str, list[Any]] = {"images": [], "labels": [], "branches": [], "forces": [], "poses": []}
    t0 = time.perf_counter()
    for i, (x, y) in enumerate(xy):
        force = float(rng.uniform(*params.force_range_n))
        T = pressed_probe_pose(phantom, float(x), float(y), placement.yaw_rad, force, sim.params.deformation)
        image, label = sim.render(T, force, with_labels=True)
        assert label is not None
        label = visible_labels(label, sim.fan, sim.spacing_mm)  # nothing is labelled inside an acoustic shadow
        has_hv = bool(np.isin(label, params.hv_labels).any())
        keep = has_hv or rng.random() < params.keep_empty_fraction
        if keep:
            if has_hv:
                pts = sim.pixel_points_phantom_mm(T, force)
                br = branch_mask(label, pts, confluence, params.branch_labels, params.branch_radius_mm)
            else:
                br = np.zeros(label.shape, dtype=bool)
            for key, value in zip(frames, (image, label, br, force, T)):
                frames[key].append(value)
        if progress:
            _progress(i + 1, len(xy), t0, f"seed {seed} {profile} placement {k}")
    return frames


def _write_shard(out: Path, params: CollectParams, seed: int, profile: str, k: int, frames: dict[str, list[Any]]) -> Shard:
    """Store one shard's frames (compressed) and describe it for the manifest."""
    name = f"seed{seed}_{profile}_p{k}.npz"
    path = out / name
    images, labels, branches = frames["images"], frames["labels"], frames["branches"]
    lab = np.stack(labels) if labels else np.zeros((0, 1, 1), np.uint8)
    brs = np.stack(branches) if branches else np.zeros((0, 1, 1), bool)
    np.savez_compressed(
        path,
        images=np.stack(images) if images else np.zeros((0, 1, 1), np.uint8),
        labels=lab,
        branch=brs,
        forces_n=np.asarray(frames["forces"]),
        T_phantom_from_probe=np.asarray(frames["poses"]),
    )
    return Shard(
        file=name,
        seed=seed,
        profile=profile,
        placement=k,
        n_frames=len(images),
        n_full_positive=int(np.isin(lab, params.hv_labels).any(axis=(1, 2)).sum()),
        n_branch_positive=int(brs.any(axis=(1, 2)).sum()),
        sha256=file_sha256(path),
    )


def _progress(done: int, total: int, t0: float, what: str) -> None:
    if total <= 0:
        return
    step = max(1, total // 20)
    if done % step == 0 or done == total:
        rate = done / max(time.perf_counter() - t0, 1e-9)
        sys.stderr.write(f"\r{what}: {done}/{total} frames ({rate:.0f}/s)")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def twin_fov_mask(profile: str, shape: tuple[int, int], spacing_mm: tuple[float, float]) -> np.ndarray:
    """The pixels inside a twin profile's field of view (a convex probe's fan; a linear probe's whole frame)."""
    from liverfsm.fan import frame_mask

    return frame_mask(ultrasound_params_for(profile).fan, shape, spacing_mm)
