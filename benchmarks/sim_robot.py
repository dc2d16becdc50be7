"""Wall time of the twin's robot: a 100 mm move at 30 mm/s, a 60 mm force-held move, and 10 s of
a state's computation held on the body (``clock.account``: the control loop ticks through it).

Run: .venv/bin/python benchmarks/sim_robot.py   (prints medians over repeats)
The target: a 100 mm move (3.63 s on the virtual clock, 1817 ticks) in well under 50 ms.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.drivers.base import ForceHold
from liverfsm.drivers.monitors import (
    BlackFrames,
    BlackFramesParams,
    ForceLimit,
    ForceLimitParams,
    FrameStall,
    FrameStallParams,
    WorkspaceBox,
    WorkspaceBoxParams,
)
from liverfsm.drivers.sim.robot import ArmParams, SimArm, SimRobot
from liverfsm.geometry import probe_down_pose
from liverfsm.watchdog import Watchdogs


class Cylinder:
    """The body as an elliptic cylinder along x (half-width 130 mm, 170 mm high)."""

    def surface_z_mm(self, x, y):  # noqa: ANN001, ANN201
        y = np.asarray(y, dtype=float) + 0.0 * np.asarray(x, dtype=float)
        u = 1.0 - (y / 130.0) ** 2
        return np.where(u > 0, 170.0 * np.sqrt(np.clip(u, 0.0, None)), np.nan)


def make() -> tuple[SimRobot, VirtualClock]:
    scope = CancelScope()
    monitors = [
        ForceLimit("force_limit", ForceLimitParams()),
        WorkspaceBox("workspace", WorkspaceBoxParams()),
        FrameStall("frame_stall", FrameStallParams()),
        BlackFrames("black_frames", BlackFramesParams()),
    ]
    arm = SimArm(Cylinder(), ArmParams(), 0, probe_down_pose(np.array([400.0, -30.0, 300.0])))
    clock = VirtualClock()
    robot = SimRobot(arm, clock, scope, Watchdogs(monitors, scope))
    clock.run_during_computation(robot.hold)  # as the twin's rig (drivers/sim/backend.py)
    return robot, clock


def main() -> None:
    robot, clock = make()
    free = []
    for i in range(20):
        goal = probe_down_pose(np.array([500.0 if i % 2 == 0 else 400.0, -30.0, 300.0]))
        t0 = clock.now()
        w0, c0 = time.perf_counter(), time.process_time()
        robot.move_linear(goal, 30.0, 100.0)
        free.append((time.perf_counter() - w0, clock.now() - t0, time.process_time() - c0))
    wall = statistics.median(w for w, _, _ in free)
    virt = statistics.median(v for _, v, _ in free)
    cpu = statistics.median(c for _, _, c in free)
    print(
        f"100 mm move at 30 mm/s: {virt:.3f} s virtual, median wall {wall * 1e3:.1f} ms, "
        f"CPU {cpu * 1e3:.1f} ms ({wall / (virt / 0.002) * 1e6:.1f} us per tick, {virt / wall:.0f}x real time)"
    )

    robot.zero_force_sensor()
    robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 10.0, 1.0, 300.0)
    hold = ForceHold()
    robot.move_linear(robot.tcp_pose(), 10.0, 100.0, hold_force=hold)
    held = []
    for i in range(6):
        goal = robot.tcp_pose()
        goal[1, 3] = 30.0 if i % 2 == 0 else -30.0
        t0 = clock.now()
        w0, c0 = time.perf_counter(), time.process_time()
        robot.move_linear(goal, 10.0, 100.0, hold_force=hold)
        held.append((time.perf_counter() - w0, clock.now() - t0, time.process_time() - c0))
    wall = statistics.median(w for w, _, _ in held)
    virt = statistics.median(v for _, v, _ in held)
    cpu = statistics.median(c for _, _, c in held)
    print(f"60 mm force-held move at 10 mm/s: {virt:.3f} s virtual, median wall {wall * 1e3:.1f} ms, CPU {cpu * 1e3:.1f} ms")

    computing = []
    for _ in range(5):
        w0, c0 = time.perf_counter(), time.process_time()
        clock.account(10.0)  # a 10 s registration, the probe held on the body
        computing.append((time.perf_counter() - w0, time.process_time() - c0))
    wall = statistics.median(w for w, _ in computing)
    cpu = statistics.median(c for _, c in computing)
    print(f"10 s of computation held on the body (5000 ticks): median wall {wall * 1e3:.1f} ms, CPU {cpu * 1e3:.1f} ms ({cpu / 5000 * 1e6:.1f} us CPU per tick)")


if __name__ == "__main__":
    main()
