"""RGB-D frames of the end-effector camera (a RealSense D405 stand-in) by ray casting.

Each pixel's ray is cast against the body's heightfield (a 0.5 mm table of the phantom's
top surface, marched coarsely and refined by bisection) and the table plane. Colour is the
orange-brown phantom on a grey table with Lambert shading, a session's lighting and slow
drift; depth has stereo noise growing with the square of the distance, dropouts, invalid
pixels at depth edges and the D405's invalid band on the left.

Camera optical frame: z forward, x right, y down; depth is z in mm, 0 where invalid.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.ndimage import binary_dilation, gaussian_filter

from liverfsm.drivers.base import CameraIntrinsics, RgbdFrame
from liverfsm.drivers.sim.phantom import Phantom
from liverfsm.geometry import invert


class CameraRenderParams(BaseModel):
    """Intrinsics, appearance and depth noise; the profile table (drivers/sim/profiles.py) sets them per profile."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    width: int = Field(424, gt=8)
    height: int = Field(240, gt=8)
    fx: float = Field(211.6, gt=0)
    fy: float = Field(211.6, gt=0)
    cx: float = Field(211.9)
    cy: float = Field(119.6)
    body_rgb: tuple[int, int, int] = (99, 55, 34)
    table_rgb: tuple[int, int, int] = (128, 128, 131)
    background_rgb: tuple[int, int, int] = (40, 40, 42)
    ambient: float = Field(0.55, ge=0, le=1)
    light_dir: tuple[float, float, float] = (0.3, -0.2, 1.0)  # toward the light, phantom frame
    brightness_jitter: float = Field(0.0, ge=0, description="per-session brightness variation (std)")
    tint_jitter: float = Field(0.0, ge=0, description="per-session colour variation (std, relative)")
    flicker: float = Field(0.0, ge=0, description="slow brightness drift amplitude over time")
    rgb_noise: float = Field(0.0, ge=0, description="per-pixel colour noise (std, 0-255 units)")
    texture: float = Field(0.0, ge=0, description="blotchy surface colour variation (relative)")
    baseline_mm: float = Field(18.0, gt=0, description="stereo baseline (D405: 18 mm)")
    disparity_noise_px: float = Field(0.0, ge=0, description="subpixel disparity noise (std)")
    depth_min_mm: float = Field(70.0, ge=0)
    depth_max_mm: float = Field(600.0, gt=0)
    dropout: float = Field(0.0, ge=0, le=1, description="fraction of random invalid depth pixels")
    edge_jump_mm: float = Field(8.0, gt=0, description="depth step that invalidates both sides")
    left_band: bool = Field(True, description="the stereo pair's invalid band on the left edge")

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)


def deproject(intrinsics: CameraIntrinsics, u: float, v: float, depth_mm: float) -> np.ndarray:
    """Pixel (u, v) at depth z (mm) -> (3,) point in the camera optical frame (as rs2_deproject)."""
    return np.array(
        [(u - intrinsics.cx) / intrinsics.fx * depth_mm, (v - intrinsics.cy) / intrinsics.fy * depth_mm, depth_mm]
    )


def project(intrinsics: CameraIntrinsics, point_mm: np.ndarray) -> np.ndarray:
    """(3,) camera-frame point -> (u, v) pixel."""
    x, y, z = np.asarray(point_mm, dtype=float)
    return np.array([intrinsics.fx * x / z + intrinsics.cx, intrinsics.fy * y / z + intrinsics.cy])


_HF_MM = 0.5  # heightfield table resolution


class CameraRenderer:
    """Renders the phantom on its table from any camera pose; ``seed`` fixes the session's look."""

    def __init__(self, phantom: Phantom, params: CameraRenderParams, seed: int) -> None:
        self.phantom = phantom
        self.params = params
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 3141])
        self._bright = float(1.0 + rng.normal(0, params.brightness_jitter)) if params.brightness_jitter else 1.0
        self._tint = (1.0 + rng.normal(0, params.tint_jitter, size=3)) if params.tint_jitter else np.ones(3)
        spec = phantom.spec
        self._x0, self._y0 = -spec.length_mm / 2 - 1.0, -spec.width_mm / 2 - 1.0
        xs = self._x0 + _HF_MM * np.arange(int((spec.length_mm + 2) / _HF_MM) + 1)
        ys = self._y0 + _HF_MM * np.arange(int((spec.width_mm + 2) / _HF_MM) + 1)
        h = phantom.surface_z_mm(xs[:, None], ys[None, :])
        self._hf = np.nan_to_num(h, nan=-1.0).astype(np.float32)
        self._hmax = float(np.nanmax(h))
        gx, gy = np.gradient(np.where(np.isnan(h), 0.0, h), _HF_MM)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        self._normals = n / np.linalg.norm(n, axis=-1, keepdims=True)
        tex = 1.0 + params.texture * _smooth_noise(rng, self._hf.shape, 12.0)
        light = np.asarray(params.light_dir, float)
        light = light / np.linalg.norm(light)
        amb = params.ambient
        self._body_shade = ((amb + (1 - amb) * np.clip(self._normals @ light, 0, 1)) * tex).astype(np.float32)
        self._wall_shade = np.array(
            [amb + (1 - amb) * max(-light[0], 0.0), amb + (1 - amb) * max(light[0], 0.0)], np.float32
        )
        table_shade = amb + (1 - amb) * max(light[2], 0.0)
        self._table_tex = (table_shade * (1.0 + 0.3 * params.texture * _smooth_noise(rng, (256, 256), 6.0))).astype(
            np.float32
        )
        self._flicker_phase = float(rng.uniform(0, 2 * np.pi))
        u, v = np.meshgrid(np.arange(params.width), np.arange(params.height))
        self._rays = np.stack([(u - params.cx) / params.fx, (v - params.cy) / params.fy, np.ones_like(u, float)], -1)
        self._u = u
        self._body_col = (np.asarray(params.body_rgb, float) * self._tint).astype(np.float32)
        self._table_col = np.asarray(params.table_rgb, np.float32)
        r2 = ((u - params.cx) / params.width) ** 2 + ((v - params.cy) / params.width) ** 2
        self._vignette = (1.0 - 0.35 * r2).astype(np.float32).reshape(-1)

    def _height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i = ((x - np.float32(self._x0)) * np.float32(1.0 / _HF_MM) + np.float32(0.5)).astype(np.int32)
        j = ((y - np.float32(self._y0)) * np.float32(1.0 / _HF_MM) + np.float32(0.5)).astype(np.int32)
        nx, ny = self._hf.shape
        ok = (i.view(np.uint32) < nx) & (j.view(np.uint32) < ny)
        flat = i * ny + j
        flat[~ok] = 0
        h = self._hf.reshape(-1)[flat]
        h[~ok] = -1.0
        return h

    def render(
        self, T_base_from_camera: np.ndarray, T_base_from_phantom: np.ndarray, t_s: float = 0.0, show_body: bool = True
    ) -> RgbdFrame:
        """Colour and aligned depth from the camera at ``T_base_from_camera``."""
        p = self.params
        T_pc = invert(np.asarray(T_base_from_phantom, float)) @ np.asarray(T_base_from_camera, float)
        R, o = T_pc[:3, :3], T_pc[:3, 3]
        d = self._rays.reshape(-1, 3) @ R.T  # per unit camera depth, phantom frame
        n_pix = d.shape[0]
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_table = np.where(dz < -1e-9, -o[2] / dz, np.inf)
        t_hit = t_table.copy()
        body_hit = np.zeros(n_pix, bool)
        if show_body:
            self._hit_body(o, d, t_table, t_hit, body_hit)
        valid = np.isfinite(t_hit)
        pts = o + np.where(valid, t_hit, 0.0)[:, None] * d
        rgb = self._shade(pts, d, body_hit, valid, t_s)
        depth = np.where(valid, t_hit, 0.0).reshape(p.height, p.width)
        depth = self._depth_noise(depth, t_s, T_base_from_camera)
        return RgbdFrame(
            rgb=rgb.reshape(p.height, p.width, 3),
            depth_mm=depth.astype(np.float32),
            intrinsics=p.intrinsics(),
            t_s=float(t_s),
            T_base_from_camera=np.asarray(T_base_from_camera, float).copy(),
        )

    def _hit_body(self, o: np.ndarray, d: np.ndarray, t_table: np.ndarray, t_hit: np.ndarray, body_hit: np.ndarray) -> None:
        """Rays that hit the body before the table: their distances into ``t_hit``, ``body_hit`` set.

        March from the top of the body's slab to the table; refine the first crossing by bisection.
        """
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = np.where(dz < -1e-9, (self._hmax + 1.0 - o[2]) / dz, 0.0)
        t0 = np.maximum(t_top, 1e-3)
        t1 = np.where(np.isfinite(t_table), t_table, t0 + 2000.0)
        cand = np.flatnonzero(t1 > t0)
        # rays whose slab segment stays off the footprint cannot hit the body
        a_pts = o + t0[cand, None] * d[cand]
        b_pts = o + t1[cand, None] * d[cand]
        lo = np.minimum(a_pts, b_pts)
        hi = np.maximum(a_pts, b_pts)
        half_l, half_w = self.phantom.spec.length_mm / 2, self.phantom.spec.width_mm / 2
        keep = (hi[:, 0] > -half_l) & (lo[:, 0] < half_l) & (hi[:, 1] > -half_w) & (lo[:, 1] < half_w)
        cand = cand[keep]
        ta, tb = t0[cand].astype(np.float32), t1[cand].astype(np.float32)
        ox, oy, oz = (np.float32(v) for v in o)
        dx, dy, dzc = (d[cand, k].astype(np.float32) for k in range(3))
        steps = 10
        span = (tb - ta) / np.float32(steps)
        found = np.zeros(len(cand), bool)
        k_hit = np.full(len(cand), steps, np.int32)
        for k in range(1, steps + 1):
            t = ta + span * np.float32(k)
            below = (oz + t * dzc) <= self._height(ox + t * dx, oy + t * dy)
            new_hit = below & ~found
            k_hit[new_hit] = k
            found |= below
        idx = np.flatnonzero(found)
        hi_t = ta[idx] + span[idx] * k_hit[idx]
        lo_t = hi_t - span[idx]
        dx, dy, dzc = dx[idx], dy[idx], dzc[idx]
        for _ in range(7):
            mid = np.float32(0.5) * (lo_t + hi_t)
            below = (oz + mid * dzc) <= self._height(ox + mid * dx, oy + mid * dy)
            hi_t = np.where(below, mid, hi_t)
            lo_t = np.where(below, lo_t, mid)
        sel = cand[idx]
        t_body = hi_t
        closer = t_body < t_hit[sel]
        t_hit[sel[closer]] = t_body[closer]
        body_hit[sel[closer]] = True

    def _shade(self, pts: np.ndarray, d: np.ndarray, body: np.ndarray, valid: np.ndarray, t_s: float) -> np.ndarray:
        """Lambert-shaded colour from precomputed per-session maps; cheap per frame."""
        p = self.params
        col = np.empty((len(pts), 3), np.float32)
        col[:] = np.asarray(p.background_rgb, np.float32)
        tbl = np.flatnonzero(valid & ~body)
        ti = (pts[tbl, 0] * 0.5).astype(np.int64) % 256
        tj = (pts[tbl, 1] * 0.5).astype(np.int64) % 256
        col[tbl] = self._table_col * self._table_tex[ti, tj][:, None]
        bi = np.flatnonzero(body)
        i = np.clip(np.rint((pts[bi, 0] - self._x0) / _HF_MM).astype(np.int64), 0, self._hf.shape[0] - 1)
        j = np.clip(np.rint((pts[bi, 1] - self._y0) / _HF_MM).astype(np.int64), 0, self._hf.shape[1] - 1)
        shade = self._body_shade[i, j]
        wall = np.abs(pts[bi, 2] - self._hf[i, j]) > 1.0  # hits on the body's vertical end walls
        shade[wall] = self._wall_shade[(pts[bi[wall], 0] > 0).astype(np.int64)]
        col[bi] = self._body_col * shade[:, None]
        bright = self._bright * (1.0 + p.flicker * np.sin(2 * np.pi * t_s / 7.0 + self._flicker_phase))
        col *= (self._vignette * np.float32(bright))[:, None]
        if p.rgb_noise > 0:
            rng = np.random.default_rng([self.seed, int(t_s * 1000) & 0xFFFFFFFF])
            col += rng.standard_normal(col.shape, dtype=np.float32) * np.float32(p.rgb_noise)
        return np.clip(col, 0, 255).astype(np.uint8)

    def _depth_noise(self, depth: np.ndarray, t_s: float, T: np.ndarray) -> np.ndarray:
        p = self.params
        out = depth.copy()
        valid = out > 0
        rng = np.random.default_rng([self.seed, 77, int(t_s * 1000) & 0xFFFFFFFF])
        if p.disparity_noise_px > 0:
            sigma = out**2 * p.disparity_noise_px / (p.fx * p.baseline_mm)
            out = out + rng.standard_normal(out.shape) * sigma
        invalid = ~valid | (out < p.depth_min_mm) | (out > p.depth_max_mm)
        gy, gx = np.abs(np.diff(depth, axis=0, append=depth[-1:])), np.abs(np.diff(depth, axis=1, append=depth[:, -1:]))
        invalid |= binary_dilation((gx > p.edge_jump_mm) | (gy > p.edge_jump_mm))
        if p.left_band:
            with np.errstate(divide="ignore"):
                band = p.fx * p.baseline_mm / np.where(depth > 0, depth, np.inf)
            invalid |= self._u < band
        if p.dropout > 0:
            invalid |= rng.random(out.shape) < p.dropout
        out[invalid] = 0.0
        return out


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    n = gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return n / (n.std() + 1e-12)
