"""From per-trial results to the figures the paper reports (results.json).

Success rates are averaged over trials with the best and worst trial beside them (the
paper's table and band). Registration and segmentation scores are means over trials (the
paper's "Avg."). Errors in mm (TRE at the targets, target-plane error after slice matching)
are pooled over all targets of all trials: median and 90th percentile.
"""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from liverfsm.eval.success import EPS_CURVE_MM, HEADLINE_EPS_MM
from liverfsm.eval.trial import TrialResult, finite


class Spread(BaseModel):
    mean: float | None
    min: float | None
    max: float | None
    n: int


class SuccessSummary(BaseModel):
    method: str
    trials: int
    trials_completed: int
    eps_mm: list[float]
    mean: list[float] = Field(description="fraction found at each eps, mean over trials")
    best: list[float]
    worst: list[float]
    headline: dict[str, Spread] = Field(description="eps (mm, as text) -> success in percent over trials")
    tre_median_mm: float | None
    tre_p90_mm: float | None
    tre_probe_median_mm: float | None = Field(None, description="TRE against where the calibrated probe sees the target")
    tre_probe_p90_mm: float | None = None
    plane_error_median_mm: float | None = Field(description="|r_x - p_x| after slice matching")
    plane_error_p90_mm: float | None
    plane_errors_mm: list[float] = Field(default_factory=list, description="pooled, for the plots")
    tre_mm: list[float] = Field(default_factory=list, description="pooled, for the plots")
    transfer_peak_force_n: float | None = Field(
        None, description="highest zeroed contact force during the moves between points of the method's runs and their prefix"
    )


class RegistrationSummary(BaseModel):
    variant: str
    trials: int
    trials_ok: int
    before: dict[str, Spread]
    after: dict[str, Spread]
    at_truth: dict[str, Spread] = Field(default_factory=dict, description="overlap under the true mapping (the twin's ceiling)")
    tre_median_mm: float | None
    tre_p90_mm: float | None
    tre_probe_median_mm: float | None = None
    tre_probe_p90_mm: float | None = None
    calibration_error_median_mm: float | None = Field(None, description="the TRE of the true mapping: the probe's calibration error")
    calibration_error_p90_mm: float | None = None


class SegmentationSummary(BaseModel):
    model: str
    kind: str
    trials: int
    frames: int
    precision: Spread
    recall: Spread
    dice: Spread


class Durations(BaseModel):
    """Simulated seconds per state (median over trials) and wall seconds per trial."""

    states_s: dict[str, float]
    per_method_s: dict[str, dict[str, float]]
    states_wall_s: dict[str, float] = Field(default_factory=dict, description="wall seconds per state (median), same keys")
    per_method_wall_s: dict[str, dict[str, float]] = Field(default_factory=dict)
    trial_wall_s: Spread
    trials_wall_sum_s: float = 0.0


class MissionSummary(BaseModel):
    """The mission experiment: the mission as it ships, whole, once per trial."""

    runs: int
    completed: int
    mission_time_s: Spread = Field(description="simulated seconds, Contact to the end, of the runs that completed")
    median_s: float | None = None
    states_s: dict[str, float] = Field(default_factory=dict, description="simulated seconds per state, median over the completed runs")
    states_wall_s: dict[str, float] = Field(default_factory=dict)
    targets: int = 0
    found: int = 0


class EvalResults(BaseModel):
    config: dict[str, Any]
    versions: dict[str, str]
    profile: str
    seeds: list[int]
    target_seeds: list[int]
    segmenter: dict[str, str]
    segmentation: list[SegmentationSummary]
    registration: dict[str, RegistrationSummary]
    targets: dict[str, SuccessSummary]
    durations: Durations
    mission: MissionSummary | None = None
    trials: list[TrialResult]
    planned_trials: int = Field(0, description="trials the configuration asks for (more than len(trials) in a --report-only report)")
    wall_s: float
    cpu_s: float | None = Field(None, description="CPU seconds of all trials run (None if a cached trial lacks it)")


def spread(values: list[float | None]) -> Spread:
    v = finite(values)
    if not v:
        return Spread(mean=None, min=None, max=None, n=0)
    return Spread(mean=float(np.mean(v)), min=float(np.min(v)), max=float(np.max(v)), n=len(v))


def _pct(values: list[float], q: float) -> float | None:
    v = finite(values)  # type: ignore[arg-type]
    return float(np.percentile(v, q)) if v else None


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("liverfsm", "numpy", "scipy", "SimpleITK", "torch", "opencv-python-headless"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    try:
        root = Path(__file__).resolve().parents[2]
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5).stdout.strip()
        if commit:
            out["git"] = commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _success(method: str, trials: list[TrialResult]) -> SuccessSummary:
    rows = [t.targets[method] for t in trials if method in t.targets]
    curves = np.array([r.success for r in rows]) if rows else np.full((0, len(EPS_CURVE_MM)), np.nan)
    eps = list(EPS_CURVE_MM)
    headline = {}
    for e in HEADLINE_EPS_MM:
        k = eps.index(e)
        headline[f"{e:g}"] = spread([100.0 * c for c in curves[:, k].tolist()])
    tre = [s.registration_error_mm for r in rows for s in r.targets]
    tre_probe = [s.registration_error_probe_mm for r in rows for s in r.targets]
    plane = [s.plane_error_mm for r in rows for s in r.targets]
    peaks = [run.transfer_peak_force_n for t in trials if method in t.targets for run in t.runs if run.name in ("prefix", f"tgt_{method}")]
    return SuccessSummary(
        method=method,
        trials=len(rows),
        trials_completed=sum(r.ok for r in rows),
        eps_mm=eps,
        mean=curves.mean(axis=0).tolist() if len(rows) else [],
        best=curves.max(axis=0).tolist() if len(rows) else [],
        worst=curves.min(axis=0).tolist() if len(rows) else [],
        headline=headline,
        tre_median_mm=_pct(tre, 50),  # type: ignore[arg-type]
        tre_p90_mm=_pct(tre, 90),  # type: ignore[arg-type]
        tre_probe_median_mm=_pct(tre_probe, 50),  # type: ignore[arg-type]
        tre_probe_p90_mm=_pct(tre_probe, 90),  # type: ignore[arg-type]
        plane_error_median_mm=_pct(plane, 50),  # type: ignore[arg-type]
        plane_error_p90_mm=_pct(plane, 90),  # type: ignore[arg-type]
        plane_errors_mm=finite(plane),
        tre_mm=finite(tre),
        transfer_peak_force_n=max(finite(peaks), default=None),
    )


def _registration(variant: str, trials: list[TrialResult]) -> RegistrationSummary:
    rows = [t.registration[variant] for t in trials if variant in t.registration]
    keys = ("precision", "recall", "dice")
    tre = [e for r in rows for e in r.tre_per_target_mm]
    tre_probe = [e for r in rows for e in r.tre_probe_per_target_mm]
    calibration = [e for r in rows for e in r.calibration_error_per_target_mm]
    return RegistrationSummary(
        variant=variant,
        trials=len(rows),
        trials_ok=sum(r.ok for r in rows),
        before={k: spread([r.before[k] if r.before else None for r in rows]) for k in keys},
        after={k: spread([r.after[k] if r.after else None for r in rows]) for k in keys},
        at_truth={k: spread([r.at_truth[k] if r.at_truth else None for r in rows]) for k in keys},
        tre_median_mm=_pct(tre, 50),
        tre_p90_mm=_pct(tre, 90),
        tre_probe_median_mm=_pct(tre_probe, 50),
        tre_probe_p90_mm=_pct(tre_probe, 90),
        calibration_error_median_mm=_pct(calibration, 50),
        calibration_error_p90_mm=_pct(calibration, 90),
    )


def _segmentation(trials: list[TrialResult]) -> list[SegmentationSummary]:
    out = []
    for model in ("full", "branch"):
        rows = [s for t in trials for s in t.segmentation if s.model == model]
        if not rows:
            continue
        out.append(
            SegmentationSummary(
                model=model,
                kind=rows[0].kind,
                trials=len(rows),
                frames=sum(r.frames for r in rows),
                precision=spread([r.precision for r in rows]),
                recall=spread([r.recall for r in rows]),
                dice=spread([r.dice for r in rows]),
            )
        )
    return out


def _durations(trials: list[TrialResult], methods: list[str]) -> Durations:
    states: dict[str, list[float]] = {}
    per_method: dict[str, dict[str, list[float]]] = {}
    states_wall: dict[str, list[float]] = {}
    per_method_wall: dict[str, dict[str, list[float]]] = {}
    for t in trials:
        for run in t.runs:
            for s in run.states:
                if s.duration_s is None or s.name in ("Hold", "SafeRetract"):
                    continue
                if run.name == "prefix":
                    states.setdefault(s.name, []).append(s.duration_s)
                    states_wall.setdefault(s.name, []).append(s.wall_s or 0.0)
                if run.name.startswith("reg_") or run.name.startswith("tgt_"):
                    per_method.setdefault(run.name, {}).setdefault(s.name, []).append(s.duration_s)
                    per_method_wall.setdefault(run.name, {}).setdefault(s.name, []).append(s.wall_s or 0.0)

    def med(d: dict[str, list[float]]) -> dict[str, float]:
        return {k: float(np.median(v)) for k, v in d.items()}

    return Durations(
        states_s=med(states),
        per_method_s={run: med(d) for run, d in per_method.items()},
        states_wall_s=med(states_wall),
        per_method_wall_s={run: med(d) for run, d in per_method_wall.items()},
        trial_wall_s=spread([t.wall_s for t in trials]),
        trials_wall_sum_s=float(sum(t.wall_s for t in trials)),
    )


def _mission(trials: list[TrialResult]) -> MissionSummary | None:
    ran = [(t, t.mission) for t in trials if t.mission is not None]
    if not ran:
        return None
    states: dict[str, list[float]] = {}
    walls: dict[str, list[float]] = {}
    for t, m in ran:
        for s in (s for run in t.runs if run.name == "mission" and m.ok for s in run.states):
            if s.duration_s is not None:
                states.setdefault(s.name, []).append(s.duration_s)
                walls.setdefault(s.name, []).append(s.wall_s or 0.0)
    times = finite([m.mission_time_s for _, m in ran if m.ok])
    return MissionSummary(
        runs=len(ran),
        completed=sum(1 for _, m in ran if m.ok),
        mission_time_s=spread(list(times)),
        median_s=float(np.median(times)) if times else None,
        states_s={k: float(np.median(v)) for k, v in states.items()},
        states_wall_s={k: float(np.median(v)) for k, v in walls.items()},
        targets=sum(m.targets for _, m in ran),
        found=sum(m.found for _, m in ran),
    )


def aggregate(config: dict[str, Any], trials: list[TrialResult], wall_s: float, planned: int = 0) -> EvalResults:
    methods = list(config.get("methods") or [])
    if not methods and trials:
        methods = trials[0].spec.methods
    target_trials = [t for t in trials if t.spec.targets]
    variants: list[str] = []
    for t in trials:
        for v in t.registration:
            if v not in variants:
                variants.append(v)
    return EvalResults(
        config=config,
        versions=versions(),
        profile=str(config.get("profile")),
        seeds=[t.spec.seed for t in trials],
        target_seeds=[t.spec.seed for t in target_trials],
        segmenter=trials[0].segmenter if trials else {},
        segmentation=_segmentation([t for t in trials if t.spec.segmentation]),
        registration={v: _registration(v, [t for t in trials if t.spec.registration or t.spec.targets]) for v in variants},
        targets={m: _success(m, target_trials) for m in methods} if target_trials else {},
        durations=_durations(trials, methods),
        mission=_mission(trials),
        trials=trials,
        planned_trials=planned or len(trials),
        wall_s=wall_s,
        cpu_s=sum(t.cpu_s for t in trials) if trials and all(t.cpu_s is not None for t in trials) else None,
    )
