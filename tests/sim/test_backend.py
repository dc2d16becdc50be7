"""The sim rig end to end: settings, profiles, determinism, true-vs-calibrated geometry, a scan."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pydantic import ValidationError

from liverfsm.backend import RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.drivers.base import ForceHold
from liverfsm.drivers.monitors import BlackFrames, BlackFramesParams, ForceLimit, ForceLimitParams
from liverfsm.drivers.sim.backend import SimBackend, SimRig, SimSettings, make_sim_rig
from liverfsm.drivers.sim.phantom import HVLabel, PhantomSpec
from liverfsm.drivers.sim.profiles import sim_profile
from liverfsm.geometry import apply, invert, probe_down_pose
from liverfsm.watchdog import Watchdogs


COARSE = PhantomSpec(ct_spacing_mm=2.0)  # a quick phantom where the anatomy's detail does not matter


def build(**settings) -> tuple[SimRig, Watchdogs]:
    scope = CancelScope()
    dogs = Watchdogs(
        [
            ForceLimit("force_limit", ForceLimitParams(max_force_n=45.0)),
            BlackFrames("black_frames", BlackFramesParams()),
        ],
        scope,
    )
    return make_sim_rig(SimSettings(**settings), scope, dogs), dogs


def confluence_base(rig: SimRig) -> np.ndarray:
    w = rig.world
    return apply(w.T_base_from_phantom, w.phantom.confluence_mm)


def scripted_scan(rig: SimRig, n_frames: int = 3) -> list:
    """Hover over the HV confluence, zero, find the body, press to 20 N, take a few frames."""
    robot = rig.robot
    c = confluence_base(rig)
    robot.move_linear(probe_down_pose(np.array([c[0], c[1], 280.0])), 50.0, 200.0)
    robot.zero_force_sensor()
    assert robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 10.0, 1.0, 200.0)
    robot.move_linear(robot.tcp_pose(), 10.0, 100.0, hold_force=ForceHold(target_n=20.0))
    frames = []
    t = None
    for _ in range(n_frames):
        f = rig.probe.frame(newer_than_s=t)
        t = f.t_s
        frames.append(f)
    return frames


# -- settings and profiles ------------------------------------------------------------------


def test_profiles_order_the_difficulty():
    ideal, bench, hard = (sim_profile(n) for n in ("ideal", "bench", "hard"))
    assert ideal.arm.force_noise_n == 0.0 and ideal.calibration.probe_offset_mm == 0.0
    assert ideal.arm.repeatability_mm == 0.0
    # the bench: UR5e-like sensor and repeatability, a couple of millimetres of tool error
    assert bench.arm.repeatability_mm == 0.1 and 0.2 <= bench.arm.force_noise_n <= 1.0
    assert 1.0 <= bench.calibration.probe_offset_mm * np.sqrt(3) <= 3.0
    assert bench.placement.x_mm == (380.0, 480.0) and bench.placement.yaw_deg == (-5.0, 5.0)
    for field in ("force_noise_n", "force_drift_n_per_sqrt_s", "repeatability_mm"):
        assert getattr(ideal.arm, field) <= getattr(bench.arm, field) < getattr(hard.arm, field)
    assert hard.calibration.probe_offset_mm > bench.calibration.probe_offset_mm
    assert np.ptp(hard.placement.y_mm) > np.ptp(bench.placement.y_mm) > np.ptp(ideal.placement.y_mm)
    with pytest.raises(ValueError, match="unknown sim profile"):
        sim_profile("easy")  # type: ignore[arg-type]


def test_computation_time_counts_on_the_mission_clock_unless_switched_off():
    """The evaluation switches it off: a registration's wall time must not change the frames after it.

    Counted, the controller runs through it: the arm holds its pose and the watchdogs see a
    sample on every control tick (2 ms) of the computation's time."""
    counted, dogs = build(seed=1, phantom=COARSE)
    ticks: list[float] = []
    dogs.listen(lambda s: ticks.append(s.t_s))
    pose = counted.robot.tcp_pose()
    t0 = counted.clock.now()
    counted.clock.account(12.5)
    assert counted.clock.now() == pytest.approx(t0 + 12.5)
    assert len(ticks) == 6250 and ticks[0] == pytest.approx(t0 + 0.002) and ticks[-1] == pytest.approx(t0 + 12.5)
    np.testing.assert_allclose(counted.robot.tcp_pose(), pose)
    assert not dogs.trips
    fixed, dogs = build(seed=1, phantom=COARSE, count_computation=False)
    dogs.listen(lambda s: ticks.append(s.t_s))
    ticks.clear()
    t0 = fixed.clock.now()
    fixed.clock.account(12.5)
    assert fixed.clock.now() == t0 and not ticks


def test_settings_are_strict_and_overrides_apply():
    s = SimSettings(faults=["force_spike@Contact", {"kind": "no_body"}], arm={"force_noise_n": 0.0})
    assert [f.kind for f in s.faults] == ["force_spike", "no_body"] and s.faults[0].state == "Contact"
    p = s.resolved_profile()
    assert p.arm.force_noise_n == 0.0 and p.arm.repeatability_mm == 0.1  # the rest from the profile
    with pytest.raises(ValidationError, match="unknown arm setting"):
        SimSettings(arm={"force_noise": 0.1})
    with pytest.raises(ValidationError):
        SimSettings(arm={"force_noise_n": -1.0})
    with pytest.raises(ValidationError):
        SimSettings(profile="easy")
    with pytest.raises(ValidationError):
        SimSettings(colour="red")
    with pytest.raises(ValidationError, match="unknown kind"):
        SimSettings(faults=["spike@Contact"])


# -- determinism and truth ------------------------------------------------------------------


def test_same_seed_same_world_and_frames_other_seed_differs():
    a, _ = build(seed=3, phantom=COARSE)
    b, _ = build(seed=3, phantom=COARSE)
    c, _ = build(seed=4, phantom=COARSE)
    np.testing.assert_array_equal(a.world.T_base_from_phantom, b.world.T_base_from_phantom)
    np.testing.assert_array_equal(a.world.T_flange_from_probe, b.world.T_flange_from_probe)
    assert np.abs(a.world.T_base_from_phantom[:2, 3] - c.world.T_base_from_phantom[:2, 3]).max() > 1.0
    assert np.abs(a.world.T_flange_from_probe - c.world.T_flange_from_probe).max() > 0.05
    fa, fb, fc = (scripted_scan(r, n_frames=2) for r in (a, b, c))
    for x, y in zip(fa, fb):
        np.testing.assert_array_equal(x.image, y.image)
        np.testing.assert_array_equal(x.T_base_from_probe, y.T_base_from_probe)
        assert x.t_s == y.t_s
    assert np.abs(fa[0].image.astype(int) - fc[0].image.astype(int)).mean() > 5.0
    ca, cb = a.camera.capture(), b.camera.capture()
    np.testing.assert_array_equal(ca.rgb, cb.rgb)
    np.testing.assert_array_equal(ca.depth_mm, cb.depth_mm)


def test_placement_stays_in_the_profile_ranges():
    r = sim_profile("bench").placement
    for seed in range(5):
        rig, _ = build(seed=seed, phantom=COARSE)
        T = rig.world.T_base_from_phantom
        yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
        assert r.x_mm[0] <= T[0, 3] <= r.x_mm[1] and r.y_mm[0] <= T[1, 3] <= r.y_mm[1]
        assert r.yaw_deg[0] <= yaw <= r.yaw_deg[1] and T[2, 3] == 0.0


def test_the_pipeline_sees_calibrated_geometry_the_world_sees_the_truth():
    rig, _ = build(seed=2)
    frames = scripted_scan(rig, n_frames=1)
    arm = rig.robot.arm
    err = np.linalg.norm(arm.true_probe_pose()[:3, 3] - rig.robot.tcp_pose()[:3, 3])
    assert 0.2 < err < 8.0  # bench: a couple of millimetres of tool error (+ repeatability)
    # the frame reports the calibrated pose, and was rendered at the TRUE pose with the true force
    f = frames[0]
    np.testing.assert_allclose(f.T_base_from_probe, rig.robot.tcp_pose())
    T_pp_true = invert(rig.world.T_base_from_phantom) @ arm.true_probe_pose()
    drag = rig.probe._drag(arm.true_probe_pose())  # the tissue's drag under the face (bench: on)
    img_true, _ = rig.probe.us.render(T_pp_true, arm.contact_force_n(), drag_probe_mm=drag)
    np.testing.assert_array_equal(f.image, img_true)
    T_pp_cal = invert(rig.world.T_base_from_phantom) @ rig.robot.tcp_pose()
    img_cal, _ = rig.probe.us.render(T_pp_cal, arm.contact_force_n(), drag_probe_mm=drag)
    assert np.abs(img_cal.astype(int) - f.image.astype(int)).mean() > 2.0
    # the camera: rendered at the true pose, reports tcp @ calibrated offset
    cam = rig.camera.capture()
    np.testing.assert_allclose(cam.T_base_from_camera, rig.robot.tcp_pose() @ rig.calibration.T_tcp_from_camera())
    assert np.linalg.norm(rig.camera.true_pose()[:3, 3] - cam.T_base_from_camera[:3, 3]) > 0.2
    # ideal: no error at all
    ideal, _ = build(seed=2, profile="ideal")
    scripted_scan(ideal, n_frames=1)
    np.testing.assert_allclose(ideal.robot.arm.true_probe_pose(), ideal.robot.tcp_pose(), atol=1e-9)


def test_seen_by_probe_is_where_the_calibrated_probe_images_a_point():
    """A point 60 mm below the probe: the pipeline places it at T_reported @ inv(T_true) @ p."""
    rig, _ = build(seed=2, phantom=COARSE)
    f = scripted_scan(rig, n_frames=1)[0]
    T_true = rig.robot.arm.true_probe_pose()
    p = apply(T_true, np.array([0.0, 0.0, 60.0]))  # probe frame: z is depth
    placed = apply(f.T_base_from_probe @ invert(T_true), p)
    seen = rig.world.seen_by_probe(p[None])[0]
    assert np.linalg.norm(placed - p) > 0.5  # bench: the tool error moves what the probe sees
    assert np.linalg.norm(seen - placed) < 0.3  # repeatability (0.1 mm) and the pressed depth's lever
    np.testing.assert_allclose(apply(rig.world.T_seen_from_true(p), p), seen)
    ideal, _ = build(seed=2, profile="ideal", phantom=COARSE)
    np.testing.assert_allclose(ideal.world.seen_by_probe(p[None])[0], p, atol=1e-9)


def test_truth_maps_ct_to_base_and_finds_labels():
    rig, _ = build(seed=0)
    w = rig.world
    ivc = w.phantom.vessels[HVLabel.IVC][0].points
    p_base = apply(w.T_base_from_phantom, ivc[len(ivc) // 2])
    assert w.hv_label_at(p_base)[0] == HVLabel.IVC
    p_ct = w.base_to_ct(p_base)
    np.testing.assert_allclose(w.ct_to_base(p_ct), p_base, atol=1e-9)
    assert w.hv_label_at(np.array([[0.0, 0.0, -50.0]]))[0] == 0  # outside the CT
    # the body's top in the base frame is the phantom's top at the placed point
    x, y = w.T_base_from_phantom[0, 3], w.T_base_from_phantom[1, 3]
    assert w.surface_z_mm(x, y) == pytest.approx(float(w.phantom.surface_z_mm(np.array(0.0), np.array(0.0))))
    assert np.isnan(w.surface_z_mm(x, y + 400.0))


# -- a scan ---------------------------------------------------------------------------------


def test_scripted_scan_end_to_end():
    rig, dogs = build(seed=0)
    t0 = time.perf_counter()
    frames = scripted_scan(rig, n_frames=4)
    wall = time.perf_counter() - t0
    arm = rig.robot.arm
    assert abs(arm.contact_force_n() - 20.0) < 1.0
    assert abs(np.linalg.norm(rig.robot.contact_force_n()) - 20.0) < 2.5  # the noisy zeroed reading
    # four distinct frames at the probe's 20 Hz, each a real B-mode image of tissue
    ts = [f.t_s for f in frames]
    assert np.allclose(np.diff(ts), 0.05)
    for f in frames:
        assert f.image.shape == rig.probe.us.shape and f.image.dtype == np.uint8
        assert 20.0 < f.image.mean() < 200.0 and f.image.std() > 10.0
        assert f.spacing_mm == rig.calibration.us_spacing_mm
        assert abs(f.force_n - 20.0) < 2.5
    assert not dogs.trips
    # mission time is what a patient would wait: 220 mm of approach at 50 mm/s, a 50-100 mm
    # contact search at 10 mm/s, the press and 4 frames; the wall time is a fraction of it
    assert 8.0 < rig.clock.now() < 25.0
    assert wall < rig.clock.now() / 5
    # off the body (probe in the air) the frame is blank
    rig.robot.move_linear(probe_down_pose(rig.robot.tcp_pose()[:3, 3] + [0, 0, 30.0]), 20.0, 100.0)
    blank = rig.probe.frame(newer_than_s=ts[-1])
    assert blank.image.mean() < 1.0


def test_backend_open_applies_the_command_line_options():
    scope = CancelScope()
    dogs = Watchdogs([], scope)
    rig = SimBackend.open(
        SimSettings(seed=1, phantom=COARSE),
        RunOptions(backend={"seed": 5, "profile": "hard", "faults": ["no_body@Locate"]}),
        scope,
        dogs,
    )
    assert isinstance(rig, SimRig)
    assert rig.settings.seed == 5 and rig.profile.name == "hard"
    assert [(f.kind, f.state) for f in rig.faults.faults] == [("no_body", "Locate")]

    snap = rig.snapshot()
    assert snap["t_s"] == 0.0 and np.allclose(snap["T_base_from_tcp"], rig.robot.tcp_pose())
    rig.close()


def sensor_error_n(rig: SimRig, samples: int = 50) -> np.ndarray:
    """(3,) what the zeroed force reading gets wrong, averaged over ``samples`` ticks (the noise averages out)."""
    arm = rig.robot.arm
    err = np.zeros(3)
    for _ in range(samples):
        rig.robot.settle(arm.params.tick_s)
        err += rig.robot.contact_force_n() - np.array([arm._fx, arm._fy, arm._fz])
    return err / samples


def test_restore_puts_the_force_sensor_back():
    """A checkpoint taken in contact, restored in a fresh rig: the zeroed force is as right as before, not bias + force."""
    a, _ = build(seed=3, phantom=COARSE)
    scripted_scan(a, n_frames=1)
    assert abs(np.linalg.norm(a.robot.contact_force_n()) - 20.0) < 3.5
    before = sensor_error_n(a)
    snap = a.snapshot()
    assert set(snap["force_sensor"]) == {"zero", "drift"}
    bias = np.linalg.norm(snap["force_sensor"]["zero"][:3])
    assert bias > 2.0  # the bench sensor's bias (3 N per axis)

    def resumed(snapshot: dict) -> np.ndarray:
        b, _ = build(seed=3, phantom=COARSE)
        b.restore(snapshot)
        assert b.clock.now() == pytest.approx(a.clock.now(), abs=0.01)
        return sensor_error_n(b)

    assert np.linalg.norm(resumed(snap) - before) < 0.3  # the same sensor, zero and drift
    # without it (the defect): the fresh rig's unzeroed sensor adds its bias to the contact force
    old = {k: v for k, v in snap.items() if k != "force_sensor"}
    assert np.linalg.norm(resumed(old)) > 0.8 * bias


@pytest.mark.parametrize(
    "sensor",
    [
        {"zero": [0.0] * 6},
        {"zero": [0.0] * 5, "drift": [0.0] * 6},
        {"zero": [0.0] * 6, "drift": [float("nan")] + [0.0] * 5},
        {"zero": [60.0] + [0.0] * 5, "drift": [0.0] * 6},
        {"zero": [True] * 6, "drift": [0.0] * 6},
        [0.0] * 12,
    ],
)
def test_restore_refuses_a_malformed_force_sensor(sensor):
    rig, _ = build(seed=1, phantom=COARSE)
    snap = rig.snapshot()
    with pytest.raises(ValueError, match="force_sensor"):
        rig.restore({**snap, "force_sensor": sensor})


def test_the_sim_owns_its_options_and_old_run_files_still_read():
    from liverfsm.drivers.sim.options import SimOptions
    from liverfsm.plugin import backend_options_registry

    assert SimBackend.Options is SimOptions is backend_options_registry().get("sim")
    with pytest.raises(ValueError, match="profile"):
        SimBackend.options(RunOptions(backend={"profile": "easy"}))
    old = RunOptions.model_validate({"seed": 4, "profile": None, "faults": ["no_body@A"], "run_dir": None})
    assert old.backend == {"seed": 4, "faults": ["no_body@A"]}
    assert SimOptions(faults=["no_body@A", "no_body@*"]).problems(["B"]) == [
        "--fault #1: no_body@A: state 'A' is not in the mission (states: B)"
    ]
