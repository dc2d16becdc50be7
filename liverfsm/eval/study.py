"""The study file of ``liverfsm sweep``: a base mission, the experiment, and axes of overrides.

A study is validated like a mission (every problem at ``file:line``, exit 2): its own keys by
the ``Study`` model, then every point's overrides by loading the mission with them, each
problem located at the study line that gave the value. Each point is an evaluation
(runner.EvalConfig) whose trials are cached under ``OUT/points/<key>/``; the key digests the
mission's text, the profile and the overrides, and each trial's spec adds the seed and the
code version (EVAL_VERSION), so a grown study reuses every trial it already ran::

    study: {name: contact_force, description: the touchdown force against success}
    mission: liver_followup              # a packaged mission, or a file relative to this one
    experiments: [targets]
    trials: 4                            # seeds seed .. seed + trials - 1 on every point
    targets: 20
    profiles: [bench]                    # more than one: one more axis
    methods: [default]
    set: {states.Image.params.save_png: false}     # on every point
    axes:                                # name -> {override key: values}
      force: {states.Contact.params.target_force_n: [3, 5]}
      sweep:                             # several keys in one axis step together (zip)
        states.Acquire.params.length_mm: [40, 60]
        states.Acquire.params.step_mm: [0.5, 1.0]
    combine: grid                        # grid: every combination of the axes; zip: i-th with i-th
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from liverfsm.drivers.sim.profile_names import ProfileName
from liverfsm.eval.missions import find_mission, mission_ref
from liverfsm.eval.runner import EvalConfig, Experiments, ExecutorOptions, Methods
from liverfsm.mission import _validation_problems, load_mission
from liverfsm.yamlsource import Document, Problem, SourceError, apply_overrides, load_document

MAX_POINTS = 10_000
AXIS_NAME = r"^[A-Za-z][A-Za-z0-9_]*$"
PROFILE_AXIS = "profile"
# Study keys a --set on the study may create when the file leaves them out.
STUDY_SECTIONS = frozenset({"set", "axes"})


class StudyInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="names the default output folder logs/sweep/<name>")
    description: str = ""


class Study(BaseModel):
    """What a study file holds (the experiment's keys are ``liverfsm eval``'s)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    study: StudyInfo
    mission: str = Field("liver_followup", description="a packaged mission's name or a file, relative to the study file")
    experiments: Experiments = Field(default_factory=lambda: ["segmentation", "registration", "targets"])
    trials: int = Field(10, ge=1, le=1000, description="seeds per point")
    target_trials: int | None = Field(None, ge=1, le=1000, description="target-imaging trials per point (default: trials)")
    targets: int = Field(100, ge=1, le=100)
    seed: int = Field(0, ge=0)
    profiles: list[ProfileName] = Field(default_factory=lambda: ["bench"], min_length=1)
    methods: Methods = Field(None, description="default: the evaluation's default methods")
    set: dict[str, Any] = Field(default_factory=dict, description="mission overrides on every point: dotted key -> value")
    axes: dict[str, dict[str, list[Any]]] = Field(min_length=1, description="axis name -> {dotted key: values}; keys of one axis zip")
    combine: Literal["grid", "zip"] = "grid"


def override_text(key: str, value: Any) -> str:
    """``key=value`` as ``--set`` spells it (JSON is YAML flow style, so any value survives)."""
    return f"{key}={json.dumps(value)}"


@dataclass(frozen=True)
class Point:
    """One evaluation of the study: a profile and the overrides its axes' values give."""

    index: int
    profile: str
    values: dict[str, Any]  # axis name -> value (a mapping key -> value for an axis of several keys)
    overrides: list[str]  # base set, then the axes' in order
    origins: list[tuple[Any, ...]] = field(compare=False)  # the study path of each override

    def key(self, mission: str) -> str:
        """The point's cache folder name: a digest of the mission (with its text's digest), the profile and the overrides."""
        text = json.dumps({"mission": mission, "profile": self.profile, "overrides": self.overrides})
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def label(self) -> str:
        return ", ".join(f"{k}={show_value(v)}" for k, v in self.values.items())


def _short(key: str) -> str:
    """states.HVSearch.params.area_threshold_px -> HVSearch.area_threshold_px"""
    parts = key.split(".")
    if parts[0] == "states" and len(parts) > 3 and parts[2] == "params":
        parts = [parts[1], *parts[3:]]
    return ".".join(parts)


def show_value(value: Any) -> str:
    if isinstance(value, dict):
        return "(" + ", ".join(f"{_short(k)}={show_value(v)}" for k, v in value.items()) + ")"
    return json.dumps(value) if not isinstance(value, str) else value


@dataclass
class LoadedStudy:
    """A study that passed every check."""

    document: Document
    model: Study
    mission_path: Path
    mission: str  # mission_ref: package name or path, with the text's digest
    points: list[Point]

    @property
    def name(self) -> str:
        return self.model.study.name

    def axis_names(self) -> list[str]:
        return ([PROFILE_AXIS] if len(self.model.profiles) > 1 else []) + list(self.model.axes)

    def config(self, point: Point, out: Path, options: ExecutorOptions) -> EvalConfig:
        """The point's evaluation, cached in ``out/points/<key>``."""
        m = self.model
        return EvalConfig(
            experiments=m.experiments,
            trials=m.trials,
            target_trials=m.target_trials or m.trials,
            targets=m.targets,
            seed=m.seed,
            profile=point.profile,
            methods=m.methods,
            mission=str(self.mission_path),
            overrides=point.overrides,
            out=out / "points" / point.key(self.mission),
            plots=False,
            **options.model_dump(),
        )


def load_study(path: str | Path, overrides: list[str] | None = None) -> LoadedStudy:
    """Read, override (``--set`` on the study's own keys) and check a study; SourceError with every problem."""
    doc = load_document(path)
    if overrides:
        apply_overrides(doc, overrides, creatable=STUDY_SECTIONS)
    if not isinstance(doc.data, dict):
        raise SourceError([Problem(f"{doc.file}:1", "", "a study file must be a mapping at the top level")])
    try:
        model = Study.model_validate(doc.data)
    except ValidationError as exc:
        raise SourceError(_validation_problems(doc, exc, ())) from None
    problems: list[Problem] = []
    try:
        mission_path = find_mission(model.mission, relative_to=Path(path).resolve().parent)
    except FileNotFoundError as exc:
        raise SourceError([doc.problem(("mission",), str(exc))]) from None
    from liverfsm.eval.sweep import SweepRow  # results.csv's own columns (sweep imports this module)

    for name, keys in model.axes.items():
        if not re.match(AXIS_NAME, name) or name in SweepRow.model_fields:
            problems.append(doc.problem(("axes", name), f"an axis name must match {AXIS_NAME} and not be one of results.csv's columns ({', '.join(SweepRow.model_fields)})"))
        if not keys:
            problems.append(doc.problem(("axes", name), "an axis needs at least one key with its values"))
        lengths = {len(v) for v in keys.values()}
        if 0 in lengths:
            problems.append(doc.problem(("axes", name), "an axis needs at least one value"))
        elif len(lengths) > 1:
            problems.append(doc.problem(("axes", name), f"the keys of one axis step together, so they need as many values each (got {', '.join(str(len(v)) for v in keys.values())})"))
    if model.combine == "zip" and len({len(next(iter(k.values()), [])) for k in model.axes.values()}) > 1:
        problems.append(doc.problem(("combine",), "zip takes the i-th value of every axis: the axes need as many values each"))
    if problems:
        raise SourceError(problems)
    points = _points(model)
    if len(points) > MAX_POINTS:
        raise SourceError([doc.problem(("axes",), f"{len(points)} points: at most {MAX_POINTS}")])
    _check_points(doc, model, mission_path, points)
    return LoadedStudy(doc, model, mission_path, mission_ref(mission_path), points)


Given = list[tuple[str, tuple[Any, ...]]]  # overrides with the study path of each


def _base(model: Study) -> Given:
    return [(override_text(k, v), ("set", k)) for k, v in model.set.items()]


def _axis_step(model: Study, name: str, i: int) -> Given:
    """The overrides of axis ``name``'s i-th value (one per key of the axis)."""
    return [(override_text(k, v[i]), ("axes", name, k, i)) for k, v in model.axes[name].items()]


def _points(model: Study) -> list[Point]:
    """Every point: profiles x the axes, combined by grid (product) or zip."""
    base = _base(model)
    steps = [[(name, i) for i in range(len(next(iter(keys.values()))))] for name, keys in model.axes.items()]
    combos = itertools.product(*steps) if model.combine == "grid" else zip(*steps)
    points = []
    for profile, combo in itertools.product(model.profiles, list(combos)):
        values: dict[str, Any] = {PROFILE_AXIS: profile} if len(model.profiles) > 1 else {}
        given = list(base)
        for name, i in combo:
            keys = model.axes[name]
            values[name] = next(iter(keys.values()))[i] if len(keys) == 1 else {k: v[i] for k, v in keys.items()}
            given += _axis_step(model, name, i)
        points.append(Point(len(points), profile, values, [t for t, _ in given], [o for _, o in given]))
    return points


def _check_points(doc: Document, model: Study, mission_path: Path, points: list[Point]) -> None:
    """Load the mission with overrides; locate each problem at the study line that caused it.

    Each axis value alone first (with the base ``set``), so that one bad value does not hide
    another's problems; then, if all are good, every point's combination.
    """
    singles = [[*_base(model), *_axis_step(model, name, i)] for name, keys in model.axes.items() for i in range(len(next(iter(keys.values()))))]
    for batch in ([Point(-1, "", {}, [t for t, _ in g], [o for _, o in g]) for g in singles], points):
        seen: dict[str, Problem] = {}
        checked: set[tuple[str, ...]] = set()
        for point in batch:
            if tuple(point.overrides) in checked:  # profiles repeat the same overrides
                continue
            checked.add(tuple(point.overrides))
            try:
                load_mission(mission_path, point.overrides)
            except SourceError as exc:
                for problem in exc.problems:
                    located = _locate(doc, point, problem)
                    seen.setdefault(located.format(), located)
        if seen:
            raise SourceError(list(seen.values()))


def _locate(doc: Document, point: Point, problem: Problem) -> Problem:
    """A mission problem caused by override n of ``point`` -> the study line of that override."""
    for n, (text, origin) in enumerate(zip(point.overrides, point.origins), start=1):
        if problem.where == f"--set #{n}" or problem.where.endswith(f"(--set {text})"):
            message = problem.message.replace(f" (from --set {text})", "")
            return Problem(doc.where(origin), problem.path, f"{message} (--set {text})")
    return problem
