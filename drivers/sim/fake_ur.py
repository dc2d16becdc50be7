"""A fake UR e-Series controller that the unmodified ur_rtde client can drive, like URSim.

It serves a simulated arm (the digital twin's robot and contact model) over the protocols
ur_rtde uses: RTDE on 30004, the dashboard server on 29999 and the script port on 30003. It
does not interpret URScript; it recognises ur_rtde's control script and emulates that
script's register protocol (command number in input int register 0, arguments in the input
double registers, "ready"/"done" in output int register 0, async progress in output int
register 2), at 500 Hz real time. A JSON-lines control port injects faults (dropped
connection, protective stop, force spike) and reports what the controller saw, with
``time.monotonic`` stamps so a test on the same host can time the client's reactions.

The controller is split by concept: this module holds its state and 500 Hz tick
(:class:`FakeURController`), ``fake_ur_server`` its sockets and protocols, ``fake_ur_script``
the control script's register protocol, ``fake_ur_motion`` the motions it runs and
``fake_ur_faults`` the faults it injects; the port numbers are drivers/ur_protocol.py's.

It must run in its own process: ur_rtde holds the GIL inside its constructors, so a fake
in a thread of the client's process deadlocks (see the environment notes).
"""

from __future__ import annotations

import json
import selectors
import socket
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from liverfsm.drivers.sim.fake_ur_faults import ControllerFaults
from liverfsm.drivers.sim.fake_ur_motion import ArmModel, DecelMotion, Motion, PlaneSurface
from liverfsm.drivers.sim.fake_ur_script import ControlScript
from liverfsm.drivers.sim.fake_ur_server import Conn, URServer
from liverfsm.drivers.sim.faults import FaultSpec, controller_faults
from liverfsm.drivers.ur_protocol import RUNTIME_PLAYING, RUNTIME_STOPPED, SAFETY_BIT_NORMAL, SAFETY_BIT_PROTECTIVE
from liverfsm.geometry import invert, make_T, ur_pose_from_T

__all__ = ["CONTROL_PORT", "ArmModel", "Conn", "FakeURController", "FakeURParams", "PlaneSurface", "control_request", "main"]

CONTROL_PORT = 30020  # ours, not UR's: faults and introspection


class FakeURParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    host: str = Field(..., description="loopback address to serve on, e.g. 127.0.0.5")
    tick_hz: float = Field(500.0, gt=0)
    controller_version: tuple[int, int, int, int] = (5, 11, 1, 108318)
    serial_number: str = "20235500001"
    T_flange_from_probe: list[list[float]] = Field(
        default_factory=lambda: make_T(translation=[1.1, 0.3, 164.9]).tolist(),
        description="the probe tip on the flange as the twin builds it (truth)",
    )
    contact_threshold_n: float = Field(5.0, gt=0, description="tool_contact(): force that counts as contact")
    servo_max_speed_mm_s: float = Field(1000.0, gt=0)
    protective_stop_decel_mm_s2: float = Field(5000.0, gt=0)
    faults: Annotated[list[FaultSpec], AfterValidator(controller_faults)] = Field(default_factory=list)
    control_port: int = CONTROL_PORT


@dataclass
class Event:
    t: float  # time.monotonic()
    kind: str
    detail: dict = field(default_factory=dict)


class FakeURController(URServer):
    """The controller: sockets, the 500 Hz tick, the arm and the control script."""

    def __init__(self, params: FakeURParams, arm: ArmModel) -> None:
        self.params = params
        self.arm = arm
        self.dt = 1.0 / params.tick_hz
        self.start_t = time.monotonic()
        self.sel = selectors.DefaultSelector()
        self.conns: dict[int, Conn] = {}
        self.listeners: dict[str, socket.socket] = {}
        self.in_regs: dict[str, object] = {}
        self.in_reg_time: dict[str, float] = {}
        self.in_use: dict[str, int] = {}  # input name -> owning connection fd
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.script = ControlScript(self)
        self.motion: Motion | None = None
        self.T_flange_from_probe = np.asarray(params.T_flange_from_probe, dtype=float)
        self.T_flange_from_tcp = np.eye(4)  # the TCP the client set (flange until set_tcp)
        self.ft_offset = np.zeros(6)
        self.velocity_mm_s = np.zeros(3)
        self._last_pose = arm.pose()
        self.events: deque[Event] = deque(maxlen=2000)
        self.ticks = 0
        self.last_tick_t = self.prev_tick_t = time.monotonic()
        self.faults = ControllerFaults(self, params.faults)
        self.stopped = False

    # --------------------------------------------------------------- frames
    def cmd_to_probe(self, T_base_from_tcpcfg: np.ndarray) -> np.ndarray:
        """Client TCP (set_tcp) -> the arm's TCP (probe tip)."""
        return T_base_from_tcpcfg @ invert(self.T_flange_from_tcp) @ self.T_flange_from_probe

    def probe_to_cmd(self, T_base_from_probe: np.ndarray) -> np.ndarray:
        return T_base_from_probe @ invert(self.T_flange_from_probe) @ self.T_flange_from_tcp

    # --------------------------------------------------------------- state
    def log(self, kind: str, **detail: object) -> None:
        self.events.append(Event(time.monotonic(), kind, dict(detail)))

    def raw_wrench(self) -> np.ndarray:
        w = np.asarray(self.arm.wrench(), dtype=float).copy()
        w[3:] /= 1000.0  # N*mm -> N*m at the protocol boundary
        return w

    def contact_wrench(self) -> np.ndarray:
        return self.raw_wrench() - self.ft_offset

    def protective_active(self) -> bool:
        return bool(self.arm.protective_stop)

    def brake(self, decel_mm_s2: float) -> None:
        if self.motion is None and float(np.linalg.norm(self.velocity_mm_s)) < 1e-9:
            return
        self.motion = DecelMotion(self.velocity_mm_s, decel_mm_s2)

    def protective_stop(self, reason: str) -> None:
        """Latch the arm's protective stop: it freezes where it is and the program stops."""
        self.arm.trigger_protective_stop(f"protective stop: {reason}")

    # --------------------------------------------------------------- tick
    def tick(self) -> None:
        now = time.monotonic()
        self.last_tick_t, self.prev_tick_t = now, self.last_tick_t
        self.faults.tick(now)
        self.script.step()
        T_now = self.arm.pose()
        if self.motion is not None:
            T_next, finished = self.motion.step(T_now, self.dt)
            self.arm.set_pose(T_next)  # ignored by the arm while protective-stopped
            if finished or self.protective_active():
                self.motion = None
                self.arm.finish_move()
                self.script.on_motion_finished()
        self.arm.advance(self.dt)
        T_after = self.arm.pose()
        self.velocity_mm_s = (T_after[:3, 3] - self._last_pose[:3, 3]) / self.dt
        self._last_pose = T_after
        if self.arm.protective_stop and self.script.running:
            self.log("protective_stop", reason=self.arm.protective_stop_detail)
            self.script.stop_program(self.arm.protective_stop_detail)
        self.ticks += 1
        self.send_outputs()

    def state_values(self) -> dict[str, object]:
        T_cmd = self.probe_to_cmd(self._last_pose)
        pose = ur_pose_from_T(T_cmd)
        speed = [*(self.velocity_mm_s / 1000.0).tolist(), 0.0, 0.0, 0.0]
        raw = self.raw_wrench()
        running = self.script.running
        pstop = self.protective_active()
        safety_bits = 1 << (SAFETY_BIT_PROTECTIVE if pstop else SAFETY_BIT_NORMAL)
        values: dict[str, object] = {
            # like a real controller: one period per control cycle, so a client can tell
            # in which cycle a state was produced (the stop-reaction benchmark counts cycles)
            "timestamp": self.ticks * self.dt,
            "actual_TCP_pose": pose,
            "target_TCP_pose": pose,
            "actual_TCP_speed": speed,
            "target_TCP_speed": speed,
            "actual_TCP_force": (raw - self.ft_offset).tolist(),
            "ft_raw_wrench": raw.tolist(),
            "runtime_state": RUNTIME_PLAYING if running else RUNTIME_STOPPED,
            "robot_status_bits": 1 | (2 if running else 0),
            "safety_status_bits": safety_bits,
            "robot_mode": 7,
            "safety_mode": 3 if pstop else 1,
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "joint_mode": [253] * 6,
            "joint_temperatures": [30.0] * 6,
            "tcp_offset": ur_pose_from_T(self.T_flange_from_tcp),
        }
        for i in range(48):
            values[f"output_int_register_{i}"] = self.out_int[i]
            values[f"output_double_register_{i}"] = self.out_double[i]
        return values


def control_request(host: str, request: dict, port: int = CONTROL_PORT, timeout_s: float = 2.0) -> dict:
    """Send one JSON request to a fake controller's control port and return its reply."""
    with socket.create_connection((host, port), timeout=timeout_s) as s:
        s.sendall((json.dumps(request) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(1 << 20)
            if not chunk:
                raise ConnectionError(f"fake controller at {host}:{port} closed the control connection")
            buf += chunk
    return json.loads(buf)


def main(argv: list[str] | None = None) -> int:
    from liverfsm.drivers.sim.fake_ur_cli import build_parser, run_from_args

    return run_from_args(build_parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
