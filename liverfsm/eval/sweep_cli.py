"""``liverfsm sweep STUDY.yaml``: an evaluation at every point of a study's axes of overrides."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from liverfsm.engine import EXIT_BAD_INPUT
from liverfsm.eval.cli import add_executor_args, executor_options, ray_problem

if TYPE_CHECKING:
    from liverfsm.eval.runner import ExecutorOptions
    from liverfsm.eval.study import LoadedStudy


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` command (entry point ``liverfsm.commands: sweep``)."""
    p = subparsers.add_parser(
        "sweep",
        help="evaluate a mission at every point of a study's axes of --set overrides",
        description=(
            "A study file names a base mission, the experiment, seeds, profiles and axes of mission overrides; every "
            "point is an evaluation whose trials run on the executor. Writes results.csv, report.md and PNG plots to "
            "--out; trials are cached under --out/points/, so a grown or interrupted study runs only what is missing. "
            "See docs/sweeps.md."
        ),
    )
    p.add_argument("study", help="study YAML file")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[], help="override a value of the study file (dotted path, YAML value); repeatable")
    p.add_argument("--out", default=None, help="output directory (default logs/sweep/<study name>)")
    p.add_argument("--dry-run", action="store_true", help="print the points and the trial count, run nothing")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--fresh", action="store_true", help="rerun trials even when cached")
    p.add_argument("--report-only", action="store_true", help="write the outputs from the cached trials, run nothing")
    add_executor_args(p)
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from liverfsm.eval.runner import ExecutorOptions
    from liverfsm.eval.study import load_study
    from liverfsm.eval.sweep import run_sweep

    study = load_study(args.study, list(args.set))  # SourceError: located problems, exit 2 (liverfsm.cli)
    out = Path(args.out) if args.out else Path("logs") / "sweep" / study.name
    options = ExecutorOptions(**executor_options(args))
    if args.dry_run:
        print_plan(study, out, options, args.fresh)
        return 0
    problem = ray_problem(args)
    if problem:
        print(f"liverfsm sweep: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    command = " ".join(shlex.quote(a) for a in ["liverfsm", "sweep", *sys.argv[2:]]) if sys.argv[1:2] == ["sweep"] else None
    summary = run_sweep(study, out, options, plots=not args.no_plots, fresh=args.fresh, report_only=args.report_only, command=command)
    print(f"wrote {out / 'results.csv'} and {out / 'report.md'}: {summary.points} points, {summary.trials_run} trials run, "
          f"{summary.trials_cached} from the cache ({summary.wall_s:.0f} s)")
    return 0


def print_plan(study: LoadedStudy, out: Path, options: ExecutorOptions, fresh: bool) -> None:
    """--dry-run: the points, their trials and how many the cache holds."""
    from liverfsm.eval.sweep import plan

    plans = plan(study, out, options, fresh)
    total = sum(len(p.specs) for p in plans)
    todo = sum(len(p.todo) for p in plans)
    print(f"study {study.name} ({study.document.file}): mission {study.mission}")
    print(f"{len(plans)} points x {study.model.trials} seeds = {total} trials: {total - todo} cached, {todo} to run (in {out})")
    for p in plans:
        print(f"  point {p.point.index:>3}  {p.point.label() or '(base)'}  [{len(p.specs) - len(p.todo)}/{len(p.specs)} cached, points/{p.config.out.name}]")
