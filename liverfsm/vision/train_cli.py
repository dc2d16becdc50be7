"""``liverfsm train``: train the full-vessel or branching-point U-Net (and collect its data).

The lead wires :func:`register` into the ``liverfsm`` parser. Without ``--data`` pointing at
an existing dataset, the default dataset is collected first under ``data/segmentation``
(minutes on 2 cores), so one command reproduces the shipped weights from nothing.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from liverfsm.vision.dataset import MANIFEST_NAME, Placement, collect_dataset

DEFAULT_DATA = Path("data/segmentation")
DEFAULT_OUT = Path("logs/weights")


class DefaultDataset:
    """The default training dataset: what `liverfsm train` collects when none exists."""

    seeds: list[int] = [0, 1, 2, 3]
    profiles: list[str] = ["ideal", "bench", "hard"]
    grid: tuple[int, int] = (50, 50)
    spacing_mm: tuple[float, float] = (2.0, 2.0)


def default_placements() -> list[Placement]:
    return [Placement(), Placement(dx_mm=1.0, dy_mm=-1.0, yaw_rad=0.06)]


def ensure_dataset(data: Path, progress: bool = True) -> None:
    if (data / MANIFEST_NAME).is_file():
        return
    sys.stderr.write(f"no dataset at {data}; collecting the default one\n")
    collect_dataset(
        data,
        seeds=DefaultDataset.seeds,
        profiles=DefaultDataset.profiles,
        grid=DefaultDataset.grid,
        spacing_mm=DefaultDataset.spacing_mm,
        placements=default_placements(),
        progress=progress,
    )


def run(args: argparse.Namespace) -> int:
    from liverfsm.vision.train import train

    data = Path(args.data)
    ensure_dataset(data)
    command = "liverfsm " + shlex.join(sys.argv[1:]) if sys.argv else ""
    result = train(args.model, data, epochs=args.epochs, out_dir=args.out, seed=args.seed, command=command)
    m = result.val_metrics
    print(
        f"{args.model}: validation precision {m.precision:.3f} recall {m.recall:.3f} Dice {m.dice:.3f}; "
        f"{result.epochs_run} epochs in {result.seconds:.0f} s; {result.n_params} parameters; "
        f"wrote {result.weights} and {result.meta}"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``train --model full|branch [--epochs N] [--data DIR] [--out DIR] [--seed N]``."""
    p = subparsers.add_parser("train", help="train an HV segmentation U-Net (full-vessel or branching-point)")
    p.add_argument("--model", choices=["full", "branch"], required=True)
    p.add_argument("--epochs", type=int, default=30, help="at most this many epochs (early stopping may end sooner)")
    p.add_argument("--data", default=str(DEFAULT_DATA), help="dataset directory (collected if missing)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="where <model>.pt and <model>.json go")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)
    return p
