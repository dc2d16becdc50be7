"""ur_rtde's control script as the fake UR controller runs it: the URScript register protocol.

The client uploads ``rtde_control.script`` and then talks to it through RTDE registers: the
command number in input int register 0 (at the script's ``reg_offset_int``), arguments in
the input double registers, "ready"/"done" in output int register 0 and an asynchronous
move's progress in output int register 2. :class:`ControlScript` is that script as a state
machine stepped once per controller tick; :data:`_COMMANDS` maps each command it emulates.
"""

from __future__ import annotations

import re
import sys
import time
from typing import TYPE_CHECKING, Callable

import numpy as np

from liverfsm.drivers.sim.fake_ur_motion import LinearMotion, ServoMotion, SpeedMotion
from liverfsm.drivers.trajectory import linear_profile
from liverfsm.drivers.ur_protocol import DONE_WITH_CMD, RDY_FOR_CMD, REALTIME_CMDS
from liverfsm.geometry import T_from_ur_pose, ur_pose_from_T

if TYPE_CHECKING:
    from liverfsm.drivers.sim.fake_ur import FakeURController


class ControlScript:
    """ur_rtde's control script, as a register state machine stepped once per tick.

    Mirrors ``scripts/rtde_control.script``: the main loop reads the command register; real
    time commands are processed and answered "ready" at once, the others run once per
    command (``executing_cmd``) and answer "done"; blocking ones (sync moveL, stopl,
    moveUntilContact) keep the main loop busy until the motion ends.
    """

    def __init__(self, ctl: FakeURController) -> None:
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
        """Run one command of ur_rtde's control script (its number in input int register 0)."""
        self.ctl.log("command", cmd=cmd)
        handler = _COMMANDS.get(cmd)
        if handler is None:
            self._unsupported(cmd)
        else:
            handler(self, cmd)

    def _movel(self, cmd: int) -> None:
        ctl = self.ctl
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

    def _zero_ftsensor(self, cmd: int) -> None:
        self.ctl.ft_offset = self.ctl.raw_wrench().copy()
        self._done()

    def _speedl(self, cmd: int) -> None:
        ctl = self.ctl
        xd = self.vec_in(0)
        accel = self.in_f(6) * 1000.0
        self._finish_async_move()
        ctl.motion = SpeedMotion(ctl.velocity_mm_s, xd[:3] * 1000.0, accel)
        self.mode = "speed"

    def _servol(self, cmd: int) -> None:
        ctl = self.ctl
        target = ctl.cmd_to_probe(self.pose_in(0))
        self._finish_async_move()
        if isinstance(ctl.motion, ServoMotion):
            ctl.motion.target = target
        else:
            ctl.motion = ServoMotion(target, ctl.params.servo_max_speed_mm_s)
        self.mode = "servo"

    def _speed_or_servo_stop(self, cmd: int) -> None:
        """speed_stop, servo_stop: kill the thread, then stopl."""
        ctl = self.ctl
        ctl.log("stop_received", cmd=cmd, tick=ctl.ticks)
        if ctl.faults.fire_armed("stop"):
            return
        self._stop_motion_blocking(self.in_f(0) * 1000.0)
        self._done()

    def _stopl(self, cmd: int) -> None:
        """stopl / stopj (asynchronous when input int register 1 is 1)."""
        ctl = self.ctl
        ctl.log("stop_received", cmd=cmd, tick=ctl.ticks)
        if ctl.faults.fire_armed("stop"):
            return
        self._finish_async_move()
        decel = self.in_f(0) * 1000.0
        if self.in_i(1) == 1:
            ctl.brake(decel)
            self.mode = "stop" if ctl.motion is not None else "idle"
        else:
            self._stop_motion_blocking(decel)
        self._done()

    def _set_tcp(self, cmd: int) -> None:
        self.ctl.T_flange_from_tcp = T_from_ur_pose(self.vec_in(0))
        self._done()

    def _get_tcp_offset(self, cmd: int) -> None:
        for k, v in enumerate(ur_pose_from_T(self.ctl.T_flange_from_tcp)):
            self.out_f(k, v)
        self._done()

    def _is_steady(self, cmd: int) -> None:
        ctl = self.ctl
        self.out_i(1, int(ctl.motion is None and float(np.linalg.norm(ctl.velocity_mm_s)) < 1e-3))
        self._done()

    def _protective_stop(self, cmd: int) -> None:
        self.ctl.protective_stop("triggered by the client")

    def _set_watchdog(self, cmd: int) -> None:
        self.watchdog_hz = max(self.in_f(0), 1e-3)
        self.ctl.in_reg_time[f"input_int_register_{self.off_i}"] = time.monotonic()
        self._done()

    def _move_until_contact(self, cmd: int) -> None:
        """Blocking: speedl until the contact force passes the threshold."""
        ctl = self.ctl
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

    def _set_payload(self, cmd: int) -> None:
        """Nothing to simulate."""
        self._done()

    def _stop_script(self, cmd: int) -> None:
        self.ctl.log("stop_script")
        self.stop_program("stop script command")

    def _unsupported(self, cmd: int) -> None:
        self.ctl.log("unsupported_command", cmd=cmd)
        print(f"fake_ur: command {cmd} is not emulated; answered done", file=sys.stderr, flush=True)
        self._done()


_COMMANDS: dict[int, Callable[[ControlScript, int], None]] = {
    3: ControlScript._movel,
    8: ControlScript._zero_ftsensor,
    10: ControlScript._speedl,
    24: ControlScript._servol,
    15: ControlScript._speed_or_servo_stop,
    16: ControlScript._speed_or_servo_stop,
    33: ControlScript._stopl,
    34: ControlScript._stopl,
    29: ControlScript._set_tcp,
    40: ControlScript._get_tcp_offset,
    47: ControlScript._is_steady,
    31: ControlScript._protective_stop,
    35: ControlScript._set_watchdog,
    51: ControlScript._move_until_contact,
    17: ControlScript._set_payload,
    255: ControlScript._stop_script,
}
"""ur_rtde's control-script command numbers (rtde_control_interface.h) -> what the fake does."""
