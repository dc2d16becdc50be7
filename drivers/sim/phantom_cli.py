"""``liverfsm phantom``: write a seeded phantom's CT, HV label, targets and description."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``phantom`` subcommand to the ``liverfsm`` command line."""
    p = subparsers.add_parser("phantom", help="write a procedural phantom (CT, HV label, targets) as NIfTI + JSON")
    p.add_argument("--seed", type=int, required=True, help="phantom seed (anatomy)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--spacing", type=float, default=None, help="CT voxel size in mm (default 0.8)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from liverfsm.drivers.sim.phantom import PhantomSpec, make_phantom, write_phantom  # the twin only when the command runs

    try:
        spec = PhantomSpec() if args.spacing is None else PhantomSpec(ct_spacing_mm=args.spacing)
    except ValueError as err:
        print(f"phantom: bad --spacing: {err}")
        return 2
    phantom = make_phantom(args.seed, spec)
    files = write_phantom(phantom, args.out)
    size = phantom.ct_image().GetSize()
    print(f"phantom seed {args.seed}: CT {size[0]}x{size[1]}x{size[2]} at {spec.ct_spacing_mm} mm")
    for name, path in files.model_dump().items():
        print(f"  {name}: {path}")
    return 0
