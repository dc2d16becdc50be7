"""Plan the trials, run them (in parallel processes, cached), aggregate, write the outputs.

Every trial is deterministic from its seed, so the results do not depend on ``--workers`` or
on which trials came from the cache. A finished trial's ``result.json`` (with the spec it
was run for) sits in ``OUT/trials/seed_NNNN/``; an interrupted evaluation resumes by reusing
those whose spec matches.
"""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator

from liverfsm.eval.aggregate import EvalResults, aggregate
from liverfsm.eval.methods import DEFAULT_METHODS, METHODS
from liverfsm.eval.trial import TrialResult, TrialSpec, run_trial

RESULT_FILE = "result.json"


def default_mission() -> Path:
    """missions/liver_followup.yaml of this checkout (the package is installed editable)."""
    return Path(__file__).resolve().parents[2] / "missions" / "liver_followup.yaml"


class EvalConfig(BaseModel):
    """What ``liverfsm eval`` was asked for."""

    model_config = ConfigDict(extra="forbid")

    experiments: list[str] = Field(default_factory=lambda: ["segmentation", "registration", "targets"])
    trials: int = Field(10, ge=1, le=1000, description="segmentation / registration trials (paper: 10)")
    target_trials: int = Field(5, ge=1, le=1000, description="target-imaging trials, at most `trials` (paper: 5)")
    targets: int = Field(100, ge=1, le=100, description="targets per trial on the 10 x 10 grid (paper: 100)")
    seed: int = Field(0, ge=0)
    profile: str = "bench"
    methods: list[str] | None = None
    workers: int = Field(2, ge=1, le=64)
    out: Path = Path("logs/eval")
    mission: str | None = None
    overrides: list[str] = Field(default_factory=list)
    plots: bool = True
    fresh: bool = False
    report_only: bool = Field(False, description="aggregate the cached trials only (an unfinished evaluation's report)")
    doc: Path | None = Field(None, description="also write the report (without plots) here, e.g. docs/evaluation.md")
    command: str | None = Field(None, description="the command line, quoted in the --doc report")

    @field_validator("experiments")
    @classmethod
    def _known_experiments(cls, value: list[str]) -> list[str]:
        bad = sorted(set(value) - {"segmentation", "registration", "targets"})
        if bad or not value:
            raise ValueError(f"unknown experiment(s) {', '.join(bad) or '(none given)'}: expected segmentation, registration, targets")
        return value

    @field_validator("methods")
    @classmethod
    def _known_methods(cls, value: list[str] | None) -> list[str] | None:
        if value is not None:
            bad = sorted(set(value) - set(METHODS))
            if bad or not value:
                raise ValueError(f"unknown method(s) {', '.join(bad) or '(none given)'}: expected {', '.join(METHODS)}")
        return value

    def method_names(self) -> list[str]:
        return list(self.methods or DEFAULT_METHODS)

    def specs(self) -> list[TrialSpec]:
        """One spec per trial; target trials first (they are the longest)."""
        mission = str(Path(self.mission).resolve()) if self.mission else str(default_mission())
        n_target = min(self.trials, self.target_trials) if "targets" in self.experiments else 0
        specs = [
            TrialSpec(
                seed=self.seed + t,
                profile=self.profile,
                mission=mission,
                segmentation="segmentation" in self.experiments,
                registration="registration" in self.experiments,
                targets=t < n_target,
                n_targets=self.targets,
                methods=self.method_names(),
                overrides=self.overrides,
            )
            for t in range(self.trials if ({"segmentation", "registration"} & set(self.experiments)) else n_target)
        ]
        return sorted(specs, key=lambda s: (not s.targets, s.seed))


def _trial_dir(out: Path, spec: TrialSpec) -> Path:
    return out / "trials" / f"seed_{spec.seed:04d}"


def _cached(out: Path, spec: TrialSpec) -> TrialResult | None:
    path = _trial_dir(out, spec) / RESULT_FILE
    if not path.exists():
        return None
    try:
        result = TrialResult.model_validate_json(path.read_text())
    except ValueError:
        return None
    return result if result.spec == spec else None


def _worker_init(threads: int) -> None:
    """Cap each worker's threads so N workers share the cores instead of fighting for them."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        import SimpleITK as sitk

        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(threads)
    except ImportError:
        pass
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:
        pass


def _run_one(spec_json: str, out: str) -> str:
    spec = TrialSpec.model_validate_json(spec_json)
    folder = _trial_dir(Path(out), spec)
    result = run_trial(spec, folder)
    (folder / RESULT_FILE).write_text(result.model_dump_json(indent=1))
    return result.model_dump_json()


class _Progress:
    """One line on stderr: trials done, elapsed and estimated remaining time."""

    def __init__(self, total: int, cached: int) -> None:
        self.total, self.done, self.t0 = total, cached, time.monotonic()
        self.fresh = 0
        self.show()

    def step(self, label: str) -> None:
        self.done += 1
        self.fresh += 1
        self.show(label)

    def show(self, label: str = "") -> None:
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = f", ~{elapsed / self.fresh * left:.0f} s left" if self.fresh and left else ""
        sys.stderr.write(f"\reval [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} trials, {elapsed:.0f} s{eta} {label:<14}")
        if self.done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def run_trials(config: EvalConfig) -> list[TrialResult]:
    """Every planned trial's result, from the cache or run now (``config.workers`` at a time)."""
    out = config.out
    specs = config.specs()
    results: dict[int, TrialResult] = {}
    todo: list[TrialSpec] = []
    for spec in specs:
        hit = None if config.fresh else _cached(out, spec)
        if hit is not None:
            results[spec.seed] = hit
        else:
            todo.append(spec)
    if config.report_only:
        return [results[s.seed] for s in sorted(specs, key=lambda s: s.seed) if s.seed in results]
    progress = _Progress(len(specs), len(results))
    if todo and config.workers == 1:
        for spec in todo:
            results[spec.seed] = TrialResult.model_validate_json(_run_one(spec.model_dump_json(), str(out)))
            progress.step(f"seed {spec.seed}")
    elif todo:
        threads = max(1, (os.cpu_count() or 2) // config.workers)
        with ProcessPoolExecutor(max_workers=config.workers, mp_context=get_context("spawn"), initializer=_worker_init, initargs=(threads,)) as pool:
            futures = {pool.submit(_run_one, spec.model_dump_json(), str(out)): spec for spec in todo}
            for future in as_completed(futures):
                spec = futures[future]
                results[spec.seed] = TrialResult.model_validate_json(future.result())
                progress.step(f"seed {spec.seed}")
    return [results[s.seed] for s in sorted(specs, key=lambda s: s.seed)]


def run_evaluation(config: EvalConfig) -> EvalResults:
    """Run (or reuse) the trials, then write results.json, report.md and the plots."""
    from liverfsm.eval.report import write_plots, write_report

    t0 = time.monotonic()
    config.out.mkdir(parents=True, exist_ok=True)
    trials = run_trials(config)
    results = aggregate(config.model_dump(mode="json"), trials, wall_s=time.monotonic() - t0, planned=len(config.specs()))
    (config.out / "results.json").write_text(results.model_dump_json(indent=1))
    plots = write_plots(results, config.out) if config.plots else []
    write_report(results, config.out / "report.md", plots)
    if config.doc is not None:
        write_report(results, config.doc, [], command=config.command)
    (config.out / "results.json").write_text(results.model_dump_json(indent=1))
    return results


def load_results(out: Path) -> EvalResults:
    return EvalResults.model_validate(json.loads((out / "results.json").read_text()))
