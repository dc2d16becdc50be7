"""GridScan: the paper's training-data collection on any backend -- a frame at every node of a
uniform grid on the body (paper section "HV segmentation": a 50 x 50 grid on the phantom's
surface), saved with its pose, contact force and time in the dataset format ``liverfsm
train`` reads (:mod:`liverfsm.vision.rig_dataset`).

The grid is centred on the contact point p0 (Contact) and walked row by row in a serpentine,
stop-and-shoot, holding the contact force (the motion helpers of :mod:`liverfsm.states.motion`,
so every move is under the mission's watchdogs). Each finished row is written as one shard,
so a run stopped early keeps its rows. On the sim the run's observer adds the twin's truth
label of each frame to the shards when the scan ends (``truth_labels``), for scoring
auto-labels only; nothing here reads it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.context import Context
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import BodyMoves, ContactLost, MotionParams, pressed, rig_of, settled_frame
from liverfsm.states.recording import liver_recording
from liverfsm.vision.dataset import grid_positions_xy
from liverfsm.vision.rig_dataset import RigDatasetWriter


Nodes = Annotated[int, Field(ge=1, le=200)]
SpacingMm = Annotated[float, Field(gt=0, le=50)]


class GridScanParams(StateParams):
    grid: tuple[Nodes, Nodes] = Field((50, 50), description="nodes along base x (inferior-superior) and y (left-right); paper: 50 x 50")
    spacing_mm: tuple[SpacingMm, SpacingMm] = Field((2.0, 2.0), description="node spacing along x and y (project choice: 2 mm, a 100 mm square)")
    centre_offset_mm: tuple[Annotated[float, Field(ge=-200, le=200)], Annotated[float, Field(ge=-200, le=200)]] = Field((0.0, 0.0), description="grid centre relative to the contact point p0")
    dataset_dir: str = Field("dataset", description="dataset folder, relative to the run directory (or absolute)")
    session: int = Field(0, ge=0, description="collection session number (training validates on whole sessions)")
    motion: MotionParams = Field(default_factory=MotionParams)


class GridScanSummary(BaseModel):
    dataset_dir: str
    frames: int
    planned: int
    rows_written: int
    mean_force_n: float
    force_range_n: tuple[float, float]
    stopped: str = ""


class GridScan(State):
    """A frame at every grid node around p0, saved as a training dataset (frames, poses, forces, times)."""

    Params = GridScanParams
    outcomes = ("done", "contact_lost")
    reads = ("contact",)
    writes = ("grid_dataset", "grid_scan")
    description = "collect training frames on a grid around the contact point (the paper's 50 x 50 grid)"

    def run(self, ctx: Context) -> str:
        p: GridScanParams = self.params  # type: ignore[assignment]
        rig = rig_of(ctx)
        rec = liver_recording(ctx)
        folder = Path(p.dataset_dir)
        if not folder.is_absolute():
            if ctx.recorder is None:
                raise ValueError("GridScan: a relative dataset_dir needs a run directory")
            folder = Path(ctx.recorder.run_dir) / folder
        p0 = np.asarray(ctx.get("contact").p0_mm, dtype=float)
        xy = grid_positions_xy(p0[:2] + np.asarray(p.centre_offset_mm), p.grid, p.spacing_mm, 0.0).reshape(p.grid[0], p.grid[1], 2)
        moves = BodyMoves(ctx, p.motion)
        writer: RigDatasetWriter | None = None
        forces: list[float] = []
        stopped = ""
        rows_written = 0
        for row in range(p.grid[0]):
            nodes = xy[row] if row % 2 == 0 else xy[row][::-1]  # serpentine: short moves between rows
            images, poses, row_forces, times = [], [], [], []
            try:
                for x, y in nodes:
                    ctx.check()
                    moves.to(float(x), float(y))
                    pressed(rig, p.motion.press)  # a slide ends within the hold's band: the frame at the contact force
                    frame = settled_frame(rig, p.motion)
                    rec.us_frame(frame, None)
                    images.append(frame.image)
                    poses.append(frame.T_base_from_probe)
                    row_forces.append(frame.force_n)
                    times.append(frame.t_s)
            except ContactLost as exc:
                stopped = f"row {row}: {exc}"
            if images:
                if writer is None:
                    writer = RigDatasetWriter(folder, images[0].shape, frame.spacing_mm, p.session, type(rig).__name__)
                writer.add_row(row, images, poses, row_forces, times)
                rows_written += 1
                forces.extend(row_forces)
                ctx.log(f"grid row {row + 1}/{p.grid[0]}: {len(images)} frames saved", level="DEBUG" if p.grid[0] <= 10 else "INFO")
            if stopped:
                break
        n_planned = p.grid[0] * p.grid[1]
        summary = GridScanSummary(
            dataset_dir=str(folder),
            frames=len(forces),
            planned=n_planned,
            rows_written=rows_written,
            mean_force_n=float(np.mean(forces)) if forces else 0.0,
            force_range_n=(float(np.min(forces)), float(np.max(forces))) if forces else (0.0, 0.0),
            stopped=stopped,
        )
        ctx.set("grid_dataset", str(folder))
        ctx.set("grid_scan", summary)
        ctx.log(f"grid scan: {summary.frames}/{n_planned} frames in {rows_written} rows -> {folder}")
        if stopped:
            ctx.log(f"grid scan stopped: {stopped}", level="WARN")
            return "contact_lost"
        return "done"
