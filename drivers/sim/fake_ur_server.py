"""The fake UR controller's network side: the RTDE, dashboard, script and control ports.

:class:`URServer` is the socket loop of :class:`~liverfsm.drivers.sim.fake_ur.FakeURController`
(its base class): it accepts ur_rtde's connections, answers RTDE's setup and streams the
controller's state to each output recipe every tick, feeds RTDE inputs into the registers
the control script reads, answers the dashboard server's requests, hands uploaded programs
to the script and serves the JSON-lines control port (faults, status, events).
"""

from __future__ import annotations

import json
import re
import selectors
import socket
import struct
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from liverfsm.drivers.sim import rtde_wire as wire
from liverfsm.drivers.sim.faults import FaultSpec, controller_faults
from liverfsm.drivers.ur_protocol import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT

if TYPE_CHECKING:
    from liverfsm.drivers.sim.fake_ur import Event, FakeURParams
    from liverfsm.drivers.sim.fake_ur_faults import ControllerFaults
    from liverfsm.drivers.sim.fake_ur_motion import ArmModel, Motion
    from liverfsm.drivers.sim.fake_ur_script import ControlScript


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


class URServer(ABC):
    """The controller's sockets; the controller's state is the subclass's (declared here)."""

    params: FakeURParams
    arm: ArmModel
    script: ControlScript
    faults: ControllerFaults
    motion: Motion | None
    sel: selectors.BaseSelector
    conns: dict[int, Conn]
    listeners: dict[str, socket.socket]
    in_regs: dict[str, object]
    in_reg_time: dict[str, float]
    in_use: dict[str, int]
    events: Any  # deque[Event]
    ticks: int
    velocity_mm_s: np.ndarray
    _last_pose: np.ndarray
    stopped: bool

    @abstractmethod
    def log(self, kind: str, **detail: object) -> None: ...

    @abstractmethod
    def state_values(self) -> dict[str, object]: ...

    @abstractmethod
    def protective_active(self) -> bool: ...

    @abstractmethod
    def contact_wrench(self) -> np.ndarray: ...

    @abstractmethod
    def probe_to_cmd(self, T_base_from_probe: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def tick(self) -> None: ...

    def send_outputs(self) -> None:
        if self.faults.silent:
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
                if not payload or self.faults.silent:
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
        """The dashboard server's answer to one request line (state-dependent ones first)."""
        r = request.lower()
        v = self.params.controller_version
        running = self.script.running
        pstop = self.protective_active()
        if r == "polyscopeversion":
            return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Nov 10 2021)"
        if r == "get serial number":
            return self.params.serial_number
        if r in ("safetymode", "safetystatus"):
            return f"{r.capitalize()}: {'PROTECTIVE_STOP' if pstop else 'NORMAL'}"
        if r == "programstate":
            return "PLAYING rtde_control" if running else "STOPPED <unnamed>"
        if r == "running":
            return f"Program running: {'true' if running else 'false'}"
        if r == "stop":
            self.script.stop_program("dashboard stop")
            return "Stopped"
        if r == "unlock protective stop":
            if pstop:
                self.arm.unlock()
                self.log("protective_stop_unlocked")
            return "Protective stop releasing"
        if r in _DASHBOARD_FIXED:
            return _DASHBOARD_FIXED[r]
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
            self.faults.arm_or_inject(fault)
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


_DASHBOARD_FIXED = {
    "is in remote control": "true",
    "get robot model": "UR5",
    "robotmode": "Robotmode: RUNNING",
    "get loaded program": "No program loaded",
    "isprogramsaved": "true <unnamed>",
    "pause": "Pausing program",
    "play": "Failed to execute: play",
    "close safety popup": "closing safety popup",
    "close popup": "closing popup",
    "power on": "Powering on",
    "power off": "Powering off",
    "brake release": "Brake releasing",
    "restart safety": "Restarting safety",
    "quit": "Disconnected",
    "shutdown": "Shutting down",
}
"""Dashboard requests whose answer never depends on the controller's state."""
