"""``liverfsm doctor MISSION``: is each configured device reachable, streaming and calibrated?

One line per check, never a traceback: the bench operator runs this before a mission. The
robot checks speak the dashboard's text protocol and a short RTDE session (after the
timeout-guarded :func:`liverfsm.drivers.ur5e.probe_controller`); no control script is
uploaded, nothing moves.
"""

from __future__ import annotations

import argparse
import socket
import time
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ValidationError

from liverfsm.cancel import CancelScope
from liverfsm.drivers.calibration import CalibrationError, load_calibration
from liverfsm.drivers.realsense import CameraError, RealSenseCamera
from liverfsm.drivers.ur5e import RobotConnectionError, probe_controller
from liverfsm.drivers.ur_protocol import DASHBOARD_PORT
from liverfsm.drivers.video_probe import ProbeError, VideoProbe

if TYPE_CHECKING:  # the bench's settings hold the twin's (hardware in the loop): imported when a check runs
    from liverfsm.drivers.hardware import HardwareSettings
    from liverfsm.drivers.sim.backend import SimRig
    from liverfsm.drivers.twin_sensors import TwinCameraSettings, TwinProbeSettings, TwinSpec

Check = Literal["reachable", "streaming", "calibrated"]


class DoctorLine(BaseModel):
    device: str  # robot | camera | probe | calibration
    check: Check
    ok: bool
    detail: str

    def render(self) -> str:
        return f"{self.device:<12}{self.check:<11}{'ok' if self.ok else 'FAIL':<5}{self.detail}"


def dashboard_query(host: str, commands: list[str], timeout_s: float) -> list[str]:
    """Send dashboard commands and return their one-line replies (the greeting skipped)."""
    with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as s:
        s.settimeout(timeout_s)
        f = s.makefile("rwb")
        f.readline()  # greeting
        replies = []
        for cmd in commands:
            f.write((cmd + "\n").encode())
            f.flush()
            replies.append(f.readline().decode("utf-8", "replace").strip())
        return replies


def check_robot(settings: HardwareSettings) -> list[DoctorLine]:
    host = settings.robot.host
    timeout = settings.robot.connect_timeout_s
    try:
        probe_controller(host, timeout)
        version, mode, safety, serial = dashboard_query(
            host, ["PolyscopeVersion", "robotmode", "safetystatus", "get serial number"], timeout
        )
    except (RobotConnectionError, OSError) as e:
        return [
            DoctorLine(device="robot", check="reachable", ok=False, detail=f"not reachable: {e}"),
            DoctorLine(device="robot", check="streaming", ok=False, detail="skipped (not reachable)"),
        ]
    lines = [DoctorLine(device="robot", check="reachable", ok=True, detail=f"{host}: {version}, serial {serial}, {mode}, {safety}")]
    import rtde_receive

    try:
        r = rtde_receive.RTDEReceiveInterface(host, settings.robot.rtde_frequency_hz, ["timestamp", "actual_TCP_pose"])
    except RuntimeError as e:
        lines.append(DoctorLine(device="robot", check="streaming", ok=False, detail=f"RTDE session failed: {e}"))
        return lines
    try:
        t0, w0 = r.getTimestamp(), time.monotonic()
        time.sleep(0.2)
        t1, w1 = r.getTimestamp(), time.monotonic()
        rate = (t1 - t0) / (w1 - w0)
        pose = r.getActualTCPPose()
        ok = t1 > t0 and 0.5 < rate < 2.0
        detail = f"RTDE at {settings.robot.rtde_frequency_hz:g} Hz, controller clock x{rate:.2f} of wall time; TCP at " + ", ".join(
            f"{1000 * v:.1f}" for v in pose[:3]
        ) + " mm"
        lines.append(DoctorLine(device="robot", check="streaming", ok=ok, detail=detail if ok else f"state not advancing: {detail}"))
    finally:
        r.disconnect()
    return lines


def check_camera(settings: HardwareSettings) -> list[DoctorLine]:
    s = settings.camera
    cam = RealSenseCamera(s)
    name = f"recording {s.recording}" if s.recording else (f"serial {s.serial}" if s.serial else "any RealSense")
    try:
        cam.open()
    except (CameraError, RuntimeError) as e:
        return [
            DoctorLine(device="camera", check="reachable", ok=False, detail=f"{name}: not reachable: {e}"),
            DoctorLine(device="camera", check="streaming", ok=False, detail="skipped (not reachable)"),
        ]
    lines = [DoctorLine(device="camera", check="reachable", ok=True, detail=f"{name} open (serial {cam.serial or '?'})")]
    try:
        f = cam.capture()
        valid = float((f.depth_mm > 0).mean())
        lines.append(
            DoctorLine(
                device="camera",
                check="streaming",
                ok=True,
                detail=f"{f.intrinsics.width}x{f.intrinsics.height} colour, aligned depth {100 * valid:.0f} % valid, fx {f.intrinsics.fx:.1f} px",
            )
        )
    except CameraError as e:
        lines.append(DoctorLine(device="camera", check="streaming", ok=False, detail=str(e)))
    finally:
        cam.close()
    return lines


def check_probe(settings: HardwareSettings) -> list[DoctorLine]:
    s = settings.probe
    probe = VideoProbe(s.model_copy(update={"open_timeout_s": min(s.open_timeout_s, 3.0)}))
    try:
        probe.open()
    except ProbeError as e:
        return [
            DoctorLine(device="probe", check="reachable", ok=False, detail=f"capture {s.source!r}: not reachable: {e}"),
            DoctorLine(device="probe", check="streaming", ok=False, detail="skipped (not reachable)"),
        ]
    lines = [DoctorLine(device="probe", check="reachable", ok=True, detail=f"capture {s.source!r} open")]
    try:
        first = probe.frame()
        second = probe.frame(newer_than_s=first.t_s)
        fps = 1.0 / max(second.t_s - first.t_s, 1e-6)
        h, w = second.image.shape
        lines.append(DoctorLine(device="probe", check="streaming", ok=True, detail=f"{w}x{h} frames at about {fps:.0f} fps"))
    except ProbeError as e:
        lines.append(DoctorLine(device="probe", check="streaming", ok=False, detail=str(e)))
    finally:
        probe.close()
    return lines


def check_calibration(settings: HardwareSettings) -> list[DoctorLine]:
    path = settings.calibration_file
    if path is None:
        detail = "no calibration_file: nominal offsets only (not calibrated for this bench)"
        return [DoctorLine(device=d, check="calibrated", ok=False, detail=detail) for d in ("robot", "camera", "probe")]
    try:
        cal = load_calibration(path)
    except CalibrationError as e:
        return [DoctorLine(device=d, check="calibrated", ok=False, detail=str(e)) for d in ("robot", "camera", "probe")]
    tp = [row[3] for row in cal.T_flange_from_probe[:3]]
    tc = [row[3] for row in cal.T_flange_from_camera[:3]]
    crop = f", crop {cal.us_crop}" if cal.us_crop else ", no crop"
    if cal.us_fan is not None:
        crop += f", fan R {cal.us_fan.radius_mm:g} mm, {cal.us_fan.angle_deg:g} deg, {cal.us_fan.depth_mm:g} mm deep"
    return [
        DoctorLine(device="robot", check="calibrated", ok=True, detail=f"{path}: probe tip at " + ", ".join(f"{v:.1f}" for v in tp) + " mm on the flange"),
        DoctorLine(device="camera", check="calibrated", ok=True, detail=f"{path}: camera at " + ", ".join(f"{v:.1f}" for v in tc) + " mm on the flange"),
        DoctorLine(device="probe", check="calibrated", ok=True, detail=f"{path}: spacing {cal.us_spacing_mm} mm{crop}"),
    ]


def check_twin(device: str, settings: TwinCameraSettings | TwinProbeSettings, spec: TwinSpec, twin: SimRig | Exception) -> list[DoctorLine]:
    """A device the twin stands in for: its world builds, and it renders at the twin's start pose."""
    from liverfsm.drivers.twin_sensors import TwinCameraSettings

    name = f"twin (seed {spec.seed}, {spec.profile})"
    if isinstance(twin, Exception):
        return [
            DoctorLine(device=device, check="reachable", ok=False, detail=f"{name}: cannot build the world: {twin}"),
            DoctorLine(device=device, check="streaming", ok=False, detail="skipped (not reachable)"),
        ]
    where = f"rendered at the robot's pose from the world of `liverfsm sim-ur --seed {spec.seed} --profile {spec.profile}`"
    lines = [DoctorLine(device=device, check="reachable", ok=True, detail=f"{name}: {where}")]
    if isinstance(settings, TwinCameraSettings):
        f = twin.camera.capture()
        valid = float((f.depth_mm > 0).mean())
        detail = f"{f.intrinsics.width}x{f.intrinsics.height} colour, aligned depth {100 * valid:.0f} % valid at the start pose"
    else:
        u = twin.probe.frame()
        h, w = u.image.shape
        detail = f"{w}x{h} B-mode frames at {settings.frame_rate_hz:g} fps, {u.spacing_mm[0]:g} mm pixels (blank until the probe touches)"
    lines.append(DoctorLine(device=device, check="streaming", ok=True, detail=detail))
    return lines


def run_doctor(settings: HardwareSettings) -> list[DoctorLine]:
    """Every check, robot first; each device's failures stay on its own lines."""
    from liverfsm.drivers.sim.backend import make_sim_rig
    from liverfsm.drivers.twin_sensors import TwinCameraSettings, TwinProbeSettings, twin_spec_of

    calibrated = {line.device: line for line in check_calibration(settings)}
    spec = twin_spec_of(settings.camera, settings.probe)
    twin: SimRig | Exception | None = None
    if spec is not None:
        try:
            twin = make_sim_rig(spec.sim_settings(), CancelScope(), None)
        except Exception as e:  # a line, not a traceback
            twin = e
    lines: list[DoctorLine] = []
    for device, check in (("robot", check_robot), ("camera", check_camera), ("probe", check_probe)):
        device_settings = getattr(settings, device)
        if isinstance(device_settings, (TwinCameraSettings, TwinProbeSettings)) and spec is not None and twin is not None:
            lines.extend(check_twin(device, device_settings, spec, twin))
        else:
            lines.extend(check(settings))
        lines.append(calibrated[device])
    return lines


def settings_from_mission(path: Path, overrides: list[str]) -> HardwareSettings:
    """The ``drivers:`` section of a mission (with ``--set`` overrides) as hardware settings."""
    from liverfsm.drivers.hardware import HardwareSettings
    from liverfsm.yamlsource import apply_overrides, load_document

    doc = load_document(path)
    if overrides:
        apply_overrides(doc, overrides, creatable=frozenset({"drivers"}))
    drivers = dict((doc.data or {}).get("drivers") or {})
    backend = drivers.pop("backend", "hardware")
    if backend != "hardware":
        raise ValueError(f"{path}: drivers.backend is {backend!r}; doctor checks hardware missions")
    return HardwareSettings.model_validate(drivers)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``doctor`` to the ``liverfsm`` command line."""
    p = subparsers.add_parser("doctor", help="check the bench's devices: reachable, streaming, calibrated")
    p.add_argument("mission", type=Path, help="a hardware mission file (its drivers: section is checked)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override, e.g. drivers.robot.host=127.0.0.5")
    p.set_defaults(func=doctor_command)


def doctor_command(args: argparse.Namespace) -> int:
    """Print the lines; exit 0 when every check passed, 1 when one failed, 2 for a bad mission."""
    try:
        settings = settings_from_mission(args.mission, args.overrides)
    except ValidationError as e:
        first = e.errors()[0]
        print(f"{args.mission}: drivers.{'.'.join(str(p) for p in first['loc'])}: {first['msg']}")
        return 2
    except Exception as e:  # a bad file must give a line, not a traceback
        print(f"{args.mission}: {e}")
        return 2
    lines = run_doctor(settings)
    for line in lines:
        print(line.render())
    return 0 if all(line.ok for line in lines) else 1
