"""A fake UR e-Series controller that the unmodified ur_rtde client can drive, like URSim.

It serves a simulated arm (the digital twin's robot and contact model) over the protocols
ur_rtde uses: RTDE on 30004, the dashboard server on 29999 and the script port on 30003. It
does not interpret URScript; it recognises ur_rtde's control script and emulates that
script's register protocol (command number in input int register 0, arguments in the input
double registers, "ready"/"done" in output int register 0, async progress in output int
register 2), at 500 Hz real time. A JSON-lines control port injects faults (dropped
connection, protective stop, force spike) and reports what the controller saw, with
``time.monotonic`` stamps so a test on the same host can time the client's reactions.

It must run in its own process: ur_rtde holds the GIL inside its constructors, so a fake
in a thread of the client's process deadlocks (see the environment notes).
"""

from __future__ import annotations

import json
import re
import selectors
import socket
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Annotated, Callable, Literal, Protocol

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from liverfsm.drivers.sim import rtde_wire as wire
from liverfsm.drivers.sim.faults import FaultSpec, controller_faults
from liverfsm.drivers.sim.trajectory import linear_profile
from liverfsm.geometry import T_from_ur_pose, invert, make_T, ur_pose_from_T

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
CONTROL_PORT = 30020  # ours, not UR's: faults and introspection

# ur_rtde's control script constants (rtde_control_interface.h)
RDY_FOR_CMD = 1
DONE_WITH_CMD = 2
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_PROTECTIVE = 1 << 2
REALTIME_CMDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}


class ArmModel(Protocol):
    """What the fake needs of an arm: the twin's SimArm (TCP = calibrated probe tip, mm)."""

    protective_stop: bool
    protective_stop_detail: str

    def pose(self) -> np.ndarray: ...

    def set_pose(self, T_base_from_tcp: np.ndarray) -> None: ...

    def advance(self, dt_s: float) -> None: ...

    def wrench(self) -> np.ndarray:
        """(6,) raw force/torque on the tool in the base frame (N, N*mm)."""

    def unlock(self) -> None: ...

    def trigger_protective_stop(self, detail: str) -> None: ...

    def set_external_force(self, force_n: np.ndarray) -> None: ...

    def finish_move(self) -> None: ...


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


# ---------------------------------------------------------------- motion sources


class Motion(Protocol):
    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        """Next commanded TCP pose and whether the motion has finished."""


class LinearMotion:
    def __init__(self, poses: list[np.ndarray]) -> None:
        self.poses = poses
        self.i = 0

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        if self.i >= len(self.poses):
            return T_now, True
        T = self.poses[self.i]
        self.i += 1
        return T, self.i >= len(self.poses)


class DecelMotion:
    """Brake along the current direction of travel at ``decel`` (stopl, protective stop)."""

    def __init__(self, v_mm_s: np.ndarray, decel_mm_s2: float) -> None:
        self.v = np.asarray(v_mm_s, dtype=float)[:3].copy()
        self.decel = max(decel_mm_s2, 1e-6)

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        speed = float(np.linalg.norm(self.v))
        if speed < 1e-9:
            return T_now, True
        new_speed = max(0.0, speed - self.decel * dt)
        v_avg = self.v * (0.5 * (speed + new_speed) / speed)
        self.v = self.v * (new_speed / speed)
        T = T_now.copy()
        T[:3, 3] += v_avg * dt
        return T, new_speed <= 0.0


class SpeedMotion:
    """speedl: ramp the tool velocity toward a target at an acceleration, until stopped."""

    def __init__(self, v_now: np.ndarray, target: np.ndarray, accel_mm_s2: float) -> None:
        self.v = np.asarray(v_now, dtype=float)[:3].copy()
        self.target = np.asarray(target, dtype=float)[:3].copy()
        self.accel = max(accel_mm_s2, 1e-6)

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        dv = self.target - self.v
        n = float(np.linalg.norm(dv))
        if n > self.accel * dt:
            dv *= self.accel * dt / n
        v_old = self.v.copy()
        self.v = self.v + dv
        T = T_now.copy()
        T[:3, 3] += 0.5 * (v_old + self.v) * dt
        return T, False


class ServoMotion:
    """servoL: track a streamed target pose (speed-limited; the client streams each tick)."""

    def __init__(self, target: np.ndarray, max_speed_mm_s: float) -> None:
        self.target = target
        self.max_step = max_speed_mm_s

    def step(self, T_now: np.ndarray, dt: float) -> tuple[np.ndarray, bool]:
        d = self.target[:3, 3] - T_now[:3, 3]
        n = float(np.linalg.norm(d))
        T = self.target.copy()
        if n > self.max_step * dt:
            T[:3, 3] = T_now[:3, 3] + d * (self.max_step * dt / n)
        return T, False


class PlaneSurface:
    """A flat body top ``z = z_mm + slope_x * (x - x0_mm)``: the fake's surface when no phantom is placed.

    A slope makes a force hold meaningful: a position-only move along x would lose or gain
    depth, and so force, as the paper's bench did (21.6 N -> 14.6 N over a scan).
    """

    def __init__(self, z_mm: float, slope_x: float = 0.0, x0_mm: float = 0.0) -> None:
        self.z_mm = float(z_mm)
        self.slope_x = float(slope_x)
        self.x0_mm = float(x0_mm)

    def surface_z_mm(self, x_mm: float | np.ndarray, y_mm: float | np.ndarray) -> float | np.ndarray:
        z = self.z_mm + self.slope_x * (np.asarray(x_mm, dtype=float) - self.x0_mm)
        return z if np.ndim(z) else float(z)


# ---------------------------------------------------------------- connections


@dataclass
class Conn:
    sock: socket.socket
    kind: str  # "rtde" | "dashboard" | "script" | "control"
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    outputs: wire.Recipe | None = None
    inputs: dict[int, wire.Recipe] = field(default_factory=dict)
    started: bool = False
    send_every: int = 1
    closing: bool = False


class ControlScript:
    """ur_rtde's control script, as a register state machine stepped once per tick.

    Mirrors ``scripts/rtde_control.script``: the main loop reads the command register; real
    time commands are processed and answered "ready" at once, the others run once per
    command (``executing_cmd``) and answer "done"; blocking ones (sync moveL, stopl,
    moveUntilContact) keep the main loop busy until the motion ends.
    """

    def __init__(self, ctl: "FakeURController") -> None:
        self.ctl = ctl
        self.running = False
        self.off_i = 0
        self.off_f = 0
        self.executing = False
        self.blocking: Callable[[], bool] | None = None  # returns True when finished
        self.async_move = False
        self.async_wr_count = 0
        self.async_op_id = 0
        self.mode = "idle"  # idle | move | speed | servo | stop
        self.watchdog_hz: float | None = None

    # registers through the script's offsets
    def in_i(self, i: int) -> int:
        return int(self.ctl.in_regs.get(f"input_int_register_{i + self.off_i}", 0))

    def in_f(self, i: int) -> float:
        return float(self.ctl.in_regs.get(f"input_double_register_{i + self.off_f}", 0.0))

    def out_i(self, i: int, v: int) -> None:
        self.ctl.out_int[i + self.off_i] = int(v)

    def out_f(self, i: int, v: float) -> None:
        self.ctl.out_double[i + self.off_f] = float(v)

    def pose_in(self, i: int) -> np.ndarray:
        return T_from_ur_pose([self.in_f(i + k) for k in range(6)])

    def vec_in(self, i: int) -> np.ndarray:
        return np.array([self.in_f(i + k) for k in range(6)])

    def load(self, source: str) -> None:
        m_i = re.search(r"global reg_offset_int = *(\d+)", source)
        m_f = re.search(r"global reg_offset_float = *(\d+)", source)
        self.off_i = int(m_i.group(1)) if m_i else 0
        self.off_f = int(m_f.group(1)) if m_f else 0
        self.running = True
        self.executing = False
        self.blocking = None
        self.watchdog_hz = None
        self.ctl.T_flange_from_tcp = np.eye(4)  # set_tcp lasts one program, as on a UR
        self._async_progress(-1)
        self.out_i(0, RDY_FOR_CMD)
        self.ctl.log("script_started", reg_offset=self.off_i)

    def stop_program(self, reason: str, decel_mm_s2: float = 10000.0) -> None:
        if self.running:
            self.ctl.log("script_stopped", reason=reason)
        self.running = False
        self.blocking = None
        self.async_move = False
        self.mode = "idle"
        self.ctl.brake(decel_mm_s2)
        self.out_i(0, 0)

    def _async_progress(self, value: int) -> None:
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.out_i(2, reg)

    def _finish_async_move(self) -> None:
        if self.async_move:
            self.async_move = False
            self._async_progress(-1)

    def on_motion_finished(self) -> None:
        self._finish_async_move()
        if self.mode in ("move", "stop"):
            self.mode = "idle"

    def step(self) -> None:
        if not self.running:
            return
        if self.watchdog_hz is not None:
            last = self.ctl.in_reg_time.get(f"input_int_register_{self.off_i}", self.ctl.start_t)
            age = time.monotonic() - last
            if age > 1.0 / self.watchdog_hz:
                self.ctl.log("rtde_watchdog", min_hz=self.watchdog_hz, age_s=round(age, 4), tick_gap_s=round(self.ctl.last_tick_t - self.ctl.prev_tick_t, 4))
                self.stop_program("RTDE watchdog: input_int_register not updated in time")
                return
        if self.blocking is not None:
            if self.blocking():
                self.blocking = None
                self.out_i(0, DONE_WITH_CMD)
            return
        cmd = self.in_i(0)
        if cmd in REALTIME_CMDS:
            self.process(cmd)
            self.out_i(0, RDY_FOR_CMD)
        elif cmd == 0:
            self.executing = False
            self.out_i(0, RDY_FOR_CMD)
        elif not self.executing:
            self.executing = True
            self.process(cmd)

    def _done(self) -> None:
        if self.blocking is None:
            self.out_i(0, DONE_WITH_CMD)

    def _stop_motion_blocking(self, decel_mm_s2: float) -> None:
        self.ctl.brake(decel_mm_s2)
        self.mode = "stop" if self.ctl.motion is not None else "idle"
        self.blocking = lambda: self.ctl.motion is None

    def process(self, cmd: int) -> None:
        ctl = self.ctl
        ctl.log("command", cmd=cmd)
        if cmd == 3:  # movel
            goal = ctl.cmd_to_probe(self.pose_in(0))
            speed = self.in_f(6) * 1000.0
            accel = self.in_f(7) * 1000.0
            asynchronous = self.in_i(1) == 1
            self._finish_async_move()
            poses = list(linear_profile(ctl.arm.pose(), goal, max(speed, 1e-3), max(accel, 1e-3), ctl.dt))
            ctl.motion = LinearMotion(poses) if poses else None
            self.mode = "move" if poses else "idle"
            if asynchronous:
                if poses:
                    self.async_move = True
                    self._async_progress(0)
            else:
                self.blocking = lambda: ctl.motion is None
            self._done()
        elif cmd == 8:  # zero_ftsensor
            ctl.ft_offset = ctl.raw_wrench().copy()
            self._done()
        elif cmd == 10:  # speedl
            xd = self.vec_in(0)
            accel = self.in_f(6) * 1000.0
            self._finish_async_move()
            ctl.motion = SpeedMotion(ctl.velocity_mm_s, xd[:3] * 1000.0, accel)
            self.mode = "speed"
        elif cmd == 24:  # servol
            target = ctl.cmd_to_probe(self.pose_in(0))
            self._finish_async_move()
            if isinstance(ctl.motion, ServoMotion):
                ctl.motion.target = target
            else:
                ctl.motion = ServoMotion(target, ctl.params.servo_max_speed_mm_s)
            self.mode = "servo"
        elif cmd in (15, 16):  # speed_stop, servo_stop: kill the thread, then stopl
            ctl.log("stop_received", cmd=cmd, tick=ctl.ticks)
            if ctl.fire_armed("stop"):
                return
            self._stop_motion_blocking(self.in_f(0) * 1000.0)
            self._done()
        elif cmd in (33, 34):  # stopl / stopj
            ctl.log("stop_received", cmd=cmd, tick=ctl.ticks)
            if ctl.fire_armed("stop"):
                return
            self._finish_async_move()
            decel = self.in_f(0) * 1000.0
            if self.in_i(1) == 1:
                ctl.brake(decel)
                self.mode = "stop" if ctl.motion is not None else "idle"
            else:
                self._stop_motion_blocking(decel)
            self._done()
        elif cmd == 29:  # set_tcp
            ctl.T_flange_from_tcp = T_from_ur_pose(self.vec_in(0))
            self._done()
        elif cmd == 40:  # get_tcp_offset
            for k, v in enumerate(ur_pose_from_T(ctl.T_flange_from_tcp)):
                self.out_f(k, v)
            self._done()
        elif cmd == 47:  # is_steady
            self.out_i(1, int(ctl.motion is None and float(np.linalg.norm(ctl.velocity_mm_s)) < 1e-3))
            self._done()
        elif cmd == 31:  # protective_stop
            ctl.protective_stop("triggered by the client")
        elif cmd == 35:  # set_watchdog
            self.watchdog_hz = max(self.in_f(0), 1e-3)
            ctl.in_reg_time[f"input_int_register_{self.off_i}"] = time.monotonic()
            self._done()
        elif cmd == 51:  # move_until_contact (blocking)
            xd = self.vec_in(0)[:3] * 1000.0
            accel = self.in_f(12) * 1000.0
            self._finish_async_move()
            ctl.motion = SpeedMotion(ctl.velocity_mm_s, xd, accel)
            self.mode = "speed"

            def until_contact() -> bool:
                if float(np.linalg.norm(ctl.contact_wrench()[:3])) < ctl.params.contact_threshold_n:
                    return False
                ctl.motion = None  # stopl(3) and back to the first contact: we stop on it
                self.mode = "idle"
                return True

            self.blocking = until_contact
        elif cmd == 17:  # set_payload: nothing to simulate
            self._done()
        elif cmd == 255:
            ctl.log("stop_script")
            self.stop_program("stop script command")
        else:
            ctl.log("unsupported_command", cmd=cmd)
            print(f"fake_ur: command {cmd} is not emulated; answered done", file=sys.stderr, flush=True)
            self._done()


class FakeURController:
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
        self.spike_until = 0.0
        self.dropped_until: float | None = None
        self.silent_until: float | None = None  # "silence": nothing sent, nothing read, sockets open (a pulled cable)
        self.events: deque[Event] = deque(maxlen=2000)
        self.ticks = 0
        self.last_tick_t = self.prev_tick_t = time.monotonic()
        self.pending_faults = sorted(params.faults, key=lambda f: f.at_s)
        self.armed_faults: list[FaultSpec] = []  # waiting for their ``during`` condition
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
        while self.pending_faults and now - self.start_t >= self.pending_faults[0].at_s:
            self.arm_or_inject(self.pending_faults.pop(0))
        if self.script.mode == "servo":
            self.fire_armed("servo")
        if self.spike_until and now >= self.spike_until:
            self.spike_until = 0.0
            self.arm.set_external_force(np.zeros(3))
            self.log("force_spike_end")
        if self.silent_until is not None and now >= self.silent_until:
            self.silent_until = None
            self.log("silence_end")
        if self.dropped_until is not None and now >= self.dropped_until:
            self.dropped_until = None
            self.open_listeners()
            self.log("connection_restored")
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
        safety_bits = SAFETY_BIT_PROTECTIVE if pstop else SAFETY_BIT_NORMAL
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

    def send_outputs(self) -> None:
        if self.silent_until is not None:
            return
        values: dict[str, object] | None = None
        for conn in list(self.conns.values()):
            if conn.kind != "rtde" or not conn.started or conn.outputs is None:
                continue
            if self.ticks % conn.send_every:
                continue
            if values is None:
                values = self.state_values()
            packed = conn.outputs.pack(_with_defaults(values, conn.outputs))
            self.queue(conn, wire.frame(wire.DATA_PACKAGE, packed))

    # --------------------------------------------------------------- faults
    def arm_or_inject(self, fault: FaultSpec) -> None:
        """A fault with a ``during`` condition waits for it; any other fires now."""
        if fault.during is None:
            self.inject(fault)
        else:
            self.armed_faults.append(fault)
            self.log("fault_armed", fault=fault.kind, during=fault.during)

    def fire_armed(self, during: str) -> bool:
        """Fire the faults armed for ``during``; True when one of them dropped the connections."""
        due = [f for f in self.armed_faults if f.during == during]
        if not due:
            return False
        self.armed_faults = [f for f in self.armed_faults if f.during != during]
        for fault in due:
            self.inject(fault)
        return any(f.kind == "drop" for f in due)

    def inject(self, fault: FaultSpec) -> None:
        self.log("fault", fault=fault.kind, duration_s=fault.duration_s, force_n=fault.spike_n(), during=fault.during, tick=self.ticks)
        if fault.kind == "drop":
            self.drop_connections()
            if fault.duration_s is not None:
                self.dropped_until = time.monotonic() + fault.duration_s
            else:
                self.dropped_until = float("inf")
        elif fault.kind == "silence":
            self.silent_until = time.monotonic() + fault.duration_s if fault.duration_s is not None else float("inf")
        elif fault.kind == "protective_stop":
            self.protective_stop("injected fault")
        elif fault.kind == "force_spike":
            # a true force on the probe (a collision, the patient moving), base +z
            self.arm.set_external_force(np.array([0.0, 0.0, fault.spike_n()]))
            self.spike_until = time.monotonic() + (fault.duration_s if fault.duration_s is not None else 0.05)

    def drop_connections(self) -> None:
        """Like a pulled cable: every UR connection closes and the ports refuse; the program runs on."""
        for conn in list(self.conns.values()):
            if conn.kind != "control":
                self.close(conn)
        for name in ("rtde", "dashboard", "script"):
            lst = self.listeners.pop(name, None)
            if lst is not None:
                self.sel.unregister(lst)
                lst.close()

    # --------------------------------------------------------------- sockets
    def open_listeners(self) -> None:
        ports = {"rtde": RTDE_PORT, "dashboard": DASHBOARD_PORT, "script": SCRIPT_PORT}
        if "control" not in self.listeners:
            ports["control"] = self.params.control_port
        for name, port in ports.items():
            if name in self.listeners:
                continue
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((self.params.host, port))
            s.listen(8)
            s.setblocking(False)
            self.sel.register(s, selectors.EVENT_READ, ("listen", name))
            self.listeners[name] = s

    def accept(self, lst: socket.socket, kind: str) -> None:
        sock, _ = lst.accept()
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn = Conn(sock, kind)
        self.conns[sock.fileno()] = conn
        self.sel.register(sock, selectors.EVENT_READ, ("conn", sock.fileno()))
        self.log("connect", port=kind)
        if kind == "dashboard":
            self.queue(conn, b"Connected: Universal Robots Dashboard Server\n")

    def queue(self, conn: Conn, data: bytes) -> None:
        if conn.closing:
            return
        conn.outbuf += data
        self.flush(conn)

    def flush(self, conn: Conn) -> None:
        try:
            while conn.outbuf:
                n = conn.sock.send(conn.outbuf)
                del conn.outbuf[:n]
        except BlockingIOError:
            if len(conn.outbuf) > 4_000_000:
                self.close(conn)  # a client that stopped reading
                return
        except OSError:
            self.close(conn)
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.outbuf else 0)
        try:
            self.sel.modify(conn.sock, events, ("conn", conn.sock.fileno()))
        except (KeyError, ValueError):
            pass

    def close(self, conn: Conn) -> None:
        if conn.closing:
            return
        conn.closing = True
        fd = conn.sock.fileno()
        for name in [n for n, owner in self.in_use.items() if owner == fd]:
            del self.in_use[name]
        try:
            self.sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()
        self.conns.pop(fd, None)
        self.log("disconnect", port=conn.kind)

    def readable(self, conn: Conn) -> None:
        try:
            data = conn.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            if conn.kind == "script" and conn.inbuf:
                self.on_script(conn.inbuf.decode("utf-8", "replace"))
            self.close(conn)
            return
        conn.inbuf += data
        handler = {"rtde": self.on_rtde, "dashboard": self.on_dashboard, "script": self.on_script_data, "control": self.on_control}
        handler[conn.kind](conn)

    # --------------------------------------------------------------- RTDE
    def on_rtde(self, conn: Conn) -> None:
        try:
            messages = wire.split_messages(conn.inbuf)
        except ValueError as e:
            self.log("rtde_error", error=str(e))
            self.close(conn)
            return
        for command, payload in messages:
            if command == wire.REQUEST_PROTOCOL_VERSION:
                version = int.from_bytes(payload[:2], "big") if len(payload) >= 2 else 0
                ok = 1 if version in (1, wire.PROTOCOL_VERSION) else 0
                self.queue(conn, wire.frame(command, bytes([ok])))
            elif command == wire.GET_URCONTROL_VERSION:
                self.queue(conn, wire.frame(command, struct.pack(">IIII", *self.params.controller_version)))
            elif command == wire.CONTROL_PACKAGE_SETUP_OUTPUTS:
                freq = struct.unpack(">d", payload[:8])[0] if len(payload) >= 8 else 125.0
                names = wire.parse_names(payload[8:])
                recipe = wire.output_recipe(1, names, freq)
                conn.outputs = recipe
                conn.send_every = max(1, round(self.params.tick_hz / max(min(freq, self.params.tick_hz), 1e-3)))
                self.queue(conn, wire.frame(command, recipe.setup_reply()))
            elif command == wire.CONTROL_PACKAGE_SETUP_INPUTS:
                names = wire.parse_names(payload)
                fd = conn.sock.fileno()
                taken = {n for n in names if self.in_use.get(n, fd) != fd}
                recipe = wire.input_recipe(len(conn.inputs) + 1, names, taken)
                conn.inputs[recipe.recipe_id] = recipe
                if recipe.valid:
                    for n in names:
                        self.in_use[n] = fd
                self.queue(conn, wire.frame(command, recipe.setup_reply()))
            elif command == wire.CONTROL_PACKAGE_START:
                ok = conn.outputs is not None and conn.outputs.valid
                conn.started = ok
                self.queue(conn, wire.frame(command, bytes([1 if ok else 0])))
            elif command == wire.CONTROL_PACKAGE_PAUSE:
                conn.started = False
                self.queue(conn, wire.frame(command, bytes([1])))
            elif command == wire.DATA_PACKAGE:
                if not payload or self.silent_until is not None:
                    continue  # a silent link delivers nothing: the RTDE watchdog sees no kicks
                recipe = conn.inputs.get(payload[0])
                if recipe is None or not recipe.valid:
                    self.log("rtde_error", error=f"data package for unknown recipe {payload[0]}")
                    continue
                now = time.monotonic()
                values = recipe.unpack(payload[1:])
                self.in_regs.update(values)
                for name in values:
                    self.in_reg_time[name] = now
            elif command == wire.TEXT_MESSAGE:
                continue
            else:
                self.log("rtde_error", error=f"unknown command {command}")

    # --------------------------------------------------------------- dashboard
    def on_dashboard(self, conn: Conn) -> None:
        while b"\n" in conn.inbuf:
            line, _, rest = bytes(conn.inbuf).partition(b"\n")
            conn.inbuf = bytearray(rest)
            request = line.decode("utf-8", "replace").strip()
            reply = self.dashboard_reply(request)
            self.queue(conn, (reply + "\n").encode())
            if request in ("quit", "shutdown"):
                self.close(conn)
                return

    def dashboard_reply(self, request: str) -> str:
        r = request.lower()
        v = self.params.controller_version
        running = self.script.running
        pstop = self.protective_active()
        if r == "polyscopeversion":
            return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Nov 10 2021)"
        if r == "get serial number":
            return self.params.serial_number
        if r == "is in remote control":
            return "true"
        if r == "get robot model":
            return "UR5"
        if r == "robotmode":
            return "Robotmode: RUNNING"
        if r == "safetymode":
            return "Safetymode: PROTECTIVE_STOP" if pstop else "Safetymode: NORMAL"
        if r == "safetystatus":
            return "Safetystatus: PROTECTIVE_STOP" if pstop else "Safetystatus: NORMAL"
        if r == "programstate":
            return "PLAYING rtde_control" if running else "STOPPED <unnamed>"
        if r == "running":
            return f"Program running: {'true' if running else 'false'}"
        if r == "get loaded program":
            return "No program loaded"
        if r == "isprogramsaved":
            return "true <unnamed>"
        if r == "stop":
            self.script.stop_program("dashboard stop")
            return "Stopped"
        if r == "pause":
            return "Pausing program"
        if r == "play":
            return "Failed to execute: play"
        if r == "unlock protective stop":
            if not pstop:
                return "Protective stop releasing"
            self.arm.unlock()
            self.log("protective_stop_unlocked")
            return "Protective stop releasing"
        if r == "close safety popup":
            return "closing safety popup"
        if r == "close popup":
            return "closing popup"
        if r == "power on":
            return "Powering on"
        if r == "power off":
            return "Powering off"
        if r == "brake release":
            return "Brake releasing"
        if r == "restart safety":
            return "Restarting safety"
        if r == "quit":
            return "Disconnected"
        if r == "shutdown":
            return "Shutting down"
        if r.startswith("addtolog"):
            return "Added log message"
        if r.startswith("popup"):
            return "showing popup"
        return f"could not understand: '{request}'"

    # --------------------------------------------------------------- script port
    def on_script_data(self, conn: Conn) -> None:
        text = conn.inbuf.decode("utf-8", "replace")
        # a program is "def name():" ... up to a top-level "end"
        while True:
            m = re.search(r"^def [^\n]*:\n.*?^end[ \t]*\n", text, flags=re.S | re.M)
            if m is None:
                break
            self.on_script(m.group(0))
            text = text[m.end() :]
        conn.inbuf = bytearray(text.encode())

    def on_script(self, source: str) -> None:
        if "def rtde_control():" in source and "RTDE Control Script" in source:
            if self.protective_active():
                self.log("script_rejected", reason="protective stop")
                return
            self.script.load(source)
        else:
            first = source.strip().splitlines()[0] if source.strip() else ""
            self.log("script_ignored", first_line=first[:80])

    # --------------------------------------------------------------- control port
    def on_control(self, conn: Conn) -> None:
        while b"\n" in conn.inbuf:
            line, _, rest = bytes(conn.inbuf).partition(b"\n")
            conn.inbuf = bytearray(rest)
            try:
                reply = self.control_reply(json.loads(line))
            except Exception as e:  # a bad request must not kill the controller
                reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            self.queue(conn, (json.dumps(reply) + "\n").encode())

    def control_reply(self, req: dict) -> dict:
        op = req.get("op")
        if op == "fault":
            fault = FaultSpec.model_validate({k: v for k, v in req.items() if k != "op"})
            controller_faults([fault])
            self.arm_or_inject(fault)
            return {"ok": True}
        if op == "status":
            return {
                "ok": True,
                "t": time.monotonic(),
                "ticks": self.ticks,
                "tcp_pose_mm": self.probe_to_cmd(self._last_pose).tolist(),
                "probe_pose_mm": self._last_pose.tolist(),
                "velocity_mm_s": self.velocity_mm_s.tolist(),
                "force_n": self.contact_wrench()[:3].tolist(),
                "program_running": self.script.running,
                "protective_stop": self.protective_active(),
                "mode": self.script.mode,
                "connections": sorted(c.kind for c in self.conns.values()),
            }
        if op == "events":
            since = float(req.get("since", 0.0))
            return {"ok": True, "events": [e.__dict__ for e in self.events if e.t >= since]}
        if op == "set_pose":
            self.motion = None
            self.arm.set_pose(np.asarray(req["T_base_from_probe"], dtype=float))
            self._last_pose = self.arm.pose()
            return {"ok": True}
        if op == "shutdown":
            self.stopped = True
            return {"ok": True}
        return {"ok": False, "error": f"unknown op {op!r}"}

    # --------------------------------------------------------------- loop
    def serve_forever(self) -> None:
        self.open_listeners()
        print(f"fake_ur: serving on {self.params.host} (RTDE {RTDE_PORT}, dashboard {DASHBOARD_PORT}, "
              f"script {SCRIPT_PORT}, control {self.params.control_port})", flush=True)
        next_tick = time.monotonic()
        while not self.stopped:
            timeout = next_tick - time.monotonic()
            for key, mask in self.sel.select(timeout=max(0.0, timeout)):
                role, ref = key.data
                if role == "listen":
                    self.accept(key.fileobj, ref)  # type: ignore[arg-type]
                    continue
                conn = self.conns.get(ref)
                if conn is None:
                    continue
                if mask & selectors.EVENT_WRITE:
                    self.flush(conn)
                if mask & selectors.EVENT_READ and not conn.closing:
                    self.readable(conn)
            now = time.monotonic()
            if now >= next_tick:
                self.tick()
                next_tick += self.dt
                if now - next_tick > 0.1:  # fell far behind (machine busy): do not burst
                    next_tick = now + self.dt
        for conn in list(self.conns.values()):
            self.close(conn)
        for lst in self.listeners.values():
            lst.close()


def _with_defaults(values: dict[str, object], recipe: wire.Recipe) -> dict[str, object]:
    """Fill recipe variables the controller does not model with zeros of the right shape."""
    zero = {"VECTOR6D": [0.0] * 6, "VECTOR3D": [0.0] * 3, "VECTOR6INT32": [0] * 6, "DOUBLE": 0.0}
    missing = [n for n in recipe.names if n not in values]
    if not missing:
        return values
    out = dict(values)
    for n, t in zip(recipe.names, recipe.types):
        if n not in out:
            out[n] = zero.get(t, 0)
    return out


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
