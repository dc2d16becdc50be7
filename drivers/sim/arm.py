"""The digital twin's arm: TCP-level contact physics with no clock of its own (:class:`SimArm`).

A commanded TCP pose, the true probe tip behind it (tool-calibration error and
repeatability), a contact force from the body's surface and a nonlinear tissue stiffness, a
very stiff table, and a force/torque sensor with bias, drift and noise. Whoever owns time
drives it: :class:`~liverfsm.drivers.sim.robot.SimRobot` on the sim's virtual clock, the
fake UR controller in real time.

Force convention (everywhere in this module): forces are those the environment exerts ON the
probe, in the base frame. Pressing down on the body therefore reads a positive z force.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from liverfsm.drivers.safety import MAX_FREE_SPEED_MM_S
from liverfsm.drivers.sim.deformation import DragParams, steady_drag_mm
from liverfsm.drivers.sim.motion import SlipDetector
from liverfsm.geometry import invert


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
