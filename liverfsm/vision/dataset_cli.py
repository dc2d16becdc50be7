"""``liverfsm dataset export|import``: a rig's grid dataset to and from hand-labelling tools
(image + mask PNG pairs, or 3D Slicer volume sequences; :mod:`liverfsm.vision.dataset_io`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_export(args: argparse.Namespace) -> int:
    from liverfsm.vision.dataset_io import export_dataset

    index = export_dataset(Path(args.dataset), Path(args.to), args.format)
    labelled = sum(1 for f in index.frames if f.labels != "none")
    print(f"exported {len(index.frames)} frames ({labelled} labelled) as {args.format} to {args.to}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from liverfsm.vision.dataset_io import import_labels

    n = import_labels(Path(args.dataset), Path(args.source))
    print(f"imported hand labels of {n} frames from {args.source} into {args.dataset}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``dataset export DIR --to OUT [--format png|slicer]`` and ``dataset import DIR --from OUT``."""
    p = subparsers.add_parser("dataset", help="export a grid dataset for hand labelling, import the labels back")
    sub = p.add_subparsers(dest="dataset_command", required=True)
    e = sub.add_parser("export", help="frames and their current labels as PNG pairs or 3D Slicer sequences")
    e.add_argument("dataset", help="dataset folder (a collect_grid run's <run dir>/dataset)")
    e.add_argument("--to", required=True, help="output folder (must be empty)")
    e.add_argument("--format", choices=["png", "slicer"], default="png", help="png: images/ masks/ branch/; slicer: frames.seq.nrrd + labels.seq.nrrd")
    e.set_defaults(func=cmd_export)
    i = sub.add_parser("import", help="write an export's (edited) masks back as hand labels")
    i.add_argument("dataset", help="the dataset folder that was exported")
    i.add_argument("--from", dest="source", required=True, help="the export folder")
    i.set_defaults(func=cmd_import)
    return p
