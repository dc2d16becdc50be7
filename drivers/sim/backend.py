"""The ``sim`` backend: the digital twin's rig (robot, camera, probe, clock, calibration, truth).

:func:`make_sim_rig` builds one trial from :class:`SimSettings` (the mission's ``drivers:``
settings): the seeded phantom, its placement on the table, the true tool offsets behind the
calibrated ones, and the drivers on a virtual clock. The drivers render what the TRUE tools
see (calibration error and repeatability included) and report the CALIBRATED geometry, so
the pipeline never gets perfect geometry. Everything is deterministic from the seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from liverfsm.backend import Backend, BackendOptions, Resources, RunOptions
from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.drivers.base import Calibration, Rig
from liverfsm.drivers.safety import MAX_CONTACT_FORCE_N, install_safety_monitors, workspace_problems
from liverfsm.drivers.sim.annotation import annotated
from liverfsm.drivers.sim.camera_render import CameraRenderer
from liverfsm.drivers.sim.faults import FaultSchedule, FaultSpec, parse_fault, twin_faults
from liverfsm.drivers.sim.options import SimOptions
from liverfsm.drivers.sim.motion import ZERDINE_DENSITY_G_CM3, PhantomMotion, Slip, SlipDetector
from liverfsm.drivers.sim.phantom import Phantom, PhantomSpec, Tissue, make_phantom
from liverfsm.drivers.sim.profile_names import DEFAULT_PROFILE, PROFILE_NAMES, ProfileName
from liverfsm.drivers.sim.profiles import SimProfile, sim_profile
from liverfsm.drivers.sim.robot import ArmParams, SimArm, SimRobot
from liverfsm.drivers.sim.ultrasound import UltrasoundSim
from liverfsm.drivers.sim.scan_day import scan_day_phantom
from liverfsm.drivers.sim.sensors import SimCamera, SimProbe
from liverfsm.drivers.sim.truth import TwinTruth
from liverfsm.drivers.sim.world import (
    CalibrationError,
    PlacementRanges,
    SimWorld,
    WorldParams,
    draw_calibration_truth,
    draw_placement,
)
from liverfsm.geometry import invert, probe_down_pose
from liverfsm.watchdog import Watchdogs

# independent random streams per purpose, so adding a knob to one never shifts another
_STREAM_PLACEMENT = 101
_STREAM_CALIBRATION = 202
_STREAM_ARM = 303
_STREAM_US = 404
_STREAM_CAMERA = 505
_STREAM_SLIP = 606
# the UR5e's tool force/torque sensor measures +-50 N and +-10 Nm (datasheet): a zero or a
# drift outside that is no reading of it
FORCE_SENSOR_RANGE = (50.0, 10_000.0)  # N, Nmm


class SimSettings(BaseModel):
    """The mission's ``drivers:`` settings for the sim backend."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    profile: ProfileName = Field(DEFAULT_PROFILE, description="difficulty profile: " + " | ".join(PROFILE_NAMES))
    seed: int = Field(0, ge=0, description="picks the phantom, its placement, the tool errors and the noise")
    faults: list[FaultSpec] = Field(default_factory=list, description="injected faults (or KIND@STATE strings)")
    phantom: PhantomSpec | None = Field(None, description="phantom build; None = the default adult size")
    start_position_mm: tuple[float, float, float] = Field(
        (430.0, 0.0, 500.0), description="probe tip at the start, base frame, probe pointing down"
    )
    table_z_mm: float = Field(0.0, description="table top height in the base frame")
    probe_frame_rate_hz: float = Field(20.0, gt=0, le=200, description="rate the probe delivers frames at")
    probe_max_wait_s: float = Field(5.0, gt=0, description="longest a probe read waits for a new frame")
    count_computation: bool = Field(
        True, description="advance the mission clock by computations' wall time (a registration: the patient waits; "
        "the arm holds its pose and the watchdogs sample through it); "
        "false makes a run independent of the machine's speed (the evaluation)",
    )
    label_acquisitions: bool = Field(
        False, description="evaluation only: observers keep the twin's HV masks of every frame an Acquire state takes "
        "(the segmentation experiment; about 40 ms a frame)",
    )
    camera_frame_time_s: float = Field(1.0 / 30.0, ge=0, description="mission time one camera capture takes")
    placement: PlacementRanges | None = Field(None, description="override the profile's placement ranges")
    calibration_error: CalibrationError | None = Field(None, description="override the profile's tool errors")
    arm: dict[str, float] = Field(default_factory=dict, description="override ArmParams fields of the profile")
    world: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="override WorldParams fields of the profile, by section (drag, slip, scan_day, annotator)"
    )

    @field_validator("faults", mode="before")
    @classmethod
    def _parse_fault_strings(cls, value: Any) -> Any:
        if isinstance(value, list):
            return [parse_fault(v) if isinstance(v, str) else v for v in value]
        return value

    @field_validator("faults")
    @classmethod
    def _twin_faults(cls, faults: list[FaultSpec]) -> list[FaultSpec]:
        return twin_faults(faults)

    @field_validator("arm")
    @classmethod
    def _arm_overrides_valid(cls, arm: dict[str, float]) -> dict[str, float]:
        unknown = sorted(set(arm) - set(ArmParams.model_fields))
        if unknown:
            raise ValueError(f"unknown arm setting(s) {', '.join(unknown)}")
        try:
            ArmParams.model_validate({**ArmParams().model_dump(), **arm})
        except ValidationError as exc:  # located at drivers.arm, not at a made-up drivers.<field>
            first = exc.errors()[0]
            msg = str(first["msg"]).replace("Input should be", "must be")
            raise ValueError(f"{'.'.join(str(p) for p in first['loc'])}: {msg}") from None
        return arm

    @field_validator("world")
    @classmethod
    def _world_overrides_valid(cls, world: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        unknown = sorted(set(world) - set(WorldParams.model_fields))
        if unknown:
            raise ValueError(f"unknown world section(s) {', '.join(unknown)}")
        try:
            _merged_world(WorldParams(), world)
        except ValidationError as exc:
            first = exc.errors()[0]
            msg = str(first["msg"]).replace("Input should be", "must be")
            raise ValueError(f"{'.'.join(str(p) for p in first['loc'])}: {msg}") from None
        return world

    def resolved_profile(self) -> SimProfile:
        """The named profile with this mission's overrides applied."""
        p = sim_profile(self.profile)
        updates: dict[str, Any] = {}
        if self.placement is not None:
            updates["placement"] = self.placement
        if self.calibration_error is not None:
            updates["calibration"] = self.calibration_error
        if self.arm:
            updates["arm"] = ArmParams.model_validate({**p.arm.model_dump(), **self.arm})
        if self.world:
            updates["world"] = _merged_world(p.world, self.world)
        return p.model_copy(update=updates)


def _merged_world(base: WorldParams, overrides: dict[str, dict[str, Any]]) -> WorldParams:
    data = base.model_dump()
    for section, fields in overrides.items():
        data[section] = {**data[section], **fields}
    return WorldParams.model_validate(data)


@dataclass
class SimRig(Rig):
    """The sim's :class:`Rig`, also the engine's backend resources (``on_state`` = :meth:`set_active_state`)."""

    faults: FaultSchedule = field(default_factory=lambda: FaultSchedule([]))
    profile: SimProfile | None = None
    settings: SimSettings | None = None

    def set_active_state(self, name: str) -> None:
        """The engine entered mission state ``name``: faults bound to it start their clocks."""
        self.faults.enter(name, self.clock.now())
        robot = self.robot
        if isinstance(robot, SimRobot):
            robot.arm.set_external_force(np.zeros(3))

    on_state = set_active_state

    def settings_used(self) -> dict[str, Any]:
        """The seed and profile this twin was built with (the command line's, else the mission's or the defaults)."""
        return {"seed": self.settings.seed, "profile": self.settings.profile} if self.settings is not None else {}

    def default_inputs(self) -> dict[str, Any]:
        """The phantom's CT, HV annotation and default targets, for missions that name none."""
        phantom = self.world.phantom
        return {
            "ct": phantom.ct_image(),
            "hv_label": self.annotation(),
            "targets": phantom.default_targets_ct_mm(),
        }

    def annotation(self) -> Any:
        """The CT's HV annotation: a person's (the profile's ``world.annotator``) or the phantom's own."""
        params = self.profile.world.annotator if self.profile is not None else None
        phantom = self.world.phantom
        ct = phantom.ct_source or phantom
        if params is None or not params.enabled:
            return ct.annotation_image()
        return annotated(ct.seed, ct.spec.model_dump_json(), params)

    def snapshot(self) -> dict[str, Any]:
        snap: dict[str, Any] = {"t_s": self.clock.now(), "T_base_from_tcp": self.robot.tcp_pose().tolist()}
        if isinstance(self.robot, SimRobot):
            snap["force_sensor"] = self.robot.force_sensor_state()
        if self.world.motion.slips:
            snap["phantom_slips"] = self.world.motion.to_json()
        return snap

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Put the arm back where a checkpoint left it (a resumed run starts from there).

        The snapshot is checked against the caps first (ValueError: the run stops with exit 2
        before anything moves): a finite rigid pose inside the capped workspace whose contact
        force is under the force cap, and a finite, non-negative mission time. The force
        sensor's zero and drift are put back too: without them a resumed run read the sensor's
        bias as contact force until its next touch-down re-zeroed it.
        """
        robot = self.robot
        unknown = set(snapshot) - {"t_s", "T_base_from_tcp", "phantom_slips", "force_sensor"}
        if unknown:
            raise ValueError(f"unknown snapshot keys {sorted(unknown)[:5]}")
        sensor = snapshot.get("force_sensor")
        if sensor is not None:
            _check_force_sensor(sensor)
        t = snapshot.get("t_s", 0.0)
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (0.0 <= float(t) <= 1e7):
            raise ValueError(f"t_s {str(t)[:40]} is not a mission time in [0, 1e7] s")
        if "T_base_from_tcp" in snapshot:
            T = np.asarray(snapshot["T_base_from_tcp"], dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
                raise ValueError("T_base_from_tcp is not a finite 4x4 homogeneous transform")
            R = T[:3, :3]
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise ValueError("T_base_from_tcp's rotation is not a rotation")
            problems = workspace_problems(tuple(T[:3, 3]), tuple(T[:3, 3]))
            if problems:
                raise ValueError(f"T_base_from_tcp at {np.round(T[:3, 3], 1).tolist()} mm: " + "; ".join(p.replace("min_mm ", "").replace("max_mm ", "") for p in problems))
        if isinstance(robot, SimRobot) and "T_base_from_tcp" in snapshot:
            before = robot.arm.pose() if hasattr(robot.arm, "pose") else None
            robot.arm.set_pose(T)
            robot.arm.advance(0.0)
            force = float(robot.arm.contact_force_n())
            if not force <= MAX_CONTACT_FORCE_N:
                if before is not None:
                    robot.arm.set_pose(before)
                raise ValueError(f"T_base_from_tcp at {np.round(T[:3, 3], 1).tolist()} mm presses {force:.0f} N, over the {MAX_CONTACT_FORCE_N:g} N cap")
        slips = PhantomMotion()
        if "phantom_slips" in snapshot:
            slips.restore(snapshot["phantom_slips"])  # ValueError on a malformed list
        t = float(t)
        if isinstance(self.clock, VirtualClock) and t > self.clock.now():
            self.clock.advance(t - self.clock.now())
        if sensor is not None and isinstance(robot, SimRobot):
            robot.restore_force_sensor(sensor)  # after the clock: the drift of the time skipped is replaced
        if slips.slips:  # the phantom stays where it slipped to
            self.world.motion.restore(snapshot["phantom_slips"])
            if isinstance(robot, SimRobot):
                robot.arm.forget_surface()

    @property
    def world(self) -> SimWorld:
        assert isinstance(self.truth, TwinTruth)
        return self.truth.world


def _check_force_sensor(sensor: Any) -> None:
    """A snapshot's force_sensor: {"zero": 6 numbers, "drift": 6 numbers}, finite and within the sensor's range."""
    if not isinstance(sensor, dict) or set(sensor) != {"zero", "drift"}:
        raise ValueError("force_sensor is not {zero: [6 numbers], drift: [6 numbers]}")
    for key, values in sensor.items():
        ok = isinstance(values, list) and len(values) == 6 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        if not ok or not all(abs(float(v)) <= FORCE_SENSOR_RANGE[i // 3] for i, v in enumerate(values)):
            raise ValueError(f"force_sensor.{key} is not 6 finite numbers within +-{FORCE_SENSOR_RANGE[0]:g} N / +-{FORCE_SENSOR_RANGE[1]:g} Nmm")


def make_sim_rig(settings: SimSettings, scope: CancelScope, watchdogs: Watchdogs | None) -> SimRig:
    """Build one deterministic trial of the twin from the settings."""
    profile = settings.resolved_profile()
    seed = settings.seed
    world, us, calibration, clock = _make_world(settings, profile)
    slip = None
    if profile.world.slip.enabled:
        mass_kg = profile.world.slip.mass_kg or phantom_mass_kg(world.phantom)
        slip = SlipDetector(profile.world.slip, mass_kg, world.motion, np.random.default_rng([seed, _STREAM_SLIP]))
    arm = SimArm(
        world,
        profile.arm,
        seed * 1000 + _STREAM_ARM,
        probe_down_pose(np.asarray(settings.start_position_mm, dtype=float)),
        T_true_from_cmd=world.T_true_from_cmd,
        table_z_mm=settings.table_z_mm,
        drag=profile.world.drag,
        slip=slip,
    )
    robot = SimRobot(arm, clock, scope, watchdogs)
    clock.run_during_computation(robot.hold)  # the controller holds the probe, the watchdogs sample
    faults = FaultSchedule(settings.faults)
    camera = SimCamera(
        CameraRenderer(world.phantom, profile.camera, seed=seed * 1000 + _STREAM_CAMERA),
        arm,
        world,
        calibration,
        clock,
        scope,
        faults,
        settings.camera_frame_time_s,
    )
    probe = SimProbe(
        us, robot, world, clock, scope, watchdogs, faults, settings.probe_frame_rate_hz, settings.probe_max_wait_s
    )
    rig = SimRig(
        robot=robot,
        camera=camera,
        probe=probe,
        clock=clock,
        calibration=calibration,
        truth=TwinTruth(world, probe, settings.label_acquisitions),
        faults=faults,
        profile=profile,
        settings=settings,
    )
    if faults.robot_faults:
        robot.fault_hook = _robot_fault_hook(arm, faults, world.motion)
    return rig


def _make_world(settings: SimSettings, profile: SimProfile) -> tuple[SimWorld, UltrasoundSim, Calibration, VirtualClock]:
    """The trial's world (the seeded phantom, its placement, the true tool offsets), the
    ultrasound simulator, the calibration the drivers report and the mission clock."""
    seed = settings.seed
    phantom = make_phantom(seed, settings.phantom)
    scan_day = None
    if profile.world.scan_day.enabled:  # the phantom on the table is the CT's, deformed
        phantom, scan_day = scan_day_phantom(seed, phantom.spec.model_dump_json(), profile.world.scan_day)
    T_base_from_phantom = draw_placement(
        profile.placement, np.random.default_rng([seed, _STREAM_PLACEMENT]), settings.table_z_mm
    )
    us = UltrasoundSim(phantom, profile.ultrasound, seed=seed * 1000 + _STREAM_US)
    calibration = Calibration(us_spacing_mm=tuple(float(s) for s in us.spacing_mm))
    T_fp_cal = np.asarray(calibration.T_flange_from_probe, dtype=float)
    T_fc_cal = np.asarray(calibration.T_flange_from_camera, dtype=float)
    T_fp_true, T_fc_true = draw_calibration_truth(
        profile.calibration, T_fp_cal, T_fc_cal, np.random.default_rng([seed, _STREAM_CALIBRATION])
    )
    # the commanded TCP is the calibrated tip: T_true_from_cmd = inv(T_flange_from_probe_true) @ T_flange_from_probe_cal
    T_true_from_cmd = invert(T_fp_true) @ T_fp_cal
    clock = VirtualClock(count_computation=settings.count_computation)
    motion = PhantomMotion()
    world = SimWorld(
        phantom, T_base_from_phantom, T_fp_true, T_fc_true, settings.table_z_mm, T_true_from_cmd,
        motion=motion, now=clock.now, scan_day=scan_day,
    )  # fmt: skip
    return world, us, calibration, clock


def phantom_mass_kg(phantom: Phantom) -> float:
    """The phantom's mass: its body's volume at the density of Zerdine (CIRS's tissue-mimicking gel)."""
    n = int(np.count_nonzero(phantom.tissue.labels != Tissue.AIR))
    volume_cm3 = n * phantom.tissue.spacing_mm**3 / 1000.0
    return volume_cm3 * ZERDINE_DENSITY_G_CM3 / 1000.0


def _robot_fault_hook(arm: SimArm, faults: FaultSchedule, motion: PhantomMotion):  # noqa: ANN202 - a closure
    """Per-tick injection of the robot's faults (force spike level, protective-stop latch) and the phantom's injected slips."""
    state = {"spike": 0.0}

    def hook(now: float) -> None:
        spike = faults.active("force_spike", now)
        level = spike.spike_n() if spike is not None else 0.0
        if level != state["spike"]:
            state["spike"] = level
            arm.set_external_force(np.array([0.0, 0.0, level]))
        if faults.fire_once("protective_stop", now) is not None:
            arm.trigger_protective_stop("protective stop (injected fault)")
        slip = faults.fire_once("phantom_slip", now)
        if slip is not None:
            motion.record(Slip(float(now), (slip.travel_mm(), 0.0), 0.0))

    return hook


class SimBackend(Backend):
    """``drivers.backend: sim``: the digital twin; ``--seed``, ``--profile`` and ``--fault`` apply.

    :meth:`open` always appends the hard safety monitors (a force limit at the 45 N cap and
    the capped workspace box, :func:`liverfsm.drivers.safety.install_safety_monitors`) to the
    run's watchdogs, after the mission's own: no mission can remove them.
    """

    Settings: ClassVar[type[BaseModel]] = SimSettings
    Options: ClassVar[type[BackendOptions]] = SimOptions
    provides: ClassVar[tuple[str, ...]] = ("rig",)

    @classmethod
    def preflight(cls, settings: BaseModel, states: set[str]) -> list[tuple[tuple[Any, ...], str]]:
        """A fault in ``drivers.faults`` bound to a state the mission lacks would never fire."""
        assert isinstance(settings, SimSettings)
        return [
            (("faults", i), f"fault {f.kind}@{f.state}: state {f.state!r} is not in the mission")
            for i, f in enumerate(settings.faults)
            if f.state is not None and f.state not in states
        ]

    description: ClassVar[str] = "digital twin: seeded phantom, simulated UR5e, D405 and B-mode probe; virtual clock"

    @classmethod
    def open(cls, settings: BaseModel, options: RunOptions, scope: CancelScope, watchdogs: Watchdogs) -> Resources:
        assert isinstance(settings, SimSettings)
        sim_options = cls.options(options)
        assert isinstance(sim_options, SimOptions)
        updates = sim_options.settings_updates(settings.faults)
        if updates:
            settings = SimSettings.model_validate({**settings.model_dump(), **updates})
        install_safety_monitors(watchdogs)
        return make_sim_rig(settings, scope, watchdogs)
