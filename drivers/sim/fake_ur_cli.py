"""``liverfsm sim-ur``: run the fake UR controller on a loopback address, serving the twin's arm.

``python -m liverfsm.drivers.sim.fake_ur --host 127.0.0.5`` runs the same thing. Faults are
``KIND@AT_S[:DURATION_S[:FORCE_N]][/DURING]``, e.g. ``--fault force_spike@2.0:0.05:80`` or
``--fault drop@5`` (ports closed for good), ``--fault silence@5:2`` (nothing sent or read for
2 s, sockets open: a pulled cable) or ``--fault protective_stop@3``. ``/servo`` arms
the fault at AT_S and fires it at the first tick of a servoL stream (a force-held move):
``--fault drop@20/servo``; ``/stop`` fires it on the next stop command, before the
controller answers (``drop@0:1/stop``: the link goes as a motion ends). The control port
(JSON lines) injects them at run time too (``{"op": "fault", "kind": "drop", "during": "servo"}``).
"""

from __future__ import annotations

import argparse
import ipaddress
from typing import TYPE_CHECKING

import numpy as np

from liverfsm.drivers.sim.fake_ur import CONTROL_PORT, FakeURController, FakeURParams, PlaneSurface
from liverfsm.drivers.sim.faults import FaultSpec, controller_faults
from liverfsm.geometry import probe_down_pose

from liverfsm.drivers.sim.profile_names import PROFILE_NAMES as PROFILES

if TYPE_CHECKING:  # the twin's arm is imported when the command runs, not when the CLI starts
    from liverfsm.drivers.sim.robot import ArmParams


def arm_params_for(profile: str) -> ArmParams:
    """The arm physics of a difficulty profile (the twin's own profiles)."""
    from liverfsm.drivers.sim.profiles import sim_profile

    return sim_profile(profile).arm


def parse_fault(text: str) -> FaultSpec:
    """``KIND@AT_S[:DURATION_S[:FORCE_N]][/DURING]`` -> FaultSpec (argparse type)."""
    try:
        text_at, _, during = text.partition("/")
        kind, _, rest = text_at.partition("@")
        parts = rest.split(":") if rest else []
        spec: dict[str, object] = {"kind": kind, "at_s": float(parts[0]) if parts else 0.0}
        if len(parts) > 1 and parts[1]:
            spec["duration_s"] = float(parts[1])
        if len(parts) > 2 and parts[2]:
            spec["force_n"] = float(parts[2])
        if during:
            spec["during"] = during
        return controller_faults([FaultSpec.model_validate(spec)])[0]
    except Exception as e:
        raise argparse.ArgumentTypeError(f"bad fault {text!r} (KIND@AT_S[:DURATION_S[:FORCE_N]][/DURING], KIND in drop, silence, protective_stop, force_spike, DURING in servo, stop): {e}")


def loopback(text: str) -> str:
    try:
        addr = ipaddress.ip_address(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e))
    if not addr.is_loopback:
        raise argparse.ArgumentTypeError(f"{text} is not a loopback address (the fake serves 127.0.0.0/8 only)")
    return text


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", type=loopback, required=True, help="loopback address to serve on, e.g. 127.0.0.5")
    p.add_argument("--seed", type=int, default=0, help="seed of the arm's sensor noise and repeatability")
    p.add_argument("--profile", choices=PROFILES, default="bench", help="difficulty profile of the arm physics")
    p.add_argument("--fault", type=parse_fault, action="append", default=[], help="KIND@AT_S[:DURATION_S[:FORCE_N]][/servo|/stop]")
    p.add_argument(
        "--surface",
        choices=("twin", "plane"),
        default="twin",
        help="twin: the sim's phantom placed by --seed/--profile (as the sim backend builds it); plane: a flat slab",
    )
    p.add_argument("--surface-z-mm", type=float, default=120.0, help="plane: height of the body top under the start")
    p.add_argument("--surface-slope", type=float, default=0.0, help="dz/dx of the body top (a tilted plane)")
    p.add_argument("--start-mm", type=float, nargs=3, default=None, help="initial probe tip (default: the sim's start)")
    p.add_argument("--control-port", type=int, default=CONTROL_PORT, help="JSON-lines fault/status port")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-ur", description=__doc__.splitlines()[0])
    add_arguments(p)
    return p


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sim-ur`` to the ``liverfsm`` command line."""
    p = subparsers.add_parser("sim-ur", help="fake UR controller serving the twin's arm over RTDE", description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run_from_args)


def build_controller(args: argparse.Namespace) -> FakeURController:
    """The controller around the twin's arm: the sim backend's trial for (seed, profile), or a plane."""
    params = FakeURParams(host=args.host, faults=list(args.fault), control_port=args.control_port)
    if args.surface == "twin":
        from liverfsm.cancel import CancelScope
        from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig

        sim = SimSettings(profile=args.profile, seed=args.seed)
        if args.start_mm is not None:
            sim = sim.model_copy(update={"start_position_mm": tuple(args.start_mm)})
        rig = make_sim_rig(sim, CancelScope(), None)
        arm = rig.robot.arm  # the same SimArm (surface, tool error, sensor) the sim backend drives
        params = params.model_copy(update={"T_flange_from_probe": rig.calibration.T_flange_from_probe})
        return FakeURController(params, arm)
    from liverfsm.drivers.sim.robot import SimArm

    start = args.start_mm if args.start_mm is not None else (500.0, 0.0, 250.0)
    T0 = probe_down_pose(np.asarray(start, dtype=float))
    arm = SimArm(PlaneSurface(args.surface_z_mm, args.surface_slope, start[0]), arm_params_for(args.profile), args.seed, T0)
    return FakeURController(params, arm)


def run_from_args(args: argparse.Namespace) -> int:
    controller = build_controller(args)
    try:
        controller.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
