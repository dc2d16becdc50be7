"""The twin's physical error sources (issue #14 points 3-5, 7): drag, slips, the CT-day deformation, the annotator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from liverfsm.cancel import CancelScope
from liverfsm.drivers.base import ForceHold
from liverfsm.drivers.sim.annotation import AnnotatorParams, annotated, jitter_boundary, missed_branches
from liverfsm.drivers.sim.backend import SimSettings, make_sim_rig
from liverfsm.drivers.sim.deformation import DeformationParams, DragParams, drag_displacement_probe_mm, steady_drag_mm
from liverfsm.drivers.sim.motion import PhantomMotion, Slip, SlipDetector, SlipParams, friction_threshold_n
from liverfsm.drivers.sim.phantom import HVLabel, PhantomSpec, Tissue, make_phantom
from liverfsm.drivers.sim.profiles import sim_profile
from liverfsm.drivers.sim.robot import ArmParams, SimArm, SimRobot
from liverfsm.drivers.sim.scan_day import ScanDayField, ScanDayParams, warp_labels
from liverfsm.drivers.sim.vessels import Tube
from liverfsm.drivers.sim.world import WorldParams
from liverfsm.geometry import apply as apply_T
from liverfsm.geometry import make_T, probe_down_pose
from liverfsm.watchdog import Watchdogs

from tests.sim.doubles import Slab

TICK = 0.002
COARSE = PhantomSpec(ct_spacing_mm=2.0)
DRAG = DragParams(friction=0.05, friction_per_mm_s=0.002)


def quiet_arm(params: ArmParams | None = None) -> ArmParams:
    base = params or ArmParams()
    return base.model_copy(update=dict(force_noise_n=0.0, force_bias_n=0.0, force_drift_n_per_sqrt_s=0.0, repeatability_mm=0.0))


def slide(arm: SimArm, depth_mm: float, speed_mm_s: float, seconds: float, top_mm: float = 100.0) -> np.ndarray:
    """Press to ``depth_mm`` at (0, 0) and slide along +y at ``speed_mm_s``; the drag (base x, y) per tick."""
    arm.set_pose(probe_down_pose(np.array([0.0, 0.0, top_mm - depth_mm])))
    for _ in range(50):
        arm.advance(TICK)
    out = []
    y = 0.0
    for _ in range(round(seconds / TICK)):
        y += speed_mm_s * TICK
        arm.set_pose(probe_down_pose(np.array([0.0, y, top_mm - depth_mm])))
        arm.advance(TICK)
        out.append(arm.tissue_drag_mm()[:2])
    return np.array(out)


# -- point 3: tissue drag ------------------------------------------------------------------


def test_drag_reaches_mu_d_over_the_mindlin_ratio_and_grows_with_force_and_speed():
    ratio = DRAG.tangential_ratio
    assert ratio == pytest.approx(2 * (1 - 0.49) / (2 - 0.49))
    results = {}
    for depth in (2.0, 4.0):
        for speed in (5.0, 20.0):
            arm = SimArm(Slab(), quiet_arm(), 0, probe_down_pose(np.array([0.0, 0.0, 150.0])), drag=DRAG)
            u = slide(arm, depth, speed, 1.0)
            expected = (0.05 + 0.002 * speed) * depth / ratio
            assert u[-1, 0] == pytest.approx(0.0, abs=1e-9)  # along the motion only
            assert u[-1, 1] == pytest.approx(expected, rel=1e-6)
            assert steady_drag_mm(depth, speed, DRAG) == pytest.approx(expected)
            # the tissue sticks first: it follows the tip at the tip's speed until it slides
            assert u[0, 1] == pytest.approx(speed * TICK, rel=1e-6)
            # the dragged tissue pulls the probe back with k_t u, k_t = ratio * F_n / d
            kt = ratio * arm.contact_force_n() / depth
            assert arm.contact_force()[1] == pytest.approx(-kt * u[-1, 1], rel=1e-6)
            results[depth, speed] = u[-1, 1]
    # 20 N (4 mm) against ~6.6 N (2 mm); 20 against 5 mm/s
    assert results[4.0, 5.0] == pytest.approx(2 * results[2.0, 5.0])
    assert results[4.0, 20.0] / results[4.0, 5.0] == pytest.approx((0.05 + 0.04) / (0.05 + 0.01))
    assert 0.3 < results[4.0, 5.0] < 0.6  # bench at 20 N and a sweep's 5 mm/s: about half a millimetre


def test_drag_relaxes_when_the_probe_stops_or_lifts():
    arm = SimArm(Slab(), quiet_arm(), 0, probe_down_pose(np.array([0.0, 0.0, 150.0])), drag=DRAG)
    u0 = slide(arm, 4.0, 10.0, 1.0)[-1, 1]
    T = arm.pose()
    for _ in range(round(DRAG.relax_s / TICK)):  # stopped, pressing
        arm.set_pose(T)
        arm.advance(TICK)
    assert arm.tissue_drag_mm()[1] == pytest.approx(u0 * math.exp(-1.0), rel=1e-3)
    arm2 = SimArm(Slab(), quiet_arm(), 0, probe_down_pose(np.array([0.0, 0.0, 150.0])), drag=DRAG)
    u0 = slide(arm2, 4.0, 10.0, 1.0)[-1, 1]
    lifted = arm2.pose()
    lifted[2, 3] += 30.0  # off the body
    for _ in range(round(2 * DRAG.relax_s / TICK)):
        arm2.set_pose(lifted)
        arm2.advance(TICK)
    assert arm2.contact_force_n() == 0.0
    assert arm2.tissue_drag_mm()[1] == pytest.approx(u0 * math.exp(-2.0), rel=1e-2)
    assert abs(arm2.contact_force()[1]) < 1e-12  # nothing pulls an unloaded probe


def test_drag_fades_with_depth_and_moves_the_image_plane_tissue():
    dp = DeformationParams()
    pts = np.array([[0.0, 0.0, z] for z in (0.0, dp.depth_decay_mm, 3 * dp.depth_decay_mm)])
    u = drag_displacement_probe_mm(pts, np.array([0.5, 0.2]), dp)
    np.testing.assert_allclose(u[:, 0], 0.5 * np.exp(-np.array([0.0, 1.0, 3.0])))
    np.testing.assert_allclose(u[:, 1], 0.2 * np.exp(-np.array([0.0, 1.0, 3.0])))
    assert np.all(u[:, 2] == 0.0)
    from liverfsm.drivers.sim.ultrasound import UltrasoundSim
    from liverfsm.drivers.sim.profiles import ultrasound_params_for

    us = UltrasoundSim(make_phantom(0, COARSE), ultrasound_params_for("bench"), seed=1)
    T = make_T(None, np.array([0.0, 0.0, 160.0])) @ probe_down_pose(np.zeros(3))
    still = us.pixel_points_phantom_mm(T, 20.0)
    dragged = us.pixel_points_phantom_mm(T, 20.0, drag_probe_mm=(0.5, 0.0))
    shift = np.linalg.norm(dragged - still, axis=-1)  # (rows, cols)
    centre = shift[:, shift.shape[1] // 2]
    # a pixel at depth z shows the tissue that came from -u(z): 0.5 mm exp(-z / decay)
    z = us._z  # the rows' depths (pixel centres)
    np.testing.assert_allclose(centre, 0.5 * np.exp(-z / dp.depth_decay_mm), rtol=1e-4, atol=1e-6)
    assert centre[0] > 0.49 and centre[-1] < 0.01


# -- point 4 and 7: slips, a pose per mission time -------------------------------------------


def test_slip_only_above_the_friction_threshold_and_once_per_push():
    params = SlipParams(enabled=True, table_friction=0.3, translation_mm=0.3, yaw_deg=0.1)
    mass = 10.0
    limit = friction_threshold_n(params, mass, 20.0)
    assert limit == pytest.approx(0.3 * (10.0 * 9.81 + 20.0))
    motion = PhantomMotion()
    det = SlipDetector(params, mass, motion, np.random.default_rng(0))
    t = 0.0
    for f in np.linspace(0.0, 0.999 * limit, 500):  # a push that never reaches static friction
        assert det.step(t, (f, 0.0), 20.0, (0.0, 0.0)) is None
        t += TICK
    assert motion.slips == []
    for _ in range(200):  # sustained above it: one slip, the latch holds
        det.step(t, (0.0, 1.01 * limit), 20.0, (0.0, 0.0))
        t += TICK
    assert len(motion.slips) == 1
    s = motion.slips[0]
    assert s.translation_mm[0] == pytest.approx(0.0, abs=1e-12) and s.translation_mm[1] > 0.0  # along the push
    det.step(t, (0.0, 0.5 * limit), 20.0, (0.0, 0.0))  # released: re-armed
    det.step(t + TICK, (0.0, 1.01 * limit), 20.0, (0.0, 0.0))
    assert len(motion.slips) == 2
    # the travel is half-normal with std translation_mm; the yaw normal with std yaw_deg
    det2 = SlipDetector(params, mass, PhantomMotion(), np.random.default_rng(1))
    travel, yaw = [], []
    for k in range(4000):
        det2.step(k, (limit * 2, 0.0), 20.0, (0.0, 0.0))
        det2.step(k + 0.5, (0.0, 0.0), 20.0, (0.0, 0.0))
    for s in det2.motion.slips:
        travel.append(s.translation_mm[0])
        yaw.append(math.degrees(s.yaw_rad))
    assert len(travel) == 4000
    assert np.mean(travel) == pytest.approx(0.3 * math.sqrt(2 / math.pi), rel=0.05)
    assert np.std(yaw) == pytest.approx(0.1, rel=0.05)


def test_the_phantom_pose_is_a_function_of_the_mission_clock():
    motion = PhantomMotion()
    motion.record(Slip(2.0, (0.4, 0.0), math.radians(0.2), about_mm=(100.0, 0.0)))
    np.testing.assert_array_equal(motion.T_table_from_phantom(1.999), np.eye(4))
    T = motion.T_table_from_phantom(2.0)
    np.testing.assert_allclose(T[:3, 3] + T[:3, :3] @ np.array([100.0, 0.0, 0.0]), [100.4, 0.0, 0.0], atol=1e-12)

    class Breathing:  # what a patient profile adds: a term of time alone, no state touched
        def T_table_from_phantom(self, t_s: float) -> np.ndarray:
            return make_T(None, np.array([0.0, 0.0, 5.0 * math.sin(2 * math.pi * t_s / 4.0)]))

    motion.terms.append(Breathing())
    assert motion.T_table_from_phantom(1.0)[2, 3] == pytest.approx(5.0)
    assert motion.T_table_from_phantom(3.0)[2, 3] == pytest.approx(-5.0)
    restored = PhantomMotion()
    restored.restore(motion.to_json())
    np.testing.assert_allclose(restored.T_table_from_phantom(10.0), PhantomMotion(slips=motion.slips).T_table_from_phantom(10.0))


def test_a_sweep_that_pushes_past_friction_slips_the_phantom_in_the_world():
    """A light phantom (0.1 kg) on a wet table (mu 0.05): the sweep's drag (~1.5 N) exceeds its friction (~1 N)."""
    rig = make_sim_rig(SimSettings(profile="ideal", seed=1, phantom=COARSE), CancelScope(), None)
    world = rig.world
    motion = world.motion
    arm = SimArm(world, quiet_arm(), 0, probe_down_pose(np.array([430.0, 0.0, 300.0])), drag=DRAG,
                 slip=SlipDetector(SlipParams(enabled=True, table_friction=0.05, mass_kg=0.1), 0.1, motion, np.random.default_rng(3)))  # fmt: skip
    robot = SimRobot(arm, rig.clock, CancelScope(), Watchdogs([], CancelScope()))
    arm.t_s = rig.clock.now()
    before = world.T_base_from_phantom.copy()
    assert robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 10.0, 1.0, 300.0)
    robot.move_linear(robot.tcp_pose(), 10.0, 100.0, hold_force=ForceHold(target_n=20.0))
    assert motion.slips == []  # pressing straight down pushes nothing sideways
    goal = robot.tcp_pose()
    goal[0, 3] += 20.0
    robot.move_linear(goal, 10.0, 100.0, hold_force=ForceHold(target_n=20.0))
    assert len(motion.slips) >= 1
    s = motion.slips[0]
    assert s.translation_mm[0] > 0.0  # pushed along the sweep
    after = world.T_base_from_phantom
    assert 0.0 < np.linalg.norm(after[:2, 3] - before[:2, 3]) < 3.0
    # the truth of earlier moments is unchanged: the pose is a function of time
    np.testing.assert_allclose(motion.T_table_from_phantom(s.t_s - 1e-6) @ world.T_base_from_placed, before)


# -- point 5: CT day is not scan day -----------------------------------------------------------


def test_ct_day_deformation_is_a_few_mm_largest_at_the_skin():
    phantom = make_phantom(0, COARSE)
    params = ScanDayParams(surface_rms_mm=2.0)
    fld = ScanDayField.draw(params, 0, phantom.surface_z_mm)
    rng = np.random.default_rng(5)
    xy = rng.uniform([-100, -80], [100, 80], size=(3000, 2))
    top = phantom.surface_z_mm(xy[:, 0], xy[:, 1])
    rms = []
    for depth in (0.0, 25.0, 50.0, 100.0):
        p = np.column_stack([xy, top - depth])
        rms.append(float(np.sqrt((np.linalg.norm(fld.displacement_mm(p), axis=1) ** 2).mean())))
    env = [0.3 + 0.7 * math.exp(-d / 50.0) for d in (0.0, 25.0, 50.0, 100.0)]
    assert rms[0] == pytest.approx(2.0, rel=0.25)
    assert all(a > b for a, b in zip(rms, rms[1:]))  # largest near the surface
    # the profile follows the envelope (the random modes' RMS over one plane varies by some 20 %)
    np.testing.assert_allclose(np.array(rms), 2.0 * np.array(env), rtol=0.3)
    assert rms[-1] < 0.5 * rms[0]
    p = np.column_stack([xy, top - 40.0])
    np.testing.assert_allclose(fld.ct_from_table(fld.table_from_ct(p)), p, atol=1e-3)


def test_the_table_phantom_keeps_its_skin_and_moves_its_organs():
    phantom = make_phantom(0, COARSE)
    fld = ScanDayField.draw(ScanDayParams(surface_rms_mm=2.0), 0, phantom.surface_z_mm)
    tv = phantom.tissue
    table = warp_labels(tv.labels, tv.origin_mm, tv.spacing_mm, fld, keep=(int(Tissue.AIR), int(Tissue.FAT)))
    for code in (Tissue.AIR, Tissue.FAT):
        np.testing.assert_array_equal(table == code, tv.labels == code)
    changed = (table != tv.labels).mean()
    assert 0.001 < changed < 0.05
    # a vessel voxel on the table came from where the field says: the CT label there is the same
    idx = np.argwhere(table == Tissue.MHV)[::50]
    p = tv.origin_mm + idx * tv.spacing_mm
    assert (tv.lookup(fld.ct_from_table(p)) == Tissue.MHV).mean() > 0.9


def test_bench_truth_maps_ct_through_the_deformation_and_ideal_is_unchanged():
    rig = make_sim_rig(SimSettings(profile="bench", seed=0, phantom=COARSE), CancelScope(), None)
    w = rig.world
    assert w.scan_day is not None and w.phantom.ct_source is not None
    c = w.phantom.default_targets_ct_mm()
    rigid = (w.T_base_from_ct @ np.column_stack([c, np.ones(len(c))]).T).T[:, :3]
    moved = np.linalg.norm(w.ct_to_base(c) - rigid, axis=1)
    assert np.all((moved > 0.05) & (moved < 6.0))
    np.testing.assert_allclose(w.base_to_ct(w.ct_to_base(c)), c, atol=1e-3)
    assert rig.default_inputs()["hv_label"] is not w.phantom.annotation_image()  # a person's
    ideal = make_sim_rig(SimSettings(profile="ideal", seed=0, phantom=COARSE), CancelScope(), None)
    assert sim_profile("ideal").world == WorldParams()
    assert ideal.world.scan_day is None and ideal.world.phantom.ct_source is None
    assert ideal.robot.arm._drag is None and ideal.robot.arm._slip is None
    assert ideal.default_inputs()["hv_label"] is ideal.world.phantom.annotation_image()


# -- point 5: a person's annotation ------------------------------------------------------------


def test_boundary_jitter_moves_the_boundary_by_about_a_voxel_without_bias():
    n = 64
    g = np.indices((n, n, n)) - n / 2 + 0.5
    r = np.sqrt(g[1] ** 2 + g[2] ** 2)
    labels = np.where(r < 8.0, np.uint8(HVLabel.MHV), np.uint8(0))  # a cylinder along axis 0, 8 voxels radius
    params = AnnotatorParams(enabled=True, jitter_voxels=1.0)
    out = jitter_boundary(labels, params, np.random.default_rng(0))
    assert set(np.unique(out)) <= {0, int(HVLabel.MHV)}
    area = 2 * math.pi * 8.0 * n  # the lateral surface, voxels
    moved = np.count_nonzero(out != labels) / area  # mean |offset| of the boundary, voxels
    assert 0.6 < moved < 1.0  # E|N(0, 1)| = 0.80
    assert abs(np.count_nonzero(out) - np.count_nonzero(labels)) / np.count_nonzero(labels) < 0.03  # no bias
    np.testing.assert_array_equal(jitter_boundary(labels, params.model_copy(update={"jitter_voxels": 0.0}), np.random.default_rng(0)), labels)


def test_thin_branches_are_missed_with_their_children():
    trunk = Tube(points=np.array([[0.0, 0, 0], [10, 0, 0]]), radii=np.array([4.0, 3.5]), generation=0)
    thin = Tube(points=np.array([[10.0, 0, 0], [20, 5, 0]]), radii=np.array([1.4, 1.2]), generation=1)
    child = Tube(points=np.array([[20.0, 5, 0], [25, 9, 0]]), radii=np.array([3.0, 3.0]), generation=2)
    thick = Tube(points=np.array([[10.0, 0, 0], [20, -5, 0]]), radii=np.array([2.5, 2.2]), generation=1)
    always = AnnotatorParams(enabled=True, miss_radius_mm=1.5, miss_probability=1.0)
    assert missed_branches([trunk, thin, child, thick], always, np.random.default_rng(0)) == [False, True, True, False]
    never = always.model_copy(update={"miss_probability": 0.0})
    assert missed_branches([trunk, thin, child, thick], never, np.random.default_rng(0)) == [False] * 4


def test_each_annotator_traces_the_ivc_over_their_own_extent():
    spec = COARSE.model_dump_json()
    extents = []
    for seed in (0, 1, 2):
        phantom = make_phantom(seed, COARSE)
        img = annotated(seed, spec, AnnotatorParams(enabled=True, jitter_voxels=0.0, miss_probability=0.0))
        import SimpleITK as sitk

        arr = sitk.GetArrayFromImage(img)
        ks = np.flatnonzero((arr == int(HVLabel.IVC)).any(axis=(1, 2)))
        extents.append((ks[-1] - ks[0] + 1) * img.GetSpacing()[2])
        perfect = sitk.GetArrayFromImage(phantom.hv_label_image())
        assert np.all(arr[arr > 0] == perfect[arr > 0])  # no jitter, no misses: a subset of the true lumens
    assert all(100.0 - 4 < e < 220.0 + 4 for e in extents)  # 50-110 mm either side
    assert max(extents) - min(extents) > 5.0  # annotators differ


# -- determinism -----------------------------------------------------------------------------


def _sweep_frames(seed: int) -> tuple[list, object]:
    rig = make_sim_rig(SimSettings(profile="bench", seed=seed, phantom=COARSE), CancelScope(), None)
    robot, w = rig.robot, rig.world
    c = apply_T(w.T_base_from_phantom, w.phantom.confluence_mm)
    robot.move_linear(probe_down_pose(np.array([c[0], c[1], 280.0])), 50.0, 200.0)
    robot.zero_force_sensor()
    assert robot.move_until_contact(np.array([0.0, 0.0, -1.0]), 10.0, 1.0, 200.0)
    hold = ForceHold(target_n=20.0)
    robot.move_linear(robot.tcp_pose(), 10.0, 100.0, hold_force=hold)
    goal = robot.tcp_pose()
    goal[0, 3] += 6.0
    robot.move_linear(goal, 5.0, 100.0, hold_force=hold)
    # the move's settle at its goal lets the drag relax a little; a frame right after still shows it
    frames = [rig.probe.frame()]
    return frames, rig


def test_the_same_pose_and_seed_give_the_same_frame_with_every_effect_on():
    (fa,), a = _sweep_frames(3)
    (fb,), b = _sweep_frames(3)
    np.testing.assert_array_equal(fa.image, fb.image)
    np.testing.assert_array_equal(fa.T_base_from_probe, fb.T_base_from_probe)
    np.testing.assert_array_equal(a.world.T_base_from_phantom, b.world.T_base_from_phantom)
    drag = a.robot.arm.tissue_drag_mm()
    assert 0.01 < np.linalg.norm(drag) < 1.0 and drag[0] > 0  # along the sweep (+x), partly relaxed
    # and the drag is in the frame: rendering the same pose without it differs near the face
    T = a.robot.arm.true_probe_pose()
    still, _ = a.probe.us.render(a.world.base_to_phantom_T(T), a.robot.arm.contact_force_n())
    rows = slice(0, 40)  # the first 20 mm
    assert np.abs(still[rows].astype(int) - fa.image[rows].astype(int)).mean() > 0.5


def test_slips_travel_with_the_checkpoint_snapshot():
    a = make_sim_rig(SimSettings(profile="bench", seed=1, phantom=COARSE), CancelScope(), None)
    a.clock.advance(3.0)
    a.world.motion.record(Slip(1.0, (0.4, -0.2), math.radians(0.1), (430.0, 0.0)))
    snap = a.snapshot()
    b = make_sim_rig(SimSettings(profile="bench", seed=1, phantom=COARSE), CancelScope(), None)
    assert not np.allclose(a.world.T_base_from_phantom, b.world.T_base_from_phantom)
    b.restore(snap)
    np.testing.assert_allclose(b.world.T_base_from_phantom, a.world.T_base_from_phantom, atol=1e-12)
    assert b.world.surface_z_mm(430.0, 0.0) == pytest.approx(a.world.surface_z_mm(430.0, 0.0))
