"""Training data for the HV segmentation networks, collected the way the paper did it.

The paper's robot took an axial frame at every node of a uniform 50 x 50 grid on the
phantom's surface and the authors annotated each frame by hand. Here the digital twin's
label images are the annotation: the full-vessel mask is every hepatic-vein pixel (IVC, RHV,
MHV, LHV) and the branching-point mask keeps those whose phantom position lies within a
radius of the first confluence (the "bunny ear" around the MHV where it joins the IVC).
Frames are stored as compressed shards under an ignored directory with a manifest whose hash
the trained weights record, so a weights file names the data it came from. This module is the
format; the twin's sweep that fills it is drivers/sim/collect.py (``collect``).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.geometry import probe_down_pose, rot_z

MANIFEST_NAME = "manifest.json"
HV_LABELS: tuple[int, ...] = (1, 2, 3, 4)  # IVC, RHV, MHV, LHV (drivers.sim.phantom.HVLabel)
# The branching-point model's classes: the hepatic veins themselves, not the IVC. The IVC runs
# the whole length of the liver, so with it a frame far superior of the confluence (IVC only)
# would count as "branching point found" in HVSearch.
BRANCH_LABELS: tuple[int, ...] = (2, 3, 4)  # RHV, MHV, LHV
PORTAL_LABEL = 5


class Placement(BaseModel):
    """Where the sweep grid lies on the phantom: an offset of its centre and a yaw of the probe."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dx_mm: float = 0.0
    dy_mm: float = 0.0
    yaw_rad: float = 0.0


class CollectParams(BaseModel):
    """Everything that decides a dataset's content; stored in the manifest."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seeds: list[int]
    profiles: list[str] = ["bench"]
    grid: tuple[int, int] = Field((50, 50), description="nodes along phantom x (inf-sup) and y (left-right)")
    spacing_mm: tuple[float, float] = Field((2.0, 2.0), description="node spacing along x and y")
    placements: list[Placement] = [Placement()]
    force_range_n: tuple[float, float] = Field((10.0, 30.0), description="contact force drawn per frame")
    hv_labels: tuple[int, ...] = HV_LABELS
    branch_labels: tuple[int, ...] = BRANCH_LABELS
    branch_radius_mm: float = Field(25.0, description="branching-point mask: HV pixels this close to the confluence")
    keep_empty_fraction: float = Field(1.0, ge=0.0, le=1.0, description="share of frames without HV kept")
    rng_seed: int = 0


def default_training_params() -> CollectParams:
    """The dataset the shipped weights were trained on (``liverfsm train`` collects it if missing).

    A coarser grid than the paper's 50 x 50 at 2 mm, over eight phantoms instead of one:
    neighbouring 2 mm nodes give near-duplicate frames, and what the models must survive is
    an unseen patient. Seeds 0-6 train, seed 7 validates; ``bench`` and ``hard`` appearance;
    two placements (the second yawed 3.4 degrees and offset by half a node).
    """
    return CollectParams(
        seeds=list(range(8)),
        profiles=["bench", "hard"],
        grid=(14, 14),
        spacing_mm=(7.0, 7.0),
        placements=[Placement(), Placement(dx_mm=3.5, dy_mm=3.5, yaw_rad=-0.06)],
        keep_empty_fraction=0.5,
    )


def default_heldout_params() -> CollectParams:
    """The held-out evaluation set: unseen phantoms and placements at the ``bench`` profile."""
    return CollectParams(
        seeds=[100, 101, 102],
        profiles=["bench"],
        grid=(20, 20),
        spacing_mm=(5.0, 5.0),
        placements=[Placement(dx_mm=2.5, dy_mm=-2.5, yaw_rad=0.07), Placement(dx_mm=-1.5, dy_mm=3.5, yaw_rad=-0.05)],
        keep_empty_fraction=1.0,
        rng_seed=99,
    )


def acquisition_heldout_params() -> CollectParams:
    """The paper's segmentation test set: Acquire-like sweeps (61 frames, 1 mm apart along x) over the confluence."""
    return CollectParams(
        seeds=[100, 101, 102],
        profiles=["bench"],
        grid=(61, 1),
        spacing_mm=(1.0, 1.0),
        placements=[Placement(dy_mm=0.0), Placement(dx_mm=3.0, dy_mm=8.0, yaw_rad=0.05), Placement(dy_mm=-8.0, yaw_rad=-0.05)],
        rng_seed=98,
    )


LabelSource = Literal["twin", "none", "auto", "manual"]


class Shard(BaseModel):
    """One npz file of frames.

    Twin shards (``labels == "twin"``) hold ``images``, ``labels`` (the phantom's label codes),
    ``branch``, ``forces_n`` and ``T_phantom_from_probe``. Rig shards (a grid scan on any
    backend, :mod:`liverfsm.vision.rig_dataset`) hold ``images``, ``full``, ``branch``,
    ``confidence`` (per frame, NaN where unlabelled), ``forces_n``, ``T_base_from_probe``,
    ``times_s`` and, on the sim only, ``truth_labels`` (for scoring auto-labels, never trained on).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    file: str
    seed: int = Field(description="phantom seed (twin) or collection session (rig); training validates on whole seeds")
    profile: str = Field(description="twin appearance profile, or the rig's backend name")
    placement: int = Field(description="placement index (twin) or grid row (rig)")
    n_frames: int
    n_full_positive: int = Field(description="frames with at least one full-vessel pixel")
    n_branch_positive: int
    sha256: str
    labels: LabelSource = Field("twin", description="where the masks come from: twin truth, none yet, auto-labels, or hand labels")


class Manifest(BaseModel):
    """The dataset's table of contents (``manifest.json``); ``hash`` identifies its content."""

    model_config = ConfigDict(extra="forbid")

    version: int = 1
    params: CollectParams | None = Field(None, description="how a twin dataset was collected (None for a rig's grid scan)")
    origin: Literal["twin", "rig"] = Field("twin", description="twin: collected from the digital twin; rig: a GridScan on a backend")
    frame_rows: int
    frame_cols: int
    pixel_spacing_mm: tuple[float, float]
    shards: list[Shard]
    n_frames: int
    seconds: float
    hash: str

    @staticmethod
    def content_hash(params: CollectParams | None, shards: list[Shard]) -> str:
        h = hashlib.sha256(params.model_dump_json().encode() if params is not None else b"rig")
        for s in shards:
            h.update(s.sha256.encode())
        return h.hexdigest()[:16]


class Frames(BaseModel):
    """Frames loaded for training, already at the network's input size."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    images: np.ndarray  # (n, rows, cols) uint8
    full: np.ndarray  # (n, rows, cols) bool
    branch: np.ndarray  # (n, rows, cols) bool
    portal: np.ndarray  # (n, rows, cols) bool
    seeds: np.ndarray  # (n,) int


def grid_positions_xy(center_xy: np.ndarray, grid: tuple[int, int], spacing_mm: tuple[float, float], yaw_rad: float) -> np.ndarray:
    """(n, 2) node positions in the phantom frame; the grid turns with the placement's yaw."""
    gx = (np.arange(grid[0]) - (grid[0] - 1) / 2.0) * spacing_mm[0]
    gy = (np.arange(grid[1]) - (grid[1] - 1) / 2.0) * spacing_mm[1]
    xx, yy = np.meshgrid(gx, gy, indexing="ij")
    local = np.stack([xx.ravel(), yy.ravel()], axis=1)
    R = rot_z(yaw_rad)[:2, :2]
    return center_xy[None, :] + local @ R.T


def probe_pose_on_surface(phantom: object, x: float, y: float, yaw_rad: float) -> np.ndarray:
    """T_phantom_from_probe for a probe standing on the surface at (x, y), pointing down."""
    z = float(phantom.surface_z_mm(x, y))  # type: ignore[attr-defined]
    return probe_down_pose(np.array([x, y, z]), yaw_rad=yaw_rad)


def branch_mask(labels: np.ndarray, points_mm: np.ndarray, confluence_mm: np.ndarray, branch_labels: tuple[int, ...], radius_mm: float) -> np.ndarray:
    """Hepatic-vein pixels whose phantom position lies within ``radius_mm`` of the confluence."""
    hv = np.isin(labels, branch_labels)
    if not hv.any():
        return hv
    d2 = np.sum((points_mm - np.asarray(confluence_mm)[None, None, :]) ** 2, axis=-1)
    return hv & (d2 <= radius_mm**2)


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (shards in manifests, weights in segmenter identities)."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(dataset_dir: str | Path) -> Manifest:
    return Manifest.model_validate_json((Path(dataset_dir) / MANIFEST_NAME).read_text())


def resize_mask(mask: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Area-resample a boolean mask: a target pixel is foreground when most of it is."""
    if mask.shape == (rows, cols):
        return mask.astype(bool)
    return cv2.resize(mask.astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA) >= 0.5


def resize_image(image: np.ndarray, rows: int, cols: int) -> np.ndarray:
    if image.shape == (rows, cols):
        return image
    return cv2.resize(image, (cols, rows), interpolation=cv2.INTER_AREA)


def shard_masks(z: "np.lib.npyio.NpzFile", hv_labels: tuple[int, ...] = HV_LABELS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(full, branch, portal) boolean masks of a twin or rig shard (rig shards know no portal veins)."""
    if "full" in z:
        full = z["full"].astype(bool)
        return full, z["branch"].astype(bool), np.zeros_like(full)
    labels = z["labels"]
    return np.isin(labels, hv_labels), z["branch"], labels == PORTAL_LABEL


def load_frames(
    dataset_dir: str | Path,
    rows: int,
    cols: int,
    seeds: list[int] | None = None,
    hv_labels: tuple[int, ...] = HV_LABELS,
    placements: list[int] | None = None,
    min_confidence: float = 0.0,
) -> Frames:
    """Every labelled frame of the chosen seeds (and placements or grid rows), at the network's size.

    Shards not labelled yet are skipped, and frames whose auto-label confidence is below
    ``min_confidence``.
    """
    manifest = read_manifest(dataset_dir)
    imgs, fulls, brs, portals, sds = [], [], [], [], []
    for shard in manifest.shards:
        if seeds is not None and shard.seed not in seeds or shard.n_frames == 0 or shard.labels == "none":
            continue
        if placements is not None and shard.placement not in placements:
            continue
        with np.load(Path(dataset_dir) / shard.file) as z:
            full, branch, portal = shard_masks(z, hv_labels)
            conf = z["confidence"] if "confidence" in z else np.ones(len(full))
            for image, f, br, pv, c in zip(z["images"], full, branch, portal, conf):
                if shard.labels == "auto" and not c >= min_confidence:
                    continue
                imgs.append(resize_image(image, rows, cols))
                fulls.append(resize_mask(f, rows, cols))
                brs.append(resize_mask(br, rows, cols))
                portals.append(resize_mask(pv, rows, cols))
                sds.append(shard.seed)
    if not imgs:
        raise ValueError(f"no frames for seeds {seeds} in {dataset_dir}")
    return Frames(
        images=np.stack(imgs),
        full=np.stack(fulls),
        branch=np.stack(brs),
        portal=np.stack(portals),
        seeds=np.asarray(sds),
    )

