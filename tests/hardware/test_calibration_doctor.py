"""Calibration files (load errors are one clear line) and ``doctor`` with nothing connected and against stand-ins."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from liverfsm.drivers.base import Calibration, CameraIntrinsics
from liverfsm.drivers.calibration import CalibrationError, load_calibration, save_calibration
from liverfsm.drivers.doctor import doctor_command, register, run_doctor
from liverfsm.drivers.hardware import HardwareSettings
from liverfsm.geometry import make_T, rot_z

from .conftest import next_loopback
from .rs_recording import write_recording


def test_calibration_round_trips_yaml_and_json(tmp_path: Path) -> None:
    cal = Calibration(
        T_flange_from_probe=make_T(rot_z(0.01), [1.0, 0.5, 165.2]).tolist(), us_spacing_mm=(0.21, 0.25), us_crop=(10, 20, 300, 400)
    )
    for name in ("cal.yaml", "cal.json"):
        back = load_calibration(save_calibration(cal, tmp_path / name))
        assert np.allclose(back.T_flange_from_probe, cal.T_flange_from_probe)
        assert back.us_spacing_mm == (0.21, 0.25) and back.us_crop == (10, 20, 300, 400)
        assert np.allclose(back.T_tcp_from_camera(), cal.T_tcp_from_camera())


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("missing.yaml", None, "missing.yaml: calibration file not found"),
        ("bad.yaml", "us_spacing_mm: [0.3, 0.3\nus_crop: 1\n", "bad.yaml:"),
        ("bad.json", '{"us_spacing_mm": [0.3, 0.3],}', "bad.json:1: not valid JSON"),
        ("list.yaml", "- 1\n- 2\n", "expected a mapping"),
        ("typo.yaml", "us_spacing: [0.3, 0.3]\n", "us_spacing: Extra inputs are not permitted"),
        ("neg.yaml", "us_spacing_mm: [0.3, -0.1]\n", "us_spacing_mm: spacing must be positive"),
        ("skew.yaml", "T_flange_from_probe: [[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 165], [0, 0, 0, 1]]\n", "T_flange_from_probe: rotation part is not orthonormal"),
        ("row.yaml", "T_flange_from_camera: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]\n", "T_flange_from_camera: last row"),
        ("cal.txt", "x: 1\n", "unknown calibration format"),
    ],
)
def test_calibration_errors_name_the_file_and_field(tmp_path: Path, name: str, text: str | None, message: str) -> None:
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    with pytest.raises(CalibrationError) as err:
        load_calibration(path)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_doctor_with_nothing_connected_says_not_reachable(tmp_path: Path) -> None:
    settings = HardwareSettings.model_validate(
        {"robot": {"host": next_loopback(), "connect_timeout_s": 0.5}, "probe": {"source": str(tmp_path / "none.avi")}}
    )
    lines = run_doctor(settings)
    by = {(l.device, l.check): l for l in lines}
    assert len(lines) == 9 and not any(l.ok for l in lines)
    assert "not reachable" in by["robot", "reachable"].detail
    assert "no RealSense camera connected" in by["camera", "reachable"].detail
    assert "not found" in by["probe", "reachable"].detail
    assert "no calibration_file" in by["probe", "calibrated"].detail


def _write_video(path: Path) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (64, 48))
    for i in range(10):
        writer.write(np.full((48, 64, 3), 10 * i, np.uint8))
    writer.release()
    return path


def test_doctor_command_against_the_stand_ins(tmp_path: Path, fake_factory, capsys: pytest.CaptureFixture) -> None:
    fake = fake_factory("--profile", "ideal", "--surface", "plane")
    intr = CameraIntrinsics(width=32, height=24, fx=30.0, fy=30.0, cx=16.0, cy=12.0)
    rec = write_recording(tmp_path / "cam.db3", [np.zeros((24, 32, 3), np.uint8)] * 3, [np.full((24, 32), 250.0, np.float32)] * 3, intr, intr)
    cal = save_calibration(Calibration(us_crop=(0, 0, 64, 48)), tmp_path / "cal.yaml")
    mission = tmp_path / "bench.yaml"
    drivers = {
        "backend": "hardware",
        "robot": {"host": "192.0.2.1"},
        "camera": {"recording": str(rec)},
        "probe": {"source": str(_write_video(tmp_path / "probe.avi"))},
        "calibration_file": str(cal),
    }
    mission.write_text(json.dumps({"name": "bench", "drivers": drivers}))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["doctor", str(mission), "--set", f"drivers.robot.host={fake.host}"])
    code = doctor_command(args)
    out = capsys.readouterr().out
    assert code == 0, out
    lines = out.strip().splitlines()
    assert len(lines) == 9 and all(" ok " in line for line in lines)
    assert "URSoftware 5.11" in out and "RTDE at 500 Hz" in out and "64x48 frames" in out and "32x24 colour" in out
    # a bad drivers section is one line and exit 2
    mission.write_text(json.dumps({"name": "bench", "drivers": {"backend": "hardware", "robot": {}}}))
    assert doctor_command(parser.parse_args(["doctor", str(mission)])) == 2
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "robot.host" in out and "Traceback" not in out
