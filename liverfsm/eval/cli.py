"""``liverfsm eval``: the paper's three experiments on the digital twin, methods side by side."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from liverfsm.drivers.sim.profile_names import DEFAULT_PROFILE, PROFILE_NAMES
from liverfsm.engine import EXIT_BAD_INPUT

EXPERIMENTS = ("segmentation", "registration", "targets", "mission")


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def add_executor_args(p: argparse.ArgumentParser) -> None:
    """--executor, --workers, --ray-address, --cpus-per-trial, --retries: shared by eval and sweep."""
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: this machine's process pool; ray: Ray tasks (a local Ray, or the cluster at --ray-address)")
    p.add_argument("--workers", type=int, default=2,
                   help="trials at a time: local processes, or the CPUs of the local Ray --executor ray starts (results do not depend on it)")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="ray: a running cluster (`ray start --head` prints it; 'auto' finds one on this node)")
    p.add_argument("--cpus-per-trial", type=int, default=1, help="ray: CPUs each trial task declares (its torch / ITK threads)")
    p.add_argument("--retries", type=int, default=3, help="ray: reruns of a trial whose worker process or node died")


def executor_options(args: argparse.Namespace) -> dict[str, object]:
    return {"executor": args.executor, "workers": args.workers, "ray_address": args.ray_address,
            "cpus_per_trial": args.cpus_per_trial, "retries": args.retries}


def ray_problem(args: argparse.Namespace) -> str | None:
    """Why --executor ray cannot run here (Ray not installed), else None."""
    if args.executor != "ray":
        return None
    from liverfsm.eval.ray_executor import ray_missing

    return ray_missing()


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command (entry point ``liverfsm.commands: eval``)."""
    p = subparsers.add_parser(
        "eval",
        help="run the paper's experiments on the digital twin (methods side by side)",
        description=(
            "Segmentation and registration over --trials trials (64 acquired frames each), target imaging over "
            "--target-trials trials x --targets targets on the paper's 10 x 10 grid; every method on the same trials. "
            "Writes results.json, report.md and PNG plots to --out; finished trials are cached there."
        ),
    )
    p.add_argument(
        "--experiments", type=_csv, default=list(EXPERIMENTS),
        help="comma list of segmentation,registration,targets,mission (the default: the paper's three and the mission whole, "
        "with its own targets, per --trials seed) and robustness (registration from poor starts)",
    )
    p.add_argument("--trials", type=int, default=10, help="trials (seeds) of the segmentation and registration experiments (paper: 10)")
    p.add_argument("--target-trials", type=int, default=5, help="trials of the target-imaging experiment (paper: 5)")
    p.add_argument("--targets", type=int, default=100, help="targets per trial, spread over the 10 x 10 grid (paper: 100)")
    p.add_argument("--seed", type=int, default=0, help="base seed: trial t runs drivers.seed = seed + t")
    p.add_argument("--profile", choices=PROFILE_NAMES, default=DEFAULT_PROFILE, help="the twin's difficulty profile")
    p.add_argument("--methods", type=_csv, default=None, help="comma list of paper,default,no_slice_match,surface (default: all)")
    p.add_argument("--out", default="logs/eval", help="output directory (cache, results, report)")
    p.add_argument("--mission", default=None, help="mission file or packaged mission name (default: liver_followup, shipped with the package)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[], help="extra mission override for every run; repeatable")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--fresh", action="store_true", help="ignore cached trials in --out")
    p.add_argument("--report-only", action="store_true", help="write the report from the trials cached in --out, run nothing")
    p.add_argument("--doc", default=None, help="also write the report (no plots) to this file, e.g. docs/evaluation.md")
    add_executor_args(p)
    p.set_defaults(func=cmd_eval)


def _command(args: argparse.Namespace) -> str:
    """The command line that regenerates this evaluation (for the --doc report)."""
    parts = ["liverfsm", "eval", "--profile", args.profile, "--seed", str(args.seed), "--trials", str(args.trials),
             "--target-trials", str(args.target_trials), "--targets", str(args.targets), "--experiments", ",".join(args.experiments)]
    if args.methods:
        parts += ["--methods", ",".join(args.methods)]
    for item in args.set:
        parts += ["--set", item]
    parts += ["--workers", str(args.workers), "--out", args.out, "--doc", args.doc]
    return " ".join(shlex.quote(p) for p in parts)


def cmd_eval(args: argparse.Namespace) -> int:
    from liverfsm.eval.runner import EvalConfig, run_evaluation

    problem = ray_problem(args)
    if problem:
        print(f"liverfsm eval: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT

    config = EvalConfig(
        experiments=args.experiments,
        trials=args.trials,
        target_trials=args.target_trials,
        targets=args.targets,
        seed=args.seed,
        profile=args.profile,
        methods=args.methods,
        out=Path(args.out),
        mission=args.mission,
        overrides=list(args.set),
        plots=not args.no_plots,
        fresh=args.fresh,
        report_only=args.report_only,
        doc=Path(args.doc) if args.doc else None,
        command=_command(args) if args.doc else None,
        **executor_options(args),
    )
    try:
        results = run_evaluation(config)
    except KeyboardInterrupt:
        print(f"\nliverfsm eval: interrupted; the trials that finished are cached in {config.out}: the same command resumes from them", file=sys.stderr)
        raise
    print(f"wrote {config.out / 'results.json'} and {config.out / 'report.md'} ({results.wall_s:.0f} s)")
    return 0
