"""Force-watchdog reaction on the real ur_rtde client: trip tick -> the controller sees the stop.

    .venv/bin/python benchmarks/ur5e_watchdog_reaction.py [--trials 20] [--host 127.0.0.9]

Starts the fake UR controller (a separate process, flat slab), connects UR5eRobot with a
45 N force limit, and per trial starts a 50 mm/s move, injects an 80 N force spike through
the control port and measures: in control cycles, the cycle whose state tripped the
watchdog -> the cycle in which the controller processed the stop (the design promises the
next one: 1 cycle, 2 ms at 500 Hz); on the shared monotonic clock, the client seeing the
tripping state -> the stop processed, and the spike onset -> the stop. Also the CPU share
the monitor thread's polling costs while the arm stands still. Prints medians and worst
cases.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

from liverfsm.cancel import CancelScope, CancelToken, Cancelled
from liverfsm.drivers.monitors import ForceLimit, ForceLimitParams
from liverfsm.drivers.sim.fake_ur import control_request
from liverfsm.drivers.ur5e import RobotConnectionError, UR5eRobot, UR5eSettings, probe_controller
from liverfsm.geometry import probe_down_pose
from liverfsm.watchdog import Watchdogs


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--host", default="127.0.0.9")
    args = ap.parse_args()
    proc = subprocess.Popen(
        [sys.executable, "-m", "liverfsm.drivers.sim.fake_ur", "--host", args.host, "--surface", "plane", "--profile", "ideal"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    robot = None
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                probe_controller(args.host, 0.5)
                break
            except RobotConnectionError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        scope = CancelScope()
        robot = UR5eRobot(UR5eSettings(host=args.host), scope, Watchdogs([ForceLimit("force_limit", ForceLimitParams(max_force_n=45.0))], scope))
        robot.connect()
        start = probe_down_pose(np.array([500.0, 0.0, 250.0]))
        goal = probe_down_pose(np.array([600.0, 0.0, 250.0]))
        dt = 1.0 / robot.settings.rtde_frequency_hz
        cpu0, wall0 = time.process_time(), time.monotonic()
        time.sleep(2.0)
        idle_cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0)
        react, onset, cycles = [], [], []
        for _ in range(args.trials):
            scope.enter(CancelToken())
            robot.move_linear(start, 200.0, 1500.0)
            spike = {}

            def inject() -> None:
                spike["t"] = time.monotonic()
                control_request(args.host, {"op": "fault", "kind": "force_spike", "duration_s": 0.1, "force_n": 80.0})

            threading.Timer(0.2, inject).start()
            try:
                robot.move_linear(goal, 50.0, 500.0)
            except Cancelled:
                pass
            time.sleep(0.15)
            rec = robot.reactions[-1]
            events = control_request(args.host, {"op": "events", "since": rec.trip_mono - 1.0})["events"]
            stop = min((e for e in events if e["kind"] == "stop_received" and e["t"] >= rec.trip_mono), key=lambda e: e["t"])
            stop_t = stop["t"]
            cycles.append(stop["detail"]["tick"] - (round(rec.trip_timestamp / dt) - 1))
            fault_t = max(e["t"] for e in events if e["kind"] == "fault" and e["t"] <= rec.trip_mono)
            react.append(stop_t - rec.trip_mono)
            onset.append(stop_t - fault_t)
            time.sleep(0.1)
        ms = lambda xs: f"median {1e3 * statistics.median(xs):.2f} ms, worst {1e3 * max(xs):.2f} ms"  # noqa: E731
        print(f"trials: {args.trials}")
        print(f"tripping cycle -> cycle that processed the stop: median {statistics.median(cycles):.0f}, worst {max(cycles)} "
              f"(1 = the next control cycle); per trial {cycles}")
        print(f"trip tick -> controller processed the stop: {ms(react)}")
        print(f"force spike onset -> controller processed the stop: {ms(onset)}")
        print(f"monitor thread polling, arm idle: {100 * idle_cpu:.1f} % of one core (whole process)")
        return 0
    finally:
        if robot is not None:
            robot.close()
        proc.terminate()
        proc.wait(timeout=5)


if __name__ == "__main__":
    raise SystemExit(main())
