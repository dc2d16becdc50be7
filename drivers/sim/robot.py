"""The digital twin's arm: TCP-level contact physics (:class:`SimArm`) and the Robot driver on it.

:class:`SimArm` is the physics with no clock of its own: a commanded TCP pose, the true
probe tip behind it (tool-calibration error and repeatability), a contact force from the
body's surface and a nonlinear tissue stiffness, a very stiff table, and a force/torque
sensor with bias, drift and noise. Whoever owns time drives it: :class:`SimRobot` on the
sim's virtual clock, the fake UR controller in real time.

:class:`SimRobot` implements :class:`liverfsm.drivers.base.Robot`: every move is sampled at
the 500 Hz control tick (one ``set_pose`` + ``advance`` + clock step per tick), the cancel
scope is checked and the watchdogs see a :class:`RobotTick` on every tick, so a trip stops
the arm within that tick. The per-tick work is plain float arithmetic (no pydantic objects,
few NumPy calls) so a 3.6 s move simulates in a few tens of milliseconds.

Force convention (everywhere in this module): forces are those the environment exerts ON the
probe, in the base frame. Pressing down on the body therefore reads a positive z force.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.drivers.base import ForceHold, ProtectiveStop, RobotTick, SafetyStatus
from liverfsm.drivers.safety import MAX_FREE_SPEED_MM_S, SAFETY_CAPS, SafetyCaps
from liverfsm.drivers.sim.deformation import DragParams, steady_drag_mm
from liverfsm.drivers.sim.motion import SlipDetector
from liverfsm.drivers.sim.trajectory import linear_path_length_mm, trapezoid_arc_mm
from liverfsm.geometry import checked_pose, invert, matrix_from_rotvec, rotvec_from_matrix
from liverfsm.watchdog import Watchdogs


class SurfaceModel(Protocol):
    """The top of the body in the BASE frame.

    ``surface_z_mm`` takes floats or equal-shaped arrays and returns the surface height
    (mm, base z) there, NaN where there is no body (the table is then the only contact).
    """

    def surface_z_mm(self, x_mm: float | np.ndarray, y_mm: float | np.ndarray) -> float | np.ndarray: ...


class ArmParams(BaseModel):
    """Physics of the arm, the tissue under it and its force sensor, plus the sim controller's settings.

    Defaults are the bench (UR5e with its built-in F/T sensor on the CIRS abdomen phantom).
    The tissue law ``F = k1 d + k2 d^2`` (d = penetration along the surface normal) stiffens
    with depth as soft tissue does and gives 20 N at 4 mm, the push the ultrasound
    simulator's compression field applies at 20 N (deformation.surface_mm_per_n).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    tick_s: float = Field(0.002, gt=0, description="control period (UR5e: 500 Hz)")
    tissue_k1_n_per_mm: float = Field(2.5, gt=0, description="linear tissue stiffness at first touch")
    tissue_k2_n_per_mm2: float = Field(0.625, ge=0, description="quadratic stiffening with depth")
    table_stiffness_n_per_mm: float = Field(500.0, gt=0, description="the table: very stiff")
    force_noise_n: float = Field(0.4, ge=0, description="white noise of each force axis per sample (std)")
    torque_noise_nmm: float = Field(15.0, ge=0, description="white noise of each torque axis per sample (std)")
    force_bias_n: float = Field(3.0, ge=0, description="std of the constant sensor bias per axis (zeroing removes it)")
    force_drift_n_per_sqrt_s: float = Field(0.05, ge=0, description="random-walk drift of each force axis")
    repeatability_mm: float = Field(0.1, ge=0, description="std per axis of where the tip really stops, per move end")
    protective_stop_n: float = Field(150.0, gt=0, description="hard limit of the true contact force: the arm freezes")
    max_speed_mm_s: float = Field(
        MAX_FREE_SPEED_MM_S, gt=0, le=MAX_FREE_SPEED_MM_S, description="fastest TCP speed a move may ask for (safety cap)"
    )
    max_accel_mm_s2: float = Field(5000.0, gt=0, description="largest TCP acceleration a move may ask for")
    contact_accel_mm_s2: float = Field(100.0, gt=0, description="acceleration of move_until_contact")
    force_filter_s: float = Field(0.01, gt=0, description="low-pass time constant of the contact detector")
    in_contact_n: float = Field(2.0, gt=0, description="zeroed force norm above which a tick counts as in contact")
    admittance_period_ticks: int = Field(
        5, ge=1, description="force hold: one admittance update per this many ticks, on their mean force"
    )


def tissue_force_n(depth_mm: float, params: ArmParams) -> float:
    """Normal force of the tissue at ``depth_mm`` of penetration (0 when not touching)."""
    if depth_mm <= 0.0:
        return 0.0
    return params.tissue_k1_n_per_mm * depth_mm + params.tissue_k2_n_per_mm2 * depth_mm * depth_mm


_SURFACE_CACHE_MM = 0.5  # re-evaluate the surface after the tip moved this far sideways
_GRAD_STEP_MM = 0.5  # finite-difference step for the surface normal
_NOISE_BLOCK = 4096
HOLD_SETTLE_S = 1.0  # longest a force-held move keeps correcting at its goal


class SimArm:
    """TCP-level arm physics in contact with a surface; no clock of its own.

    ``T_base_from_tcp0``: the initial commanded TCP (the calibrated probe tip).
    ``T_true_from_cmd``: the tool-calibration error, the commanded TCP frame's pose seen from
    the true probe tip, so ``true_probe_pose() = pose() @ invert(T_true_from_cmd)`` (plus
    the repeatability offset). The world and the ultrasound see the true pose; the controller
    reports :meth:`pose`.

    ``drag`` (deformation.DragParams) makes the tissue under a sliding probe ride along and pull
    it back (:meth:`tissue_drag_mm`); ``slip`` (motion.SlipDetector) watches the probe's
    horizontal push on the phantom and records its slips (issue #14 points 3-4).

    Drive it with :meth:`set_pose` (the servo target for this tick) then :meth:`advance` (time
    passes: drift, noise, contact force and the protective-stop latch are updated there).
    The readings (:meth:`wrench`, :meth:`contact_force_n`, ...) are those of the last advance.
    """

    def __init__(
        self,
        surface: SurfaceModel,
        params: ArmParams,
        seed: int,
        T_base_from_tcp0: np.ndarray,
        T_true_from_cmd: np.ndarray = np.eye(4),
        table_z_mm: float = 0.0,
        drag: DragParams | None = None,
        slip: SlipDetector | None = None,
    ) -> None:
        self.surface = surface
        self.params = params
        self.table_z_mm = float(table_z_mm)
        self._rng = np.random.default_rng([int(seed), 0x5A11])
        self._cmd = np.array(T_base_from_tcp0, dtype=float)
        self._T_cmd_from_true = invert(np.asarray(T_true_from_cmd, dtype=float))
        self._tip_in_cmd = self._T_cmd_from_true[:3, 3].tolist()
        self._rep = [0.0, 0.0, 0.0]
        self._bias = np.concatenate(
            [self._rng.normal(0.0, params.force_bias_n, 3), self._rng.normal(0.0, 10.0 * params.force_bias_n, 3)]
        )
        self._drift_base = np.zeros(6)
        self._noise_scale = np.array([params.force_noise_n] * 3 + [params.torque_noise_nmm] * 3)
        self._drift_scale = np.array([params.force_drift_n_per_sqrt_s] * 3 + [10.0 * params.force_drift_n_per_sqrt_s] * 3)
        self._pre = np.zeros((0, 6))
        self._drift_inc = self._drift_cum = self._pre
        self._block_i = 0
        self._external = [0.0, 0.0, 0.0]
        self._cache: tuple[float, float, float, float, float] | None = None
        self.protective_stop = False
        self.protective_stop_detail = ""
        self._armed_latch = True  # the latch re-arms once the force has fallen below the limit
        self._fx = self._fy = self._fz = 0.0
        self._normal_n = 0.0
        self._pen = 0.0
        self._wrench = np.zeros(6)
        self.t_s = 0.0  # time integrated by advance (not a clock: whoever drives the arm owns time)
        self._drag = drag if drag is not None and drag.enabled else None
        self._slip = slip
        self._u = [0.0, 0.0]  # tissue drag at the face, base x/y (mm)
        self._kt = 0.0  # tangential contact stiffness now (N/mm)
        self._depth = 0.0
        self._tip_xy = (0.0, 0.0)
        self._tissue_xyz = (0.0, 0.0, 0.0)
        self._update_contact()
        self._last_xy = self._tip_xy
        self._wrench = self._bias + np.array([self._fx, self._fy, self._fz, 0.0, 0.0, 0.0])

    # -- commands -------------------------------------------------------------------------
    def set_pose(self, T_base_from_tcp: np.ndarray) -> None:
        """Servo the commanded TCP to this pose for the coming tick (ignored while protective-stopped)."""
        if not self.protective_stop:
            self._cmd = np.array(T_base_from_tcp, dtype=float)

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` pass: sensor drift and noise, contact force, protective-stop latch."""
        if self._block_i >= self._pre.shape[0]:
            self._new_noise_block()
        i = self._block_i
        self._block_i += 1
        self.t_s += dt_s
        if dt_s != self.params.tick_s:
            # the block's drift steps are for one tick; rescale this step to dt_s
            self._drift_base += (math.sqrt(max(dt_s, 0.0) / self.params.tick_s) - 1.0) * self._drift_inc[i]
        self._update_contact()
        if dt_s > 0.0 and (self._drag is not None or self._slip is not None):
            self._tangential(dt_s)
        fx, fy, fz = self._fx, self._fy, self._fz
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if norm > self.params.protective_stop_n:
            if self._armed_latch and not self.protective_stop:
                self.protective_stop = True
                self.protective_stop_detail = (
                    f"protective stop: contact force {norm:.1f} N > {self.params.protective_stop_n:.0f} N"
                )
                self._armed_latch = False
        else:
            self._armed_latch = True
        # the contact acts at the TCP: no moment about it, so the torques are bias, drift, noise
        w = self._pre[i] + self._drift_base
        w[0] += fx
        w[1] += fy
        w[2] += fz
        self._wrench = w

    def _tangential(self, dt_s: float) -> None:
        """Tissue drag (deformation.DragParams) and the phantom's slips (motion.SlipDetector), once per advance.

        The drag follows the tip while the tissue sticks (at most the tip's travel per tick) up
        to its sliding value ``steady_drag_mm`` along the motion, and relaxes exponentially
        when the probe stops or leaves the body. The dragged tissue pulls the probe back with
        ``k_t u``; the probe pushes the phantom with the opposite of the tissue's force on it.
        """
        x, y = self._tip_xy
        vx, vy = (x - self._last_xy[0]) / dt_s, (y - self._last_xy[1]) / dt_s
        self._last_xy = self._tip_xy
        u = self._u
        drag = self._drag
        if drag is not None:
            speed = math.hypot(vx, vy)
            target = steady_drag_mm(self._depth, speed, drag)
            if target > 0.0:
                tx, ty = target * vx / speed, target * vy / speed
                ex, ey = tx - u[0], ty - u[1]
                e = math.hypot(ex, ey)
                step = speed * dt_s  # sticking: the tissue moves with the tip at most
                if e > step:
                    ex, ey = ex * step / e, ey * step / e
                u[0] += ex
                u[1] += ey
            else:
                k = math.exp(-dt_s / drag.relax_s)
                u[0] *= k
                u[1] *= k
            self._kt = drag.tangential_ratio * self._normal_tissue / self._depth if self._depth > 0.0 else 0.0
            self._fx -= self._kt * u[0]
            self._fy -= self._kt * u[1]
        if self._slip is not None and self._normal_tissue > 0.0:
            tx, ty, tz = self._tissue_xyz
            push = (-(tx - self._kt * u[0]), -(ty - self._kt * u[1]))
            if self._slip.step(self.t_s - dt_s, push, tz, (x, y)) is not None:
                self.forget_surface()

    def sensor_drift(self) -> np.ndarray:
        """(6,) the force/torque sensor's drift at the last advance (fx, fy, fz N; tx, ty, tz Nmm)."""
        i = self._block_i - 1
        return self._drift_base + (self._drift_cum[i] if i >= 0 else 0.0)

    def set_sensor_drift(self, drift: np.ndarray) -> None:
        """Put the sensor's drift where it was (a restored checkpoint); the walk goes on from there."""
        delta = np.asarray(drift, dtype=float).reshape(6) - self.sensor_drift()
        self._drift_base = self._drift_base + delta  # every later sample is _pre[i] + _drift_base
        self._wrench = self._wrench + delta

    def forget_surface(self) -> None:
        """The body moved under the probe (a slip, a restored checkpoint): re-read the surface next tick."""
        self._cache = None

    def tissue_drag_mm(self) -> np.ndarray:
        """(3,) drag of the tissue at the probe face, base frame (mm; z = 0): what the probe's image shows moved."""
        return np.array([self._u[0], self._u[1], 0.0])

    def _new_noise_block(self) -> None:
        """Draw the next few seconds of sensor noise and drift at once (the per-tick work stays tiny)."""
        if self._pre.shape[0]:
            self._drift_base = self._drift_base + self._drift_cum[-1]
        z = self._rng.standard_normal((_NOISE_BLOCK, 12))
        self._drift_inc = z[:, 6:] * self._drift_scale * math.sqrt(self.params.tick_s)
        self._drift_cum = np.cumsum(self._drift_inc, axis=0)
        self._pre = self._bias + z[:, :6] * self._noise_scale + self._drift_cum
        self._block_i = 0

    def finish_move(self) -> None:
        """A move came to rest: redraw where the tip really stopped (repeatability)."""
        self._rep = self._rng.normal(0.0, self.params.repeatability_mm, 3).tolist()

    def trigger_protective_stop(self, detail: str) -> None:
        """Latch a protective stop from outside the contact model (fault injection)."""
        self.protective_stop = True
        self.protective_stop_detail = detail

    def unlock(self) -> None:
        """Release a protective stop; it latches again only after the force fell below the limit."""
        self.protective_stop = False
        self.protective_stop_detail = ""

    def set_external_force(self, force_n: np.ndarray) -> None:
        """An extra true force on the probe (base frame, N): a collision or a patient's movement."""
        self._external = [float(v) for v in np.asarray(force_n, dtype=float).reshape(3)]

    # -- readings -------------------------------------------------------------------------
    def pose(self) -> np.ndarray:
        """T_base_from_tcp as the controller reports it (the commanded, calibrated TCP)."""
        return self._cmd.copy()

    def true_probe_pose(self) -> np.ndarray:
        """T_base_from_probe of the real tip: calibration error and repeatability applied."""
        T = self._cmd @ self._T_cmd_from_true
        T[:3, 3] += np.asarray(self._rep)
        return T

    def true_tip_mm(self) -> np.ndarray:
        """(3,) position of the real probe tip in the base frame."""
        return self._cmd[:3, :3] @ np.asarray(self._tip_in_cmd) + self._cmd[:3, 3] + np.asarray(self._rep)

    def wrench(self) -> np.ndarray:
        """(6,) raw F/T reading: contact force + bias + drift + noise (N, N·mm; base frame, on the probe)."""
        return self._wrench.copy()

    def contact_force(self) -> np.ndarray:
        """(3,) true force on the probe (base frame, N): tissue, table and any external force."""
        return np.array([self._fx, self._fy, self._fz])

    def contact_force_n(self) -> float:
        """True normal force of the body and table on the probe (N), what compresses the tissue."""
        return self._normal_n

    def penetration_mm(self) -> float:
        """Depth of the true tip below the surface it is over (body, else table); negative = clearance."""
        return self._pen

    # -- physics --------------------------------------------------------------------------
    def _surface_at(self, x: float, y: float) -> tuple[float, float, float]:
        """Surface height and slope at (x, y); a local linearisation refreshed every half millimetre."""
        c = self._cache
        if c is None or (x - c[0]) ** 2 + (y - c[1]) ** 2 > _SURFACE_CACHE_MM**2:
            h = _GRAD_STEP_MM
            zs = np.asarray(
                self.surface.surface_z_mm(np.array([x, x + h, x - h, x, x]), np.array([y, y, y, y + h, y - h])),
                dtype=float,
            ).reshape(5)
            z0 = float(zs[0])
            gx = _slope(zs[0], zs[1], zs[2], h)
            gy = _slope(zs[0], zs[3], zs[4], h)
            c = (x, y, z0, gx, gy)
            self._cache = c
        z = c[2] + c[3] * (x - c[0]) + c[4] * (y - c[1])
        return z, c[3], c[4]

    def _update_contact(self) -> None:
        (r0, r1, r2), (r3, r4, r5), (r6, r7, r8) = self._cmd[:3, :3].tolist()
        px, py, pz = self._cmd[:3, 3].tolist()
        t0, t1, t2 = self._tip_in_cmd
        e0, e1, e2 = self._rep
        x = r0 * t0 + r1 * t1 + r2 * t2 + px + e0
        y = r3 * t0 + r4 * t1 + r5 * t2 + py + e1
        z = r6 * t0 + r7 * t1 + r8 * t2 + pz + e2
        fx = fy = fz = 0.0
        normal = 0.0
        depth = 0.0
        self._tip_xy = (x, y)
        zs, gx, gy = self._surface_at(x, y)
        if zs == zs:  # over the body (NaN is not equal to itself)
            inv = 1.0 / math.sqrt(gx * gx + gy * gy + 1.0)
            pen = zs - z
            depth = pen * inv  # along the surface normal
            if depth > 0.0:
                normal = self.params.tissue_k1_n_per_mm * depth + self.params.tissue_k2_n_per_mm2 * depth * depth
                fx, fy, fz = -gx * inv * normal, -gy * inv * normal, inv * normal
        else:
            pen = self.table_z_mm - z
        self._depth = max(depth, 0.0)
        self._normal_tissue = normal
        self._tissue_xyz = (fx, fy, fz)
        table_depth = self.table_z_mm - z
        if table_depth > 0.0:
            ft = self.params.table_stiffness_n_per_mm * table_depth
            fz += ft
            normal += ft
        self._pen = pen
        self._normal_n = normal
        e = self._external
        self._fx = fx + e[0]
        self._fy = fy + e[1]
        self._fz = fz + e[2]


def _slope(z0: float, zp: float, zm: float, h: float) -> float:
    """Central difference where both sides are on the body, one-sided at its edge, 0 off it."""
    if zp == zp and zm == zm:
        return float(zp - zm) / (2 * h)
    if zp == zp and z0 == z0:
        return float(zp - z0) / h
    if zm == zm and z0 == z0:
        return float(z0 - zm) / h
    return 0.0


class SimRobot:
    """:class:`liverfsm.drivers.base.Robot` on a :class:`SimArm` and a virtual clock.

    Every motion runs tick by tick: command the arm, let one tick pass on the arm and the
    clock, hand the watchdogs a :class:`RobotTick`, check the cancel scope. A trip (or a
    timeout, or a signal) therefore stops the arm where it is within that tick and raises
    :class:`liverfsm.cancel.Cancelled`; a protective stop raises :class:`ProtectiveStop`.
    ``fault_hook`` (the rig's fault schedule) is called with the clock time on each tick
    while it is set.

    The safety caps (:mod:`liverfsm.drivers.safety`) hold here whatever the caller asks: a
    move faster than the free-space cap is refused, a move that starts in contact (or holds
    a force, or seeks contact) faster than the in-contact cap is refused, and touching
    anything at a tick speed above the in-contact cap latches a protective stop, as a UR
    controller's safety limits do.
    """

    def __init__(
        self,
        arm: SimArm,
        clock: VirtualClock,
        scope: CancelScope,
        watchdogs: Watchdogs | None = None,
        caps: SafetyCaps = SAFETY_CAPS,
    ) -> None:
        self.arm = arm
        self.caps = caps
        self._contact_cap = caps.max_speed_in_contact_mm_s
        self.clock = clock
        self.scope = scope
        self.watchdogs = watchdogs
        self.fault_hook: Callable[[float], None] | None = None  # set by the rig's fault schedule
        self._dt = arm.params.tick_s
        self._zero = np.zeros(6)
        self._zero3 = self._zero[:3]
        self._filtered = [0.0, 0.0, 0.0]
        self._force_norm = 0.0
        self._in_contact_n = arm.params.in_contact_n
        self._alpha = min(1.0, self._dt / arm.params.force_filter_s)
        self._last_t = clock.now()
        self._stop_event = threading.Event()
        self._hold_sum = 0.0
        self._hold_n = 0

    # -- Robot protocol -------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """T_base_from_tcp as measured (the calibrated probe tip)."""
        return self.arm.pose()

    def move_linear(
        self,
        T_base_from_tcp: np.ndarray,
        speed_mm_s: float,
        accel_mm_s2: float,
        hold_force: ForceHold | None = None,
    ) -> None:
        """Trapezoidal straight-line move; blocks (on the virtual clock) until reached or stopped.

        With ``hold_force`` the TCP's base z is corrected by an admittance law on the zeroed
        force norm: every ``admittance_period_ticks`` ticks the mean force of the last window
        is compared with the target, and ``gain_mm_per_n`` times the error (ignored inside a
        quarter of the band, capped at ``max_correction_mm`` from the commanded path) is
        spread over the next window. At the goal it keeps correcting (at most
        ``HOLD_SETTLE_S``) until a window's mean force lies within half the band, so a move to
        the pose the TCP already has presses to the target force where it stands. The
        corrections stay applied after the move (``tcp_pose`` reports them).
        """
        T_goal = checked_pose(T_base_from_tcp)
        self._check_motion(speed_mm_s, accel_mm_s2, in_contact=hold_force is not None or self._touching())
        self._begin()
        T_start = self.arm.pose()
        length = linear_path_length_mm(T_start, T_goal)
        arc = trapezoid_arc_mm(length, speed_mm_s, accel_mm_s2, self._dt)
        if arc.size == 0 and hold_force is None:
            return
        frac = arc / length if length > 0 else arc
        p0 = T_start[:3, 3]
        positions = p0 + frac[:, None] * (T_goal[:3, 3] - p0)
        if arc.size:
            positions[-1] = T_goal[:3, 3]
        rv = rotvec_from_matrix(T_start[:3, :3].T @ T_goal[:3, :3])
        rotates = float(np.linalg.norm(rv)) > 1e-12
        speeds = np.diff(arc, prepend=0.0) / self._dt
        R0 = T_start[:3, :3]
        z_corr = 0.0
        rate = 0.0
        n_win = self.arm.params.admittance_period_ticks
        self._hold_sum, self._hold_n = 0.0, 0
        T = np.eye(4)
        T[:3, :3] = R0
        for k in range(arc.size):
            if self._stop_event.is_set():
                break
            if rotates:
                T[:3, :3] = R0 @ matrix_from_rotvec(frac[k] * rv) if k < arc.size - 1 else T_goal[:3, :3]
            if hold_force is not None:
                z_corr, rate, _ = self._admittance(hold_force, z_corr, rate, n_win)
            T[:3, 3] = positions[k]
            T[2, 3] += z_corr
            self._tick(T, float(speeds[k]))
        if hold_force is not None and not self._stop_event.is_set():
            # as a force-mode move ends: keep correcting at the goal until a whole window's
            # mean force lies within half the band (at most HOLD_SETTLE_S)
            z_goal = float(T_goal[2, 3])
            T[:3, :] = T_goal[:3, :]
            for _ in range(round(HOLD_SETTLE_S / self._dt)):
                z_corr, rate, err = self._admittance(hold_force, z_corr, rate, n_win)
                T[2, 3] = z_goal + z_corr
                self._tick(T, abs(rate) / self._dt)
                if err is not None and abs(err) < 0.5 * hold_force.tolerance_n:
                    break
        self.arm.finish_move()

    def move_until_contact(
        self, direction: np.ndarray, speed_mm_s: float, force_threshold_n: float, max_travel_mm: float
    ) -> bool:
        """Move along ``direction`` until the force against the motion exceeds the threshold.

        The contact detector low-passes the zeroed force (``force_filter_s``) so sensor noise
        does not stop the arm in the air. Stops where the contact was detected (True), or at
        ``max_travel_mm`` without contact (False).
        """
        d = np.asarray(direction, dtype=float).reshape(3)
        norm = float(np.linalg.norm(d))
        if not (norm > 0 and math.isfinite(norm)):
            raise ValueError(f"direction must be a non-zero finite vector, got {direction}")
        if not (force_threshold_n > 0 and max_travel_mm > 0):
            raise ValueError("force_threshold_n and max_travel_mm must be positive")
        d = d / norm
        self._check_motion(speed_mm_s, self.arm.params.contact_accel_mm_s2, in_contact=True)
        self._begin()
        T = self.arm.pose()
        p0 = T[:3, 3].copy()
        arc = trapezoid_arc_mm(max_travel_mm, speed_mm_s, self.arm.params.contact_accel_mm_s2, self._dt)
        speeds = np.diff(arc, prepend=0.0) / self._dt
        against = -d
        found = False
        for k in range(arc.size):
            if self._stop_event.is_set():
                break
            T[:3, 3] = p0 + arc[k] * d
            self._tick(T, float(speeds[k]))
            f = self._filtered
            if f[0] * against[0] + f[1] * against[1] + f[2] * against[2] >= force_threshold_n:
                found = True
                break
        self.arm.finish_move()
        return found

    def contact_force_n(self) -> np.ndarray:
        """(3,) zeroed force on the probe, base frame (N); pressing down on the body reads +z."""
        self._catch_up()
        return self.arm._wrench[:3] - self._zero3

    def zero_force_sensor(self) -> None:
        """Take the mean raw reading over 20 ms (holding still) as the offset; do it off the body."""
        self._begin()
        n = 10
        acc = np.zeros(6)
        for _ in range(n):
            self._tick(self.arm.pose(), 0.0)
            acc += self.arm._wrench
        self._zero = acc / n
        self._zero3 = self._zero[:3]
        self._filtered = (self.arm._wrench[:3] - self._zero3).tolist()

    def force_sensor_state(self) -> dict[str, list[float]]:
        """The sensor's zero (the offset zero_force_sensor took) and its drift now, as a checkpoint keeps them.

        Both are (fx, fy, fz N; tx, ty, tz Nmm). A controller keeps its zero across a restarted
        program and the sensor's drift goes on, so a resumed run reads the zeroed force the run
        it resumes read.
        """
        self._catch_up()
        return {"zero": self._zero.tolist(), "drift": self.arm.sensor_drift().tolist()}

    def restore_force_sensor(self, state: dict[str, list[float]]) -> None:
        """Set the sensor's zero and drift from :meth:`force_sensor_state` (after the clock was put forward)."""
        self._catch_up()
        self.arm.set_sensor_drift(np.asarray(state["drift"], dtype=float))
        self._zero = np.asarray(state["zero"], dtype=float).reshape(6).copy()
        self._zero3 = self._zero[:3]
        self._filtered = (self.arm._wrench[:3] - self._zero3).tolist()

    def stop(self) -> None:
        """Hold position now: a move in flight (on another thread) ends at its next tick."""
        self._stop_event.set()
        self.arm.set_pose(self.arm.pose())

    def safety_status(self) -> SafetyStatus:
        ps = self.arm.protective_stop
        return SafetyStatus(normal=not ps, protective_stop=ps, detail=self.arm.protective_stop_detail)

    def unlock_protective_stop(self) -> bool:
        """Release a protective stop (the controller needs about half a second); True if the arm is normal."""
        if self.arm.protective_stop:
            self._idle(0.5)
            self.arm.unlock()
        return not self.arm.protective_stop

    def settle(self, seconds: float) -> None:
        """Hold still for ``seconds`` of mission time, ticking (watchdogs and cancel stay live)."""
        self._begin()
        T = self.arm.pose()
        for _ in range(max(0, round(seconds / self._dt))):
            self._tick(T, 0.0)

    sleep = settle

    def close(self) -> None:
        self.stop()

    # -- the tick ---------------------------------------------------------------------------
    def _tick(self, T: np.ndarray, speed_mm_s: float) -> None:
        arm = self.arm
        arm.set_pose(T)
        arm.advance(self._dt)
        self.clock.advance(self._dt)
        now = self.clock.now()
        self._last_t = now
        if self.fault_hook is not None:
            self.fault_hook(now)
        if speed_mm_s > self._contact_cap and arm._normal_n > self._in_contact_n and not arm.protective_stop:
            arm.trigger_protective_stop(
                f"protective stop: touched at {speed_mm_s:.0f} mm/s > safety cap {self._contact_cap:g} mm/s in contact"
            )
        f = arm._wrench[:3] - self._zero3
        f0, f1, f2 = f.tolist()
        a = self._alpha
        g = self._filtered
        g[0] += a * (f0 - g[0])
        g[1] += a * (f1 - g[1])
        g[2] += a * (f2 - g[2])
        self._force_norm = fn = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if self.watchdogs is not None:
            self.watchdogs.tick(RobotTick(now, arm._cmd[:3, 3].copy(), f, speed_mm_s, fn > self._in_contact_n))
        self.scope.check()
        if arm.protective_stop:
            raise ProtectiveStop(arm.protective_stop_detail)

    def _admittance(self, hold: ForceHold, z_corr: float, rate: float, n_win: int) -> tuple[float, float, float | None]:
        """One tick of the force hold: the new z correction, its per-tick rate, and the window's
        mean force error when a window just closed (else None)."""
        self._hold_sum += self._force_norm
        self._hold_n += 1
        err = None
        if self._hold_n >= n_win:
            err = hold.target_n - self._hold_sum / self._hold_n
            self._hold_sum, self._hold_n = 0.0, 0
            step = -hold.gain_mm_per_n * err if abs(err) > 0.25 * hold.tolerance_n else 0.0
            # the correction is a motion in contact: never faster than the safety cap
            cap = self._contact_cap * self._dt
            rate = min(cap, max(-cap, step / n_win))
        z_corr = min(hold.max_correction_mm, max(-hold.max_correction_mm, z_corr + rate))
        return z_corr, rate, err

    def _begin(self) -> None:
        """Start of a motion: fail fast on cancellation or a standing protective stop."""
        self._catch_up()
        self._stop_event.clear()
        self.scope.check()
        if self.arm.protective_stop:
            raise ProtectiveStop(self.arm.protective_stop_detail)

    def _catch_up(self) -> None:
        """Let the arm's sensor drift over mission time that passed outside robot calls."""
        now = self.clock.now()
        gap = now - self._last_t
        if gap > 0:
            self.arm.advance(gap)
            self._last_t = now

    def _idle(self, seconds: float) -> None:
        """Time passing with the arm stopped (no watchdog ticks: nothing moves)."""
        self.clock.advance(seconds)
        self._catch_up()

    def _touching(self) -> bool:
        """The probe touches the body or the table now (the twin's true contact force)."""
        return self.arm.contact_force_n() > self._in_contact_n

    def _check_motion(self, speed_mm_s: float, accel_mm_s2: float, in_contact: bool = False) -> None:
        p = self.arm.params
        top = min(p.max_speed_mm_s, self.caps.max_free_speed_mm_s)
        if not (0 < speed_mm_s <= top):
            raise ValueError(f"speed {speed_mm_s} mm/s outside (0, {top:g}]")
        if in_contact and speed_mm_s > self._contact_cap:
            raise ValueError(f"speed {speed_mm_s} mm/s in contact exceeds the safety cap {self._contact_cap:g} mm/s")
        if not (0 < accel_mm_s2 <= p.max_accel_mm_s2):
            raise ValueError(f"acceleration {accel_mm_s2} mm/s^2 outside (0, {p.max_accel_mm_s2}]")


