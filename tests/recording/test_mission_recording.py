"""A liver mission's run.rrd read back: entity layout, frames per acquisition step, forces
against the run's events, every transition in the state log, and a valid file also when a
watchdog trips or SIGINT stops the run. One run per scenario, shared by the module."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.recording.helpers import Rrd, context_value, events, run_mission, verify

pytestmark = pytest.mark.slow

ALWAYS = {
    "mission/graph", "mission/state", "mission/log",
    "world/robot/tcp", "world/robot/trajectory", "plots/force/contact", "plots/force/limit",
    "world/camera", "world/camera/rgb", "world/camera/depth", "world/camera/body_mask", "world/camera/contact_px",
    "world/contact/body_point", "world/contact/p0",
    "world/probe", "world/probe/us", "world/probe/us/image", "world/probe/us/mask",
    "plots/hv_search/area", "plots/hv_search/epsilon_0", "legend", "world/review/focus",
    "plots/centralize/offset_px", "plots/centralize/tolerance_px", "plots/centralize/tolerance_neg_px",
}
AFTER_ACQUIRE = {"world/h_us"}
AFTER_REGISTER = {
    "world/registration/before", "world/registration/before/hv", "world/ct", "world/ct/hv", "world/ct/targets",
    "world/targets/g_hat", "world/targets/truth", "registration/metrics",
}


def _done(run_dir: Path, state: str) -> bool:
    return any(e["kind"] == "state_left" and e["state"] == state and not e["outcome"].startswith("abort") for e in events(run_dir))


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Rrd]:
    out = tmp_path_factory.mktemp("rec") / "run"
    result = run_mission(out)
    assert result.returncode in (0, 1), result.stdout[-2000:]
    return out, Rrd(out / "run.rrd")


@pytest.fixture(scope="module")
def tripped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Rrd]:
    out = tmp_path_factory.mktemp("rec") / "trip"
    result = run_mission(out, "--fault", "force_spike@Acquire")
    assert result.returncode == 1, result.stdout[-2000:]
    return out, Rrd(out / "run.rrd")


def test_entity_layout(full: tuple[Path, Rrd]) -> None:
    run_dir, rrd = full
    assert _done(run_dir, "Register"), "the mission must get past registration for this test"
    expected = ALWAYS | AFTER_ACQUIRE | AFTER_REGISTER
    if _done(run_dir, "SliceMatch"):
        n_targets = len(context_value(run_dir, "target_estimates"))
        expected |= {"world/targets/estimate", "plots/slice_match/axes", "plots/slice_match/axes/ticks"}
        expected |= {f"plots/slice_match/target_{i:02d}{leaf}" for i in range(n_targets) for leaf in ("", "/chosen")}
    assert expected <= rrd.entities(), sorted(expected - rrd.entities())


def test_review_entities_read_back(full: tuple[Path, Rrd]) -> None:
    """What the review layout relies on: the graph's highlight, the image following the probe,
    nothing before it exists, one class per target kind, the TRE and the chosen slice offsets."""
    run_dir, rrd = full
    evs = events(run_dir)
    # the mission graph: its nodes re-logged per state entry and transition, the last one's state highlighted
    nodes = rrd.rows("mission/graph", "GraphNodes:colors")
    entered = [e for e in evs if e["kind"] == "state_entered"]
    transitions = [e for e in evs if e["kind"] == "transition"]
    assert len(nodes) == 1 + len(entered) + len(transitions)
    ids = rrd.rows("mission/graph", "GraphNodes:node_ids")[-1][1]
    final = next(e for e in reversed(evs) if e["kind"] == "transition")["dest"]
    states = {e["state"] for e in entered}
    highlighted = [name for name, c in zip(ids, nodes[-1][1]) if c != nodes[0][1][0] and "->" not in name]  # "A->B": an edge's outcome label
    assert highlighted == [final] and states <= set(ids)
    # the probe (and the image under it) ends where the TCP ends: it follows the 50 Hz ticks
    assert np.allclose(rrd.rows("world/probe", "Transform3D:translation")[-1][1][0], rrd.rows("world/robot/tcp", "Transform3D:translation")[-1][1][0])
    # no image plane before the first image: the pinhole is temporal, first logged with it; before it, from
    # t = 0, a 1x1 transparent one (the 2D entities in the 3D view have a pinhole ancestor from the start)
    for parent, image in (("world/probe/us", "world/probe/us/image"), ("world/camera", "world/camera/rgb")):
        assert not any(c.is_static and "Pinhole:image_from_camera" in c.to_record_batch().schema.names for c in rrd.chunks[parent])
        first_image = rrd.rows(image, "EncodedImage:blob")[0][0]["mission_time"]
        resolutions = rrd.rows(parent, "Pinhole:resolution")
        assert resolutions[0][0]["mission_time"] == 0 and resolutions[0][1] == [[1.0, 1.0]]
        assert resolutions[1][0]["mission_time"] == first_image and resolutions[1][1][0][0] > 1
    # the 3D eye follows the focus: the body region from the pick on, then the CT HV in the base frame (and the skin above)
    focus = rrd.rows("world/review/focus", "Points3D:positions")
    assert len(focus) == 2
    body = rrd.rows("world/contact/body_point", "Points3D:positions")[-1][1][0]
    assert np.all(np.asarray(focus[0][1][0]) <= body) and np.all(body <= np.asarray(focus[0][1][1]))
    T = rrd.rows("world/ct", "Transform3D:mat3x3")[-1][1][0], rrd.rows("world/ct", "Transform3D:translation")[-1][1][0]
    hv_base = np.asarray(rrd.rows("world/ct/hv", "Points3D:positions")[-1][1]) @ np.asarray(T[0]).reshape(3, 3) + T[1]  # mat3x3 is column-major: p @ R.T
    framed = np.vstack([hv_base, np.add(body, [0.0, 0.0, 10.0])])  # the CT HV and the skin above it
    np.testing.assert_allclose(focus[1][1], [framed.min(axis=0), framed.max(axis=0)], atol=0.05)  # float32 points
    # one class per kind of target; labels on r only
    classes = {e: set(rrd.rows(e, "Points3D:class_ids")[-1][1]) for e in ("world/ct/targets", "world/targets/g_hat", "world/targets/truth")}
    assert classes == {"world/ct/targets": {1}, "world/targets/g_hat": {2}, "world/targets/truth": {4}}
    assert not rrd.rows("world/targets/g_hat", "Points3D:labels")
    summary = json.loads((run_dir / "summary.json").read_text())["registration"]
    metrics = rrd.rows("registration/metrics", "TextDocument:text")[-1][1][0]
    assert f"| TRE | {summary['tre_mm']['median']:.2f} |" in metrics and "probe-frame error" in metrics
    if _done(run_dir, "SliceMatch"):
        assert set(rrd.rows("world/targets/estimate", "Points3D:class_ids")[-1][1]) == {3}
        for est in context_value(run_dir, "target_estimates"):
            chosen = rrd.rows(f"plots/slice_match/target_{est['index']:02d}/chosen", "Points2D:positions")[-1][1][0]
            expected = est["g_hat_mm"][0] - est["r_mm"][0] if est["offsets_mm"] else est["r_mm"][0]
            assert chosen[0] == pytest.approx(expected, abs=1e-3)


def test_imaged_frames_are_logged_without_a_stale_mask(full: tuple[Path, Rrd]) -> None:
    run_dir, rrd = full
    if not _done(run_dir, "Image"):
        pytest.skip("the mission did not reach Image")
    image_step = next(e["seq"] for e in events(run_dir) if e["kind"] == "state_entered" and e["state"] == "Image")
    images = [t["frame"] for t, _ in rrd.rows("world/probe/us/image", "EncodedImage:blob") if t["step"] == image_step]
    expected = sum(r["images"] for r in context_value(run_dir, "target_results"))
    assert len(images) == expected
    masks = [t["frame"] for t, _ in rrd.rows("world/probe/us/mask", "SegmentationImage:buffer") if t["step"] == image_step]
    assert masks == []  # Image does not segment: each of its frames clears the mask
    cleared = {t["frame"] for t, _ in rrd.rows("world/probe/us/mask", "Clear:is_recursive") if t["step"] == image_step}
    assert cleared == set(images)


def test_one_us_frame_and_mask_per_acquisition_step(full: tuple[Path, Rrd]) -> None:
    run_dir, rrd = full
    acquire_step = next(e["seq"] for e in events(run_dir) if e["kind"] == "state_entered" and e["state"] == "Acquire")
    slices = context_value(run_dir, "acquired_slices")
    assert slices >= 32
    images = [t for t, _ in rrd.rows("world/probe/us/image", "EncodedImage:blob") if t["step"] == acquire_step]
    masks = [t for t, _ in rrd.rows("world/probe/us/mask", "SegmentationImage:buffer") if t["step"] == acquire_step]
    at_image = {(t["mission_time"], t["frame"]) for t in images}
    # world/probe also moves with the 50 Hz ticks; the frame's own pose is the row at its time and frame
    poses = {(t["mission_time"], t["frame"]): v[0] for t, v in rrd.rows("world/probe", "Transform3D:translation") if (t["mission_time"], t["frame"]) in at_image}
    assert len(images) == len(masks) == len(poses) == slices
    frames = [t["frame"] for t in images]
    assert frames == sorted(set(frames)), "one frame index per image"
    # the sweep's poses span the acquisition's x range
    x_range = context_value(run_dir, "acquisition")["x_range_mm"]
    xs = [p[0] for p in poses.values()]
    assert min(xs) == pytest.approx(x_range[0], abs=1.5) and max(xs) == pytest.approx(x_range[1], abs=1.5)


def test_force_at_contact_matches_the_contact_result(full: tuple[Path, Rrd]) -> None:
    run_dir, rrd = full
    contact = context_value(run_dir, "contact")
    t_left = next(e["t_s"] for e in events(run_dir) if e["kind"] == "state_left" and e["state"] == "Contact")
    t, force = rrd.scalars("plots/force/contact")
    window = (t >= t_left - 0.2) & (t <= t_left + 1e-6)  # Contact averages the force over its last 0.2 s
    assert window.sum() >= 5  # 50 Hz
    assert np.mean(force[window]) == pytest.approx(contact["force_n"], abs=2.0)
    limit_t, limit = rrd.scalars("plots/force/limit")
    assert set(limit.tolist()) == {35.0}  # missions/liver_followup.yaml's force_limit
    assert 45 <= len(t) / (t.max() - t.min()) <= 55  # decimated to 50 Hz, not 500


def test_state_log_has_every_transition(full: tuple[Path, Rrd]) -> None:
    run_dir, rrd = full
    logged = rrd.texts()
    transitions = [e for e in events(run_dir) if e["kind"] == "transition"]
    assert len(transitions) >= 5
    for e in transitions:
        line = f"{e['source']} --{e['trigger']}--> {e['dest']}"
        levels = [lv for lv, text in logged if text == line]
        assert levels, f"{line} not in the state log"
        assert levels[0] == ("WARN" if e["trigger"] in ("abort", "exhausted") else "INFO")
    states = rrd.rows("mission/state", "TextDocument:text")
    entered = [e for e in events(run_dir) if e["kind"] == "state_entered"]
    assert len(states) == len(entered) + len(transitions)


def test_full_run_verifies(full: tuple[Path, Rrd]) -> None:
    run_dir, _ = full
    result = verify(run_dir / "run.rrd")
    assert result.returncode == 0, result.stdout + result.stderr
    assert (run_dir / "run.rrd").stat().st_size < 100e6


def test_watchdog_trip_is_recorded_with_its_force(tripped: tuple[Path, Rrd]) -> None:
    run_dir, rrd = tripped
    trips = [e for e in events(run_dir) if e["kind"] == "watchdog_trip" and e["monitor"] == "force_limit"]
    assert trips
    trip = trips[0]
    t, force = rrd.scalars("plots/force/contact")
    at = np.abs(t - trip["t_s"]) < 1e-6
    assert at.sum() == 1, "the tripping tick is in the recording"
    assert force[at][0] == pytest.approx(trip["value"], rel=1e-9)
    assert force[t < trip["t_s"] - 1e-6].max() <= trip["limit"]  # nothing over the limit before it
    assert any(lv == "ERROR" and "watchdog force_limit" in text for lv, text in rrd.texts())
    assert any(text == "Acquire --abort--> SafeRetract" for _, text in rrd.texts())
    result = verify(run_dir / "run.rrd")
    assert result.returncode == 0, result.stdout + result.stderr


def test_sigint_during_acquire_leaves_a_valid_recording(tmp_path: Path) -> None:
    out = tmp_path / "sigint"
    result = run_mission(out, sigint_at_state="Acquire")
    assert result.returncode == 130, result.stdout[-2000:]
    assert any(e["kind"] == "signal" for e in events(out))
    check = verify(out / "run.rrd")
    assert check.returncode == 0, check.stdout + check.stderr
    rrd = Rrd(out / "run.rrd")
    assert {"world/probe/us/image", "plots/force/contact", "mission/log"} <= rrd.entities()
    assert any("signal" in text for _, text in rrd.texts())


def _hv_pixel_fraction(rgb: np.ndarray) -> float:
    """The fraction of pixels in the CT HV's magenta or the H_US voxels' blue (states/recording_layout.py)."""
    r, g, b = (rgb[..., k].astype(int) for k in range(3))
    magenta = (r > 170) & (b > 130) & (g < 150) & (r - g > 60)
    blue = (b > 170) & (r < 110) & (b - r > 80)
    return float((magenta | blue).mean())


def test_real_viewer_shows_the_liver_at_the_end_of_the_run(full: tuple[Path, Rrd], tmp_path: Path) -> None:
    """The recording in the real viewer (software Vulkan under Xvfb), in its saved layout: paused at the run's
    end the 3D panel shows the liver; 0.5 s in (before the camera's and the probe's first frames) no view reports a problem."""
    import cv2

    from liverfsm.viewer_shots import ViewerUnavailable, screenshots_at, virtual_display

    run_dir, _ = full
    assert _done(run_dir, "Register"), "the mission did not get past registration: no liver to look for"
    end_s = max(e["t_s"] for e in events(run_dir)) + 0.01
    early, png = tmp_path / "early.png", tmp_path / "end.png"
    try:
        with virtual_display() as display:
            reports = screenshots_at(run_dir / "run.rrd", [(0.5, early), (end_s, png)], display)
    except ViewerUnavailable as exc:
        pytest.skip(f"the real viewer cannot run here: {exc}")
    assert reports[early] == [], reports[early]  # e.g. "2D visualizers require a pinhole ancestor" before the first frames
    rgb = cv2.imread(str(png))[:, :, ::-1]
    h, w, _ = rgb.shape
    assert (w, h) == (1920, 1080)
    assert rgb.std() > 20 and len(np.unique(rgb.reshape(-1, 3)[::97], axis=0)) > 200, "the picture is blank"
    scene = rgb[int(0.10 * h) : int(0.55 * h), int(0.04 * w) : int(0.34 * w)]  # the middle of the 3D scene panel (3/4 of the left half, top 7/11)
    assert _hv_pixel_fraction(scene) > 0.01, f"no liver (CT HV / H_US colours) where the 3D eye is framed: {_hv_pixel_fraction(scene):.4f}"
    assert reports[png] == [], reports[png]  # no view reports a problem (e.g. a 2D visualizer without its pinhole)
