"""The recording's parts on small data: the US image plane's geometry, the telemetry's
decimation (peaks and the tripping tick kept), H_US points, the review summary, the viewer
sinks (file + live viewer over gRPC), the 3D eye's framing and focus, the mission graph's outcome labels."""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from pydantic import BaseModel

from liverfsm.drivers.base import RobotTick
from liverfsm.geometry import T_probe_from_image
from liverfsm.record import RunRecorder, StateRecord, Summary
from liverfsm.review import has_display, review
from liverfsm.states.recording import Telemetry, T_probe_from_plane, mask_points_mm, us_pinhole
from tests.recording.helpers import RERUN, Rrd, verify


def test_us_pixels_land_where_the_probe_geometry_puts_them() -> None:
    shape, spacing = (180, 240), (0.3, 0.4)
    T = T_probe_from_plane(shape, spacing, offset_mm=5.0)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)  # a rotation: the image is not mirrored
    pin = us_pinhole(shape, spacing, offset_mm=5.0)
    K = np.asarray(pin.image_from_camera.as_arrow_array().to_pylist()[0]).reshape(3, 3).T  # column-major
    rng = np.random.default_rng(0)
    for col, row in rng.uniform([0, 0], [shape[1] - 1, shape[0] - 1], size=(20, 2)):
        # the pinhole's ray through pixel centre (col + 0.5, row + 0.5), at its image plane depth
        ray = np.linalg.inv(K) @ np.array([col + 0.5, row + 0.5, 1.0])
        p_cam = ray * 5.0 / ray[2]
        p_probe = T @ np.append(p_cam, 1.0)
        expected = T_probe_from_image(shape, spacing) @ np.array([col, row, 0.0, 1.0])
        np.testing.assert_allclose(p_probe[:3], expected[:3], atol=1e-9)


def _ticks(n: int, spike_at: int, spike_n: float, dt: float = 0.002) -> list[RobotTick]:
    out = []
    for k in range(n):
        f = spike_n if k == spike_at else 10.0 + 0.001 * k
        out.append(RobotTick(k * dt, np.array([400.0 + 0.01 * k, 0.0, 100.0]), np.array([0.0, 0.0, f]), 10.0, True))
    return out


def test_telemetry_decimates_to_50_hz_and_keeps_spikes(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, Summary(mission="t"))
    tel = Telemetry(rec, limit_n=None)
    for tick in _ticks(1000, spike_at=123, spike_n=30.0):  # 2 s at 500 Hz; the spike inside a window
        assert tel.check(tick) is None
    tel.flush()
    rec.close()
    rrd = Rrd(tmp_path / "run.rrd")
    t, force = rrd.scalars("plots/force/contact")
    assert len(t) == 100
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-6)
    assert force.max() == pytest.approx(30.0)  # the window's peak, not its last tick
    tcp = rrd.rows("world/robot/tcp", "Transform3D:translation")
    assert len(tcp) == 100 and tcp[-1][1][0][0] == pytest.approx(400.0 + 0.01 * 990)
    path = rrd.rows("world/robot/trajectory", "LineStrips3D:strips")[-1][1][0]
    assert np.all(np.linalg.norm(np.diff(np.asarray(path), axis=0), axis=1) >= 1.0 - 1e-9)
    assert verify(tmp_path / "run.rrd").returncode == 0


def test_telemetry_sends_the_tick_over_the_limit_at_once(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, Summary(mission="t"))
    tel = Telemetry(rec, limit_n=25.0)
    for tick in _ticks(130, spike_at=127, spike_n=31.5):  # the run would stop at the spike
        tel.check(tick)
    rec.close()  # no flush: the over-limit tick was sent when it came
    t, force = Rrd(tmp_path / "run.rrd").scalars("plots/force/contact")
    assert t[-1] == pytest.approx(127 * 0.002) and force[-1] == pytest.approx(31.5)
    lim_t, lim = Rrd(tmp_path / "run.rrd").scalars("plots/force/limit")
    assert set(lim.tolist()) == {25.0}


def test_h_us_points_are_the_voxels_physical_positions() -> None:
    arr = np.zeros((4, 5, 6), np.uint8)
    arr[1, 2, 3] = arr[3, 4, 5] = 1
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((0.5, 0.7, 1.1))
    img.SetOrigin((10.0, -4.0, 2.0))
    img.SetDirection((0, -1, 0, 1, 0, 0, 0, 0, 1))
    pts = mask_points_mm(img)
    expected = [img.TransformIndexToPhysicalPoint((3, 2, 1)), img.TransformIndexToPhysicalPoint((5, 4, 3))]
    np.testing.assert_allclose(pts, expected)
    assert len(mask_points_mm(sitk.GetImageFromArray(np.ones((10, 10, 10), np.uint8)), limit=100)) == 100


def test_review_prints_states_trips_and_targets(tmp_path: Path) -> None:
    s = Summary(mission="liver_followup", outcome="aborted", final_state="Aborted", exit_code=1, reason="watchdog")
    s.states = [StateRecord(name="Contact", outcome="done", attempts=1, duration_s=27.3, wall_s=0.4), StateRecord(name="Acquire", outcome="abort (watchdog)", attempts=2, duration_s=3.5)]
    s.trips = [{"monitor": "force_limit", "value": 41.2, "limit": 35.0, "t_s": 30.1, "detail": "contact force 41.2 N > 35 N"}]
    rec = RunRecorder(tmp_path, s, record=False)
    rec.set_section("registration", {"method": "chamfer", "after": {"dice": 0.61}})
    rec.set_section("targets", [{"index": 0, "error_mm": 1.25, "found": True, "truth_mm": [1.0, 2.0, 3.0], "sweep": list(range(20))}])
    rec.close()
    out = io.StringIO()
    assert review(tmp_path, open_viewer=False, out=out) == 0
    text = out.getvalue()
    assert "outcome aborted" in text and "Contact" in text and "27.30 s" in text and "x2" in text
    assert "force_limit: 41.2 > 35" in text
    assert "error_mm" in text and "1.25" in text and "sweep" not in text  # long lists left out of the table
    assert text.index("registration:") < text.index("  after.dice: 0.61") < text.index("targets (1):")  # in the order reported
    # an older summary.json, whose core declared the two sections, empty when not reported
    doc = json.loads((tmp_path / "summary.json").read_text())
    (tmp_path / "summary.json").write_text(json.dumps({**doc, "targets": [], "registration": None}))
    out = io.StringIO()
    review(tmp_path, open_viewer=False, out=out)
    assert "targets" not in out.getvalue() and "registration" not in out.getvalue()
    assert "no recording" in text


class _Target(BaseModel):
    index: int
    error_mm: float


def test_sections_read_back_as_their_models_and_never_replace_the_core_fields(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, Summary(mission="t"), record=False)
    rec.set_section("targets", [_Target(index=0, error_mm=1.5), _Target(index=1, error_mm=0.25)])
    rec.set_section("hover", {"index": 7, "error_mm": 2.0})
    with pytest.raises(ValueError, match="'outcome' is a field of the run's summary"):
        rec.set_section("outcome", "success")
    rec.close()
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["outcome"] == "running" and list(doc)[-2:] == ["targets", "hover"]  # sections after the core's fields
    s = Summary.model_validate(doc)
    assert s.section_list("targets", _Target) == [_Target(index=0, error_mm=1.5), _Target(index=1, error_mm=0.25)]
    assert s.section("hover", _Target) == _Target(index=7, error_mm=2.0)
    assert s.section("registration", _Target) is None and s.section_list("registration", _Target) == []
    with pytest.raises(ValueError, match="not a list"):
        s.section_list("hover", _Target)
    with pytest.raises(ValueError, match="error_mm"):
        Summary.model_validate({**doc, "hover": {"index": 7}}).section("hover", _Target)


def test_display_detection() -> None:
    assert not has_display({}, "linux")
    assert has_display({"DISPLAY": ":0"}, "linux") and has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert has_display({}, "darwin")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_viewer_gets_a_sink_beside_the_file(tmp_path: Path) -> None:
    """--viewer ADDR: the recording streams to a gRPC server and run.rrd is still complete."""
    port = _free_port()
    # its own process group: the `rerun` script starts the viewer binary as a child, which a
    # terminate() of the script alone would leave running after the test
    server = subprocess.Popen(
        [str(RERUN), "--serve-grpc", "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        rec = RunRecorder(tmp_path, Summary(mission="t"), viewer=f"rerun+http://127.0.0.1:{port}/proxy")
        rec.log_text("hello viewer")
        rec.close()
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    texts = [text for _, text in Rrd(tmp_path / "run.rrd").texts()]
    assert texts == ["hello viewer"]
    assert "error" not in (tmp_path / "events.jsonl").read_text()


def test_eye_frames_the_region() -> None:
    from liverfsm.states.recording_layout import eye_for

    lo, hi = np.array([360.0, -100.0, 40.0]), np.array([430.0, -10.0, 175.0])
    eye = eye_for(lo, hi)
    fields = {str(b.component_descriptor()): b.as_arrow_array().to_pylist()[0] for b in eye.as_component_batches()}
    position = np.array(next(v for k, v in fields.items() if "position" in k))
    target = np.array(next(v for k, v in fields.items() if "look_target" in k))
    np.testing.assert_allclose(target, 0.5 * (lo + hi), atol=1e-3)
    view = (target - position) / np.linalg.norm(target - position)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    rays = (corners - position) / np.linalg.norm(corners - position, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(rays @ view, -1, 1))).max() < 27.5  # within the viewer's field of view (see scripts/review_gallery.py's pictures)
    assert position[2] > hi[2]  # from above
    assert next(v for k, v in fields.items() if "tracking_entity" in k) == "world/review/focus"  # then it follows the focus over time


def test_mission_graph_labels_each_edge_with_its_outcomes() -> None:
    """One label node per drawn edge that has an outcome other than abort, at the edge's midpoint; retries on the state."""
    from liverfsm.graph import graph_edges, graph_layout, graph_nodes
    from liverfsm.mission import load_mission

    mission = load_mission(Path(__file__).resolve().parents[2] / "missions" / "liver_followup.yaml")
    batches = {str(b.component_descriptor()).split(":")[-1]: b.as_arrow_array().to_pylist() for b in graph_nodes(mission, "Acquire").as_component_batches()}
    nodes = {i: (label, pos) for i, label, pos in zip(batches["node_ids"], batches["labels"], batches["positions"])}
    layout = graph_layout(mission)
    assert nodes["Contact"][0] == "Contact" and nodes["Contact->Contact"][0] == "retry" and "Acquire->Acquire" not in nodes
    assert nodes["Contact->Contact"][1][0] == layout["Contact"][0] and nodes["Contact->Contact"][1][1] < layout["Contact"][1]  # above it
    assert nodes["HVSearch->HVSearchWide"][0] == "not_found" and nodes["Contact->SafeRetract"][0] == "no_body / no_contact"
    assert nodes["Acquire->SafeRetract"][0] == "too_few / guard_failed"
    np.testing.assert_allclose(nodes["Acquire->Register"][1], np.add(layout["Acquire"], layout["Register"]) / 2)
    np.testing.assert_allclose(nodes["Acquire->SafeRetract"][1], 0.7 * np.array(layout["Acquire"]) + 0.3 * np.array(layout["SafeRetract"]))  # nearer the source
    edges = [(e["first"], e["second"]) for e in next(b for b in graph_edges(mission).as_component_batches() if "edges" in str(b.component_descriptor())).as_arrow_array().to_pylist()]
    labelled = {i for i in nodes if "->" in i} - {"Contact->Contact", "Centralize->Centralize", "Register->Register"}
    abort_only = {f"{a}->{b}" for a, b in edges} - labelled
    assert abort_only == {"HVSearch->SafeRetract", "SliceMatch->SafeRetract", "SlipCheck->SafeRetract", "Image->SafeRetract", "Lift->SafeRetract"}  # their only way there is abort
    assert labelled <= {f"{a}->{b}" for a, b in edges}


def test_slice_scores_are_one_curve_per_target_with_the_chosen_offset(tmp_path: Path) -> None:
    from liverfsm.states.recording import SCORE_FLOOR, SCORE_SCALE, LiverRecording

    rec = RunRecorder(tmp_path, Summary(mission="t"))
    liver = LiverRecording(rec, None)
    offsets = np.linspace(-10, 10, 21)
    for i in range(3):
        liver.slice_scores(i, offsets, 0.9 - 0.01 * np.abs(offsets - i), chosen_mm=float(i))
    rec.close()
    rrd = Rrd(tmp_path / "run.rrd")
    for i in range(3):
        strip = np.asarray(rrd.rows(f"plots/slice_match/target_{i:02d}", "LineStrips2D:strips")[-1][1][0])
        np.testing.assert_allclose(strip[:, 0], offsets)
        np.testing.assert_allclose(-strip[:, 1] / SCORE_SCALE + SCORE_FLOOR, 0.9 - 0.01 * np.abs(offsets - i), atol=1e-5)
        chosen = rrd.rows(f"plots/slice_match/target_{i:02d}/chosen", "Points2D:positions")[-1][1][0]
        assert chosen[0] == pytest.approx(i) and chosen[1] == pytest.approx(-SCORE_SCALE * (0.9 - SCORE_FLOOR), abs=1e-4)
    assert verify(tmp_path / "run.rrd").returncode == 0


def test_phase_plots_span_their_phase_once_known(tmp_path: Path) -> None:
    """The HV search's and the centring's time axes: the whole run until the phase has logged, then its span (the
    viewer's default follows the time cursor and shows them empty later on)."""
    from liverfsm.states.recording import LiverRecording
    from liverfsm.states.recording_layout import PHASE_MARGIN_S, time_axis

    def view_range(axis: object) -> dict:
        return next(b for b in axis.as_component_batches() if "view_range" in str(b.component_descriptor())).as_arrow_array().to_pylist()[0]  # type: ignore[attr-defined]

    assert view_range(time_axis(None)) == {"start": None, "end": None}
    rec = RunRecorder(tmp_path, Summary(mission="t"))
    liver = LiverRecording(rec, None)
    now = [0.0]
    rec.set_clock(lambda: now[0])
    for t_s in (30.0, 40.0, 52.5):
        now[0] = t_s
        liver.hv_area(10, 500)
    now[0] = 60.0
    liver.centring(3.0, 8.0)
    rec.close()
    assert liver._phase_spans_s == {"hv_search": (30.0, 52.5), "centralize": (60.0, 60.0)}
    ns = 1e9
    assert view_range(time_axis(liver._phase_spans_s["hv_search"])) == {"start": (30.0 - PHASE_MARGIN_S) * ns, "end": (52.5 + PHASE_MARGIN_S) * ns}
