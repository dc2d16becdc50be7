"""Plan the trials, run them (on an executor, cached), aggregate, write the outputs.

Every trial is deterministic from its seed, so the results do not depend on the executor,
``--workers`` or which trials came from the cache. The executor is a seam: the same
``run_job`` runs each trial in this process, in a local process pool, or as a Ray task
(liverfsm/eval/ray_executor.py); the driver writes each trial's ``result.json`` (with the spec
it was run for: the cache key) into ``OUT/trials/seed_NNNN/`` as it arrives, so an interrupted
evaluation resumes, whichever executor ran it, by reusing those whose spec matches.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from liverfsm.eval.aggregate import EvalResults, aggregate
from liverfsm.eval.methods import DEFAULT_METHODS, METHODS
from liverfsm.eval.missions import DEFAULT_MISSION, find_mission, localize, mission_ref, packaged_missions_dir, ref_path
from liverfsm.eval.trial import EVAL_VERSION, TrialResult, TrialSpec, run_trial, shipped_weights

RESULT_FILE = "result.json"
MARKER_FILE = ".driver-marker"  # a Ray worker that reads the driver's token here shares its files


def default_mission() -> Path:
    """The packaged missions/liver_followup.yaml (found through the installed package)."""
    return packaged_missions_dir() / DEFAULT_MISSION


class ExecutorOptions(BaseModel):
    """Where the trials run: this process or a local process pool, or Ray tasks (a local Ray or a cluster)."""

    model_config = ConfigDict(extra="forbid")

    executor: Literal["local", "ray"] = "local"
    workers: int = Field(2, ge=1, le=64, description="trials at a time: local processes, or the CPUs of the local Ray it starts")
    ray_address: str | None = Field(None, description="ray: a running cluster's address (`ray start --head`); none starts a local Ray")
    cpus_per_trial: int = Field(1, ge=1, le=64, description="ray: CPUs each trial task declares, and its torch / ITK threads")
    retries: int = Field(3, ge=0, le=20, description="ray: reruns of a trial whose worker process or node died")


def check_experiments(value: list[str]) -> list[str]:
    bad = sorted(set(value) - {"segmentation", "registration", "targets", "mission", "robustness"})
    if bad or not value:
        raise ValueError(
            f"unknown experiment(s) {', '.join(bad) or '(none given)'}: expected segmentation, registration, targets, mission, robustness"
        )
    return value


def check_methods(value: list[str] | None) -> list[str] | None:
    if value is not None:
        bad = sorted(set(value) - set(METHODS))
        if bad or not value:
            raise ValueError(f"unknown method(s) {', '.join(bad) or '(none given)'}: expected {', '.join(METHODS)}")
    return value


Experiments = Annotated[list[str], AfterValidator(check_experiments)]
"""A list of the evaluation's experiments, checked (the eval config and the study file share it)."""
Methods = Annotated[list[str] | None, AfterValidator(check_methods)]
"""A list of methods, checked; None: the default methods."""


class EvalConfig(ExecutorOptions):
    """What ``liverfsm eval`` was asked for."""

    experiments: Experiments = Field(default_factory=lambda: ["segmentation", "registration", "targets", "mission"])
    trials: int = Field(10, ge=1, le=1000, description="segmentation / registration trials (paper: 10)")
    target_trials: int = Field(5, ge=1, le=1000, description="target-imaging trials, at most `trials` (paper: 5)")
    targets: int = Field(100, ge=1, le=100, description="targets per trial on the 10 x 10 grid (paper: 100)")
    seed: int = Field(0, ge=0)
    profile: str = "bench"
    methods: Methods = None
    out: Path = Path("logs/eval")
    mission: str | None = Field(None, description="a mission file or a packaged mission's name (default liver_followup)")
    overrides: list[str] = Field(default_factory=list)
    plots: bool = True
    fresh: bool = False
    report_only: bool = Field(False, description="aggregate the cached trials only (an unfinished evaluation's report)")
    doc: Path | None = Field(None, description="also write the report (without plots) here, e.g. docs/evaluation.md")
    command: str | None = Field(None, description="the command line, quoted in the --doc report")

    def method_names(self) -> list[str]:
        return list(self.methods or DEFAULT_METHODS)

    def specs(self) -> list[TrialSpec]:
        """One spec per trial; target trials first (they are the longest)."""
        mission = mission_ref(find_mission(self.mission) if self.mission else default_mission())
        n_target = min(self.trials, self.target_trials) if "targets" in self.experiments else 0
        weights = shipped_weights()
        specs = [
            TrialSpec(
                seed=self.seed + t,
                profile=self.profile,
                mission=mission,
                segmentation="segmentation" in self.experiments,
                registration="registration" in self.experiments,
                targets=t < n_target,
                n_targets=self.targets,
                mission_run="mission" in self.experiments,
                methods=self.method_names(),
                overrides=self.overrides,
                weights=weights,
            )
            for t in range(self.trials if ({"segmentation", "registration", "mission", "robustness"} & set(self.experiments)) else n_target)
        ]
        return sorted(specs, key=lambda s: (not s.targets, s.seed))


def trial_dir(out: Path, spec: TrialSpec) -> Path:
    return out / "trials" / f"seed_{spec.seed:04d}"


def cached(out: Path, spec: TrialSpec) -> TrialResult | None:
    """The stored result of this exact spec (mission digest, overrides, seed, profile, version), if any."""
    path = trial_dir(out, spec) / RESULT_FILE
    if not path.exists():
        return None
    try:
        result = TrialResult.model_validate_json(path.read_text())
    except ValueError:
        return None
    return result if result.spec == spec else None


class TrialJob(BaseModel):
    """One trial as a worker receives it: the spec (the cache key), the mission's text, where to write."""

    spec: TrialSpec
    mission_text: str = Field(description="the driver's copy of the mission, for a node whose own copy differs or is absent")
    trial_dir: str = Field(description="OUT/trials/seed_NNNN (absolute) on the driver's file system")
    marker: str | None = Field(None, description="ray: the token the driver left in trial_dir; None: the worker shares the driver's files")


def make_job(out: Path, spec: TrialSpec) -> TrialJob:
    return TrialJob(spec=spec, mission_text=ref_path(spec.mission).read_text(encoding="utf-8"), trial_dir=str(trial_dir(out, spec).resolve()))


def worker_init(threads: int) -> None:
    """Cap a worker's threads so N workers share the cores instead of fighting for them."""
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


def _shares_files(folder: Path, marker: str) -> bool:
    try:
        return (folder / MARKER_FILE).read_text() == marker
    except OSError:
        return False


def run_job(job_json: str) -> str:
    """Run one trial wherever this is called (any executor's worker); the result's JSON.

    The trial writes into its ``trial_dir`` when this node sees the driver's files, else into a
    scratch folder removed afterwards (only the result travels back). The mission runs from
    this node's copy when its digest matches, else from the shipped text.
    """
    job = TrialJob.model_validate_json(job_json)
    if job.spec.version != EVAL_VERSION:
        raise RuntimeError(f"this node's liverfsm evaluates version {EVAL_VERSION}, the driver's {job.spec.version}: install the same liverfsm on every node")
    folder, scratch = Path(job.trial_dir), None
    if job.marker is not None and not _shares_files(folder, job.marker):
        scratch = Path(tempfile.mkdtemp(prefix="liverfsm-trial-"))
        folder = scratch / folder.name
    try:
        mission = localize(job.spec.mission, job.mission_text, folder)
        result = run_trial(job.spec.model_copy(update={"mission": str(mission)}), folder)
        return result.model_copy(update={"spec": job.spec}).model_dump_json()
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


def store(job: TrialJob, result_json: str) -> TrialResult:
    """Write a finished trial's result.json (whole or not at all) on the driver."""
    folder = Path(job.trial_dir)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MARKER_FILE).unlink(missing_ok=True)
    result = TrialResult.model_validate_json(result_json)
    tmp = folder / f".{RESULT_FILE}.tmp"
    tmp.write_text(result.model_dump_json(indent=1))
    tmp.replace(folder / RESULT_FILE)
    return result


class Progress:
    """One line on stderr: trials done, elapsed and estimated remaining time (any executor)."""

    def __init__(self, total: int, cached: int, label: str = "eval") -> None:
        self.total, self.done, self.t0, self.label = total, cached, time.monotonic(), label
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
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} trials, {elapsed:.0f} s{eta} {label:<14}")
        if self.done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def run_jobs(jobs: list[TrialJob], options: ExecutorOptions, progress: Progress) -> list[TrialResult]:
    """Run ``jobs`` on the chosen executor; each result is stored as it arrives (in arrival order)."""
    results: list[TrialResult] = []

    def finished(job: TrialJob, result_json: str) -> None:
        results.append(store(job, result_json))
        progress.step(f"seed {job.spec.seed}")

    if not jobs:
        return results
    if options.executor == "ray":
        from liverfsm.eval.ray_executor import run_on_ray

        run_on_ray(jobs, options, finished)
    elif options.workers == 1:
        for job in jobs:
            finished(job, run_job(job.model_dump_json()))
    else:
        threads = max(1, (os.cpu_count() or 2) // options.workers)
        with ProcessPoolExecutor(max_workers=options.workers, mp_context=get_context("spawn"), initializer=worker_init, initargs=(threads,)) as pool:
            futures = {pool.submit(run_job, job.model_dump_json()): job for job in jobs}
            for future in as_completed(futures):
                finished(futures[future], future.result())
    return results


def run_trials(config: EvalConfig) -> list[TrialResult]:
    """Every planned trial's result, from the cache or run now on ``config``'s executor."""
    out = config.out
    specs = config.specs()
    results: dict[int, TrialResult] = {}
    todo: list[TrialSpec] = []
    for spec in specs:
        hit = None if config.fresh else cached(out, spec)
        if hit is not None:
            results[spec.seed] = hit
        else:
            todo.append(spec)
    if config.report_only:
        return [results[s.seed] for s in sorted(specs, key=lambda s: s.seed) if s.seed in results]
    progress = Progress(len(specs), len(results))
    for result in run_jobs([make_job(out, spec) for spec in todo], config, progress):
        results[result.spec.seed] = result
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
    if "robustness" in config.experiments:
        from liverfsm.eval.robustness import robustness_markdown, run_robustness

        section = robustness_markdown(run_robustness(config.out, results.seeds, config.profile))
        for path in [config.out / "report.md", *([config.doc] if config.doc is not None else [])]:
            path.write_text(path.read_text() + "\n" + section)
    return results


def load_results(out: Path) -> EvalResults:
    return EvalResults.model_validate(json.loads((out / "results.json").read_text()))
