"""One trial of the evaluation: one seed (phantom and placement), every method on it.

The mission runs in pieces that share checkpoints (``Engine(resume_from=, resume_at=)``):

1. ``prefix``: Contact .. Acquire once (the twin's observer keeps the truth masks of Acquire's
   frames for the segmentation experiment: ``truth/Acquire.npz``), stopped by a route override
   through a zero wait ``Hold``;
2. ``reg_<variant>``: resumed at Register, once per Register variant the methods need
   (best, paper, surface), stopped the same way: the registration experiment;
3. ``tgt_<method>``: resumed at SliceMatch from that variant's checkpoint with the method's
   SliceMatch overrides, then Image (one frame per target, at r_x) and Lift: the
   target-imaging experiment;
4. ``mission``: the mission as it ships, whole, with the backend's own handful of targets
   (Contact to Lift, Image's eps as shipped): the time a patient waits, the mission experiment.

Everything is deterministic from the seed, so a trial gives the same numbers in any process.
The scores are read back from each run's summary.json as the models that wrote them (the
states' reports, extended with the truth by :mod:`liverfsm.drivers.sim.truth_observer`).
"""

from __future__ import annotations

import json
import math
import shutil
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.backend import RunOptions
from liverfsm.context import load_values
from liverfsm.engine import CHECKPOINT_DIR, Engine, RunResult
from liverfsm.eval.methods import METHODS, REGISTRATIONS, registrations_for
from liverfsm.eval.segmentation import SegmentationScores, score_segmentation
from liverfsm.eval.success import EPS_CURVE_MM, success_curve
from liverfsm.drivers.sim.scores import FOUND_WITHIN_MM, ScoredRegistration, ScoredTarget
from liverfsm.mission import load_mission
from liverfsm.record import Summary
from liverfsm.states.transfer_log import TransferSection
from liverfsm.vision.segment import package_weights_digest, package_weights_exist

GRID_SHAPE = (10, 10)  # the paper's grid: 10 left-right x 10 inferior-superior
ACQUIRE = "Acquire"  # the mission's acquisition state: its frames' truth masks are truth/Acquire.npz
# The twin's observer keeps the truth masks of Acquire's frames for the segmentation experiment.
# A drivers setting, so on every run of the trial: a resumed run's drivers match its checkpoint's.
LABEL_ACQUISITIONS = ["drivers.label_acquisitions=true"]
# The mission's timeouts are sized for its handful of default targets on an idle machine, and
# they count wall time as well as mission time: 100 targets take SliceMatch and Image past
# 900 s of mission time, and a loaded machine takes the paper's registration past 180 s of wall
# time. An evaluation whose numbers depended on the machine's load would not be one.
TIMEOUTS = [f"states.{name}.timeout_s={s}" for name, s in (("Register", 3600), ("SliceMatch", 14400), ("Image", 14400))]
# Register's wall time would advance the sim's clock (the patient waits for it), and the force
# sensor drifts with that clock: the frames after it, and so the numbers, would depend on the
# machine's load. The evaluation keeps mission time to motion and frames; wall time is reported.
DETERMINISTIC = ["drivers.count_computation=false"]
EVAL_VERSION = 14  # bump when a change here alters the numbers: cached trials of another version rerun


def stop_after(state: str, continue_at: str) -> list[str]:
    """Overrides that end a run after ``state`` (its next state stays reachable for validation)."""
    return [
        f"states.{state}.on.done=Hold",
        f"states.Hold={{plugin: wait, params: {{seconds: 0}}, on: {{done: Done, failed: {continue_at}}}}}",
    ]


class TrialSpec(BaseModel):
    """What one trial runs; its JSON is the cache key of the trial's result."""

    version: int = EVAL_VERSION
    seed: int
    profile: str
    mission: str
    segmentation: bool = True
    registration: bool = True
    targets: bool = True
    n_targets: int = 100
    mission_run: bool = Field(False, description="also run the mission whole with its own targets (the mission experiment)")
    methods: list[str]
    overrides: list[str] = Field(default_factory=list, description="extra --set overrides for every run")
    weights: dict[str, str | None] = Field(
        default_factory=dict, description="model -> digest of the shipped U-Net weights (None: none shipped): new weights rerun the trial"
    )


def shipped_weights() -> dict[str, str | None]:
    """The digests of the shipped U-Nets, for a trial's cache key."""
    return {m: package_weights_digest(m) for m in ("full", "branch")}


class StateTime(BaseModel):
    name: str
    outcome: str | None
    duration_s: float | None = Field(description="simulated (mission clock) seconds: what a patient waits")
    wall_s: float | None


class RunRecord(BaseModel):
    """One engine run of the trial."""

    name: str
    outcome: str
    final_state: str | None
    reason: str | None
    wall_s: float
    states: list[StateTime]
    transfer_peak_force_n: float | None = Field(None, description="highest zeroed contact force during the run's moves between points")


class RegistrationScores(BaseModel):
    variant: str
    ok: bool = Field(description="Register reached done (else the mission aborted)")
    method: str | None = None
    before: dict[str, float] | None = None
    after: dict[str, float] | None = None
    at_truth: dict[str, float] | None = Field(None, description="overlap under the mapping the probe's images obey: the ceiling")
    quality: float | None = None
    attempts: int | None = None
    tre_median_mm: float | None = None
    tre_p90_mm: float | None = None
    tre_per_target_mm: list[float] = Field(default_factory=list)
    tre_probe_median_mm: float | None = Field(None, description="TRE against where the calibrated probe sees the targets")
    tre_probe_p90_mm: float | None = None
    tre_probe_per_target_mm: list[float] = Field(default_factory=list)
    calibration_error_per_target_mm: list[float] = Field(default_factory=list, description="the TRE a perfect registration would have")
    wall_s: float = 0.0


class TargetScore(BaseModel):
    index: int
    plane_distance_mm: float | None = Field(None, description="true distance of the image at r_x from the target (mm)")
    inside: bool = False
    plane_error_mm: float | None = Field(None, description="|r_x - p_x|")
    registration_error_mm: float | None = Field(None, description="|g_hat - p|: the TRE at the target")
    registration_error_probe_mm: float | None = Field(None, description="|g_hat - p as the calibrated probe sees it|")
    error_mm: float | None = Field(None, description="|r - p|")


class TargetScores(BaseModel):
    method: str
    ok: bool = Field(description="the mission reached Done; otherwise every target counts as missed")
    eps_mm: list[float] = Field(default_factory=lambda: list(EPS_CURVE_MM))
    success: list[float] = Field(description="fraction found at each eps_mm")
    targets: list[TargetScore] = Field(default_factory=list)
    wall_s: float = 0.0


class MissionScores(BaseModel):
    """The mission as it ships, whole: the time a patient waits and what it imaged."""

    ok: bool = Field(description="the mission reached Done")
    mission_time_s: float | None = Field(None, description="simulated seconds from Contact to the end")
    targets: int = 0
    found: int = Field(0, description=f"targets with an image plane within {FOUND_WITHIN_MM} mm of them, in view")


class TrialResult(BaseModel):
    spec: TrialSpec
    segmenter: dict[str, str] = Field(description="model -> unet | classical (no weights shipped)")
    prefix_ok: bool
    acquired_frames: int | None = None
    segmentation: list[SegmentationScores] = Field(default_factory=list)
    registration: dict[str, RegistrationScores] = Field(default_factory=dict)
    targets: dict[str, TargetScores] = Field(default_factory=dict)
    mission: MissionScores | None = Field(None, description="the mission experiment (spec.mission_run)")
    runs: list[RunRecord] = Field(default_factory=list)
    wall_s: float = 0.0
    cpu_s: float | None = Field(None, description="CPU seconds of the trial's process, all threads (wall time depends on the load)")


def grid_targets_ct_mm(seed: int, n_targets: int) -> np.ndarray:
    """The paper's 10 x 10 grid on this seed's phantom; fewer targets are spread over it evenly."""
    from liverfsm.drivers.sim.phantom import make_phantom

    grid = make_phantom(seed).target_grid_ct_mm(n_lr=GRID_SHAPE[0], n_is=GRID_SHAPE[1])
    if n_targets >= len(grid):
        return grid
    idx = np.unique(np.round(np.linspace(0, len(grid) - 1, n_targets)).astype(int))
    return grid[idx]


def _engine_run(spec: TrialSpec, folder: Path, overrides: list[str], resume_from: Path | None = None, resume_at: str | None = None) -> tuple[RunResult, Summary]:
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    labels = LABEL_ACQUISITIONS if spec.segmentation else []
    mission = load_mission(spec.mission, [*TIMEOUTS, *DETERMINISTIC, *labels, *spec.overrides, *overrides])
    options = RunOptions(backend={"seed": spec.seed, "profile": spec.profile}, run_dir=folder)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the segmenter fallback, once per state
        result = Engine(mission, folder, options=options, record=False, resume_from=resume_from, resume_at=resume_at).run()
    if result.exit_code in (130, 143):  # Ctrl-C / SIGTERM: stop the trial, keep what is cached
        raise KeyboardInterrupt(f"{folder.name}: {result.reason}")
    return result, Summary.model_validate_json((folder / "summary.json").read_text())


def _record(name: str, result: RunResult, summary: Summary) -> RunRecord:
    transfers = summary.section("transfers", TransferSection)
    return RunRecord(
        name=name,
        outcome=result.outcome,
        final_state=result.final_state,
        reason=result.reason,
        wall_s=float(summary.wall_s or 0.0),
        states=[StateTime(name=s.name, outcome=s.outcome, duration_s=s.duration_s, wall_s=s.wall_s) for s in summary.states],
        transfer_peak_force_n=transfers.peak_force_n if transfers is not None else None,
    )


def _completed(summary: Summary, state: str) -> bool:
    return any(s.name == state and s.outcome == "done" for s in summary.states)


def run_trial(spec: TrialSpec, folder: Path) -> TrialResult:
    """Run every piece of one trial under ``folder`` and score it."""
    t0, c0 = time.monotonic(), time.process_time()
    folder.mkdir(parents=True, exist_ok=True)
    targets_csv = folder / "targets.csv"
    grid = grid_targets_ct_mm(spec.seed, spec.n_targets)
    np.savetxt(targets_csv, grid, delimiter=",", header="x_mm,y_mm,z_mm (CT LPS): the evaluation grid", fmt="%.4f")
    base = [f"inputs.targets={{file: {targets_csv.resolve()}}}"]
    out = TrialResult(
        spec=spec,
        segmenter={m: ("unet" if package_weights_exist(m) else "classical") for m in ("full", "branch")},
        prefix_ok=False,
    )
    prefix_dir = _run_prefix(spec, folder, base, out)
    if out.prefix_ok:
        reg_dirs = _run_registrations(spec, folder, base, prefix_dir, out)
        _run_targets(spec, folder, base, reg_dirs, len(grid), out)
    else:
        out.registration = {v: RegistrationScores(variant=v, ok=False) for v in registrations_for(spec.methods)} if spec.registration or spec.targets else {}
        out.targets = {m: _missed(m, len(grid)) for m in spec.methods} if spec.targets else {}
    if spec.mission_run:
        _run_mission(spec, folder, out)
    out.wall_s, out.cpu_s = time.monotonic() - t0, time.process_time() - c0
    return out


def _run_mission(spec: TrialSpec, folder: Path, out: TrialResult) -> None:
    """4. The mission whole, with its own targets: the mission experiment."""
    result, summary = _engine_run(spec, folder / "mission", [])
    out.runs.append(_record("mission", result, summary))
    ok = result.outcome == "success"
    targets = summary.section_list("targets", ScoredTarget) if ok else []
    out.mission = MissionScores(
        ok=ok, mission_time_s=summary.mission_time_s, targets=len(targets), found=sum(1 for t in targets if t.found)
    )


def _run_prefix(spec: TrialSpec, folder: Path, base: list[str], out: TrialResult) -> Path:
    """1. Contact .. Acquire, and the segmentation experiment on Acquire's frames."""
    prefix_dir = folder / "prefix"
    prefix_set = [*base, *stop_after(ACQUIRE, "Register")]
    result, summary = _engine_run(spec, prefix_dir, prefix_set)
    out.runs.append(_record("prefix", result, summary))
    out.prefix_ok = result.outcome == "success" and _completed(summary, ACQUIRE)
    if not out.prefix_ok:
        return prefix_dir
    values = load_values(prefix_dir / CHECKPOINT_DIR)
    out.acquired_frames = int(values.get("acquired_slices", 0))
    masks = prefix_dir / "truth" / f"{ACQUIRE}.npz"
    if spec.segmentation and masks.is_file():
        frames = values["acquired_frames"]
        with np.load(masks) as truth:
            out.segmentation = [score_segmentation("full", frames, truth["full"]), score_segmentation("branch", frames, truth["branch"])]
    return prefix_dir


def _run_registrations(spec: TrialSpec, folder: Path, base: list[str], prefix_dir: Path, out: TrialResult) -> dict[str, Path]:
    """2. Register, once per variant the methods need: the registration experiment."""
    reg_dirs: dict[str, Path] = {}
    if not (spec.registration or spec.targets):
        return reg_dirs
    for variant in registrations_for(spec.methods):
        reg_dir = folder / f"reg_{variant}"
        result, summary = _engine_run(spec, reg_dir, [*base, *REGISTRATIONS[variant], *stop_after("Register", "SliceMatch")], prefix_dir, "Register")
        out.runs.append(_record(f"reg_{variant}", result, summary))
        scores = _registration_scores(variant, summary, _completed(summary, "Register"))
        out.registration[variant] = scores
        if scores.ok:
            reg_dirs[variant] = reg_dir
    return reg_dirs


def _run_targets(spec: TrialSpec, folder: Path, base: list[str], reg_dirs: dict[str, Path], n_targets: int, out: TrialResult) -> None:
    """3. SliceMatch, Image (one frame per target, at r_x) and Lift, once per method."""
    if not spec.targets:
        return
    image_set = ["states.Image.params.eps_mm=0", "states.Image.params.save_png=true"]
    for name in spec.methods:
        m = METHODS[name]
        if m.registration not in reg_dirs:
            out.targets[name] = _missed(name, n_targets)
            continue
        tgt_dir = folder / f"tgt_{name}"
        result, summary = _engine_run(
            spec, tgt_dir, [*base, *REGISTRATIONS[m.registration], *m.slice_match, *image_set], reg_dirs[m.registration], "SliceMatch"
        )
        out.runs.append(_record(f"tgt_{name}", result, summary))
        out.targets[name] = _target_scores(name, tgt_dir, summary, result.outcome == "success", n_targets)


def _missed(method: str, n: int) -> TargetScores:
    return TargetScores(method=method, ok=False, success=[0.0] * len(EPS_CURVE_MM), targets=[TargetScore(index=i) for i in range(n)])


def _overlap(metrics: Any) -> dict[str, float] | None:
    return {k: float(getattr(metrics, k)) for k in ("precision", "recall", "dice")} if metrics is not None else None


def _registration_scores(variant: str, summary: Summary, ok: bool) -> RegistrationScores:
    reg = summary.section("registration", ScoredRegistration)
    scores = RegistrationScores(variant=variant, ok=ok, wall_s=float(summary.wall_s or 0.0))
    if reg is None:
        return scores
    scores.method, scores.quality, scores.attempts = reg.method, reg.quality, reg.attempt
    scores.before, scores.after, scores.at_truth = _overlap(reg.before), _overlap(reg.after), _overlap(reg.at_truth)
    if reg.tre_mm is not None:
        scores.tre_median_mm, scores.tre_p90_mm, scores.tre_per_target_mm = reg.tre_mm.median, reg.tre_mm.p90, list(reg.tre_mm.per_target)
    if reg.tre_probe_mm is not None:
        p = reg.tre_probe_mm
        scores.tre_probe_median_mm, scores.tre_probe_p90_mm, scores.tre_probe_per_target_mm = p.median, p.p90, list(p.per_target)
    if reg.calibration_error_mm is not None:
        scores.calibration_error_per_target_mm = list(reg.calibration_error_mm.per_target)
    return scores


def _target_scores(method: str, run_dir: Path, summary: Summary, ok: bool, n: int) -> TargetScores:
    """Per target: the true plane distance of the image at r_x (the one nearest offset 0 in its
    poses.json) and whether the target was in that image's view, fan included (the truth observer's)."""
    targets = summary.section_list("targets", ScoredTarget) if ok else []
    if not targets:
        return _missed(method, n)
    scores = []
    for t in targets:
        poses = json.loads((run_dir / "images" / f"target_{t.index:03d}" / "poses.json").read_text())
        # a target Image could not reach (no skin under the map: `unreached`) has no image: missed
        k = min(range(len(poses)), key=lambda i: abs(poses[i]["offset_mm"])) if poses else None
        distance_mm: float | None = None
        inside = False
        if k is not None and k < len(t.true_plane_distance_mm) and k < len(t.true_in_view):
            distance_mm, inside = t.true_plane_distance_mm[k], t.true_in_view[k]
        scores.append(
            TargetScore(
                index=t.index,
                plane_distance_mm=distance_mm,
                inside=inside,
                plane_error_mm=t.plane_error_mm,
                registration_error_mm=t.registration_error_mm,
                registration_error_probe_mm=t.registration_error_probe_mm,
                error_mm=t.error_mm,
            )
        )
    return TargetScores(
        method=method,
        ok=True,
        success=success_curve([s.plane_distance_mm for s in scores], [s.inside for s in scores]),
        targets=scores,
        wall_s=float(summary.wall_s or 0.0),
    )


def finite(values: list[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(v)]
