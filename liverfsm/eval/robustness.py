"""The robustness experiment (``liverfsm eval --experiments robustness``): registration from poor starts.

Every start in the other experiments lies within ~5 mm of the truth. Here each trial's H_US
(the prefix's checkpoint) is registered from starts that are the twin's true CT-to-base
mapping moved by an offset of 0, 10, 20 or 30 mm (in the table's plane, in ``directions``
directions) and turned by a yaw error of 0, 10 or 20 degrees (about the US vessels' centroid,
alternating in sign). Each method takes from a start what its design takes: elastix starts
exactly there (it has no search of its own); ``best`` and ``paper`` take its orientation as
their prior (``best`` then searches every translation by FFT at its yaw starts, ``paper``
aligns centroids), so an offset cannot move them: they run once per yaw start and trial, and
the table says so. A start succeeds when the registration's own error (the probe's
calibration left out) has a median at the trial's targets of at most ``success_mm``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, Field

from liverfsm.geometry import apply, invert, make_T, rot_z, translation

OFFSETS_MM = (0.0, 10.0, 20.0, 30.0)
YAWS_DEG = (0.0, 10.0, 20.0)
SUCCESS_MM = 3.0
ROBUSTNESS_FILE = "robustness.json"


@dataclass
class Acquisition:
    """One trial's sweep and what the twin knows about it."""

    seed: int
    h_us: sitk.Image
    hv_ct: sitk.Image
    targets_ct_mm: np.ndarray
    true_mm: np.ndarray  # the targets where they lie now (base frame, the CT-day deformation included)
    seen_mm: np.ndarray  # ... and where the calibrated probe images them
    T_base_from_ct_true: np.ndarray  # the rigid truth
    g_us_mm: np.ndarray  # centroid of the US vessels (base frame): the yaw errors turn about it


def load_acquisition(trial_dir: Path, seed: int, profile: str) -> Acquisition:
    """A trial's H_US from its prefix checkpoint, its targets, and the twin's truth for its seed."""
    from liverfsm.cancel import CancelScope
    from liverfsm.context import load_values
    from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig
    from liverfsm.geometry import centroid_mm
    from liverfsm.vision.volume import hv_volume_from_labels

    h_us = load_values(trial_dir / "prefix" / "checkpoint", allowed={"h_us"})["h_us"]
    world = make_sim_rig(SimSettings(seed=seed, profile=profile), CancelScope(), None).world
    targets = np.loadtxt(trial_dir / "targets.csv", delimiter=",").reshape(-1, 3)
    true_mm = world.ct_to_base(targets)
    return Acquisition(
        seed=seed,
        h_us=h_us,
        hv_ct=hv_volume_from_labels(world.phantom.hv_label_image()),
        targets_ct_mm=targets,
        true_mm=true_mm,
        seen_mm=world.seen_by_probe(true_mm),
        T_base_from_ct_true=np.asarray(world.T_base_from_ct, dtype=float),
        g_us_mm=centroid_mm(h_us),
    )


def perturbed_start(acq: Acquisition, offset_mm: float, direction_deg: float, yaw_deg: float) -> np.ndarray:
    """T_ct_from_base of a start: the truth turned by ``yaw_deg`` about the US centroid, then moved ``offset_mm``."""
    a = np.radians(direction_deg)
    g = acq.g_us_mm
    turn = translation(g) @ make_T(rot_z(np.radians(yaw_deg))) @ translation(-g)
    shift = translation(offset_mm * np.array([np.cos(a), np.sin(a), 0.0]))
    return invert(shift @ turn @ acq.T_base_from_ct_true)


def _best(acq: Acquisition, T_start: np.ndarray) -> np.ndarray:
    from liverfsm.vision.register import best_settings, register

    return register(acq.h_us, acq.hv_ct, best_settings(), R_base_from_ct_prior=T_start[:3, :3].T).T()


def _paper(acq: Acquisition, T_start: np.ndarray) -> np.ndarray:
    from liverfsm.vision.register import paper_settings, register

    return register(acq.h_us, acq.hv_ct, paper_settings(), R_base_from_ct_prior=T_start[:3, :3].T).T()


def _elastix(acq: Acquisition, T_start: np.ndarray) -> np.ndarray:
    from liverfsm.vision.register_elastix import elastix_register

    return elastix_register(acq.h_us, acq.hv_ct, T_start).T_base_from_ct()


Method = Callable[[Acquisition, np.ndarray], np.ndarray]
METHODS: dict[str, tuple[Method, bool]] = {"best": (_best, False), "paper": (_paper, False), "elastix": (_elastix, True)}
"""name -> (T_base_from_ct from (acquisition, start), whether the start's translation reaches it)"""


def elastix_available() -> bool:
    """Whether itk-elastix is installed (without importing itk, which takes seconds)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        version("itk-elastix")
    except PackageNotFoundError:
        return False
    return True


def error_mm(acq: Acquisition, T_base_from_ct: np.ndarray) -> float:
    """Median over the trial's targets of the registration's own error (the probe's calibration left out)."""
    return float(np.median(np.linalg.norm(apply(T_base_from_ct, acq.targets_ct_mm) - acq.seen_mm, axis=1)))


class StartResult(BaseModel):
    seed: int
    method: str
    offset_mm: float
    direction_deg: float
    yaw_deg: float
    error_mm: float = Field(description="median registration error at the trial's targets, probe's frame")
    cpu_s: float
    shared: bool = Field(False, description="the method ignores the start's translation: the run of this yaw start reused")


class Cell(BaseModel):
    method: str
    offset_mm: float
    yaw_deg: float
    starts: int
    success_pct: float
    error_median_mm: float


class RobustnessResults(BaseModel):
    seeds: list[int]
    methods: list[str]
    success_mm: float
    directions: int
    cells: list[Cell]
    starts: list[StartResult]
    note: str = ""


def run_starts(
    acquisitions: list[Acquisition], methods: list[str], directions: int = 4, progress: Callable[[str], None] = lambda _: None
) -> list[StartResult]:
    """Every method from every start of every acquisition (offset x direction x yaw)."""
    rows: list[StartResult] = []
    for acq in acquisitions:
        for name in methods:
            fn, takes_translation = METHODS[name]
            done: dict[float, StartResult] = {}
            for yaw in YAWS_DEG:
                for offset in OFFSETS_MM:
                    for k in range(directions if offset > 0 else 1):
                        direction = 360.0 * k / directions
                        signed_yaw = yaw if k % 2 == 0 or yaw == 0 else -yaw
                        if not takes_translation and signed_yaw in done:
                            rows.append(done[signed_yaw].model_copy(update={"offset_mm": offset, "direction_deg": direction, "shared": True}))
                            continue
                        c0 = time.process_time()
                        T = fn(acq, perturbed_start(acq, offset, direction, signed_yaw))
                        row = StartResult(seed=acq.seed, method=name, offset_mm=offset, direction_deg=direction, yaw_deg=signed_yaw,
                                          error_mm=error_mm(acq, T), cpu_s=time.process_time() - c0)
                        done.setdefault(signed_yaw, row)
                        rows.append(row)
                        progress(f"seed {acq.seed} {name} {offset:g} mm {signed_yaw:+g} deg: {row.error_mm:.2f} mm")
    return rows


def cells(rows: list[StartResult], success_mm: float) -> list[Cell]:
    out = []
    for name in dict.fromkeys(r.method for r in rows):
        for yaw in YAWS_DEG:
            for offset in OFFSETS_MM:
                sel = [r.error_mm for r in rows if r.method == name and r.offset_mm == offset and abs(r.yaw_deg) == yaw]
                if sel:
                    out.append(Cell(method=name, offset_mm=offset, yaw_deg=yaw, starts=len(sel),
                                    success_pct=100.0 * float(np.mean(np.asarray(sel) <= success_mm)), error_median_mm=float(np.median(sel))))
    return out


def run_robustness(out: Path, seeds: list[int], profile: str, methods: list[str] | None = None, directions: int = 4) -> RobustnessResults:
    """The experiment over the evaluation's trials in ``out`` (their prefix checkpoints); writes OUT/robustness.json."""
    import sys

    wanted = list(methods or METHODS)
    note = ""
    if "elastix" in wanted and not elastix_available():
        wanted.remove("elastix")
        note = "elastix left out: itk-elastix is not installed (pip install -e \".[peer]\")"
    acqs = []
    for seed in seeds:
        folder = out / "trials" / f"seed_{seed:04d}"
        if (folder / "prefix" / "checkpoint" / "context.json").exists():
            acqs.append(load_acquisition(folder, seed, profile))

    def progress(line: str) -> None:
        sys.stderr.write(f"\rrobustness: {line:<60}")
        sys.stderr.flush()

    rows = run_starts(acqs, wanted, directions, progress)
    sys.stderr.write("\n")
    result = RobustnessResults(seeds=[a.seed for a in acqs], methods=wanted, success_mm=SUCCESS_MM, directions=directions,
                               cells=cells(rows, SUCCESS_MM), starts=rows, note=note)
    (out / ROBUSTNESS_FILE).write_text(result.model_dump_json(indent=1))
    return result


def robustness_markdown(r: RobustnessResults) -> str:
    """The report's section: success rate per method and start (offset x yaw error)."""
    lines = [
        "## Robustness to a poor start (registration)",
        "",
        f"Trials {r.seeds}; each start is the twin's true mapping moved by the offset ({r.directions} directions in the table's plane) "
        f"and turned by the yaw error (alternating sign). Success: median registration error at the trial's targets, probe's frame, "
        f"<= {r.success_mm:g} mm. `best` and `paper` take only the start's orientation (their translation comes from their own "
        "search / centroids), so their rows do not depend on the offset. Cells: success % (median error mm).",
        "",
        "| method | yaw error | " + " | ".join(f"{o:g} mm" for o in OFFSETS_MM) + " |",
        "|---|---|" + "---|" * len(OFFSETS_MM),
    ]
    for name in r.methods:
        for yaw in YAWS_DEG:
            row = {c.offset_mm: c for c in r.cells if c.method == name and c.yaw_deg == yaw}
            cols = [f"{row[o].success_pct:.0f}% ({row[o].error_median_mm:.1f})" if o in row else "n/a" for o in OFFSETS_MM]
            lines.append(f"| {name} | {yaw:g} deg | " + " | ".join(cols) + " |")
    if r.note:
        lines += ["", r.note]
    return "\n".join(lines) + "\n"


def load_robustness(out: Path) -> RobustnessResults | None:
    path = out / ROBUSTNESS_FILE
    return RobustnessResults.model_validate(json.loads(path.read_text())) if path.exists() else None
