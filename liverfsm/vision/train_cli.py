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
from typing import TYPE_CHECKING

from liverfsm.vision.dataset import MANIFEST_NAME, default_training_params

if TYPE_CHECKING:
    from liverfsm.vision.train import TrainParams

DEFAULT_DATA = Path("data/segmentation")
DEFAULT_OUT = Path("logs/weights")


def ensure_dataset(data: Path, progress: bool = True) -> None:
    if (data / MANIFEST_NAME).is_file():
        return
    from liverfsm.drivers.sim.collect import collect  # the twin's sweep, only when there is no dataset

    sys.stderr.write(f"no dataset at {data}; collecting the default one\n")
    collect(data, default_training_params(), progress=progress)


def train_params(args: argparse.Namespace) -> "TrainParams":
    """The training parameters of a command line: options not given keep TrainParams' defaults."""
    from liverfsm.vision.train import TrainParams

    given = {k: getattr(args, k) for k in ("epochs", "seed", "threads", "max_minutes", "twin_data", "twin_share", "min_label_confidence") if getattr(args, k) is not None}
    if args.scanner_augment:
        from liverfsm.vision.scanner_augment import ScannerAugmentParams
        from liverfsm.vision.train import AugmentParams

        given["augment"] = AugmentParams(scanner=ScannerAugmentParams())
    return TrainParams(model=args.model, init_weights=_init_weights(args.init, args.model), **given)


def _init_weights(init: str | None, model: str) -> Path | None:
    """``--init``: a .pt file, or ``shipped`` for the package's weights of the same model."""
    if init != "shipped":
        return None if init is None else Path(init)
    from importlib import resources

    from liverfsm.vision.segment import WEIGHTS_PACKAGE

    path = Path(str(resources.files(WEIGHTS_PACKAGE) / "weights" / f"{model}.pt"))
    if not path.is_file():
        raise FileNotFoundError(f"no shipped weights for the {model!r} model ({path})")
    return path


def run(args: argparse.Namespace) -> int:
    from liverfsm.vision.train import train

    data = Path(args.data)
    ensure_dataset(data)
    command = args.command_line or "liverfsm " + shlex.join(sys.argv[1:])
    result = train(args.model, data, out_dir=args.out, params=train_params(args), command=command)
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
    p.add_argument("--epochs", type=int, default=None, help="at most this many epochs (early stopping may end sooner; default 40)")
    p.add_argument("--data", default=str(DEFAULT_DATA), help="dataset directory (collected if missing)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="where <model>.pt and <model>.json go")
    p.add_argument("--seed", type=int, default=None, help="default 0")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (the machine is shared; default 2)")
    p.add_argument("--max-minutes", type=float, default=None, help="wall-clock budget; stops after the epoch that crosses it (default 60)")
    p.add_argument("--init", default=None, help="start from these weights (.pt), e.g. the full model for --model branch; 'shipped': the package's weights (fine-tuning)")
    p.add_argument("--twin-data", default=None, help="fine-tuning a rig dataset: a twin dataset mixed in (e.g. data/segmentation)")
    p.add_argument("--twin-share", type=float, default=None, help="share of each epoch's frames drawn from --twin-data (default 0.5)")
    p.add_argument("--min-label-confidence", type=float, default=None, help="skip auto-labelled frames below this confidence (default 0.5)")
    p.add_argument("--scanner-augment", action="store_true", help="randomise what a scanner varies (clutter floor, speckle, gain, dynamic range, fan...; docs in liverfsm.vision.scanner_augment)")
    p.set_defaults(func=run, command_line="")
    return p


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m liverfsm.vision.train_cli train ...``) until the CLI wires it in."""
    parser = argparse.ArgumentParser(prog="python -m liverfsm.vision.train_cli")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    args.command_line = "python -m liverfsm.vision.train_cli " + shlex.join(sys.argv[1:] if argv is None else argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
