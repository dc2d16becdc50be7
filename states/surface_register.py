"""SurfaceRegister: map CT to the robot base from the body's surface alone, no vessels.

The other approach the paper's related work names (Hennersperger 2016, Graumann 2016): the
RGB-D camera sees the patient's skin, and the skin extracted from the CT (an HU threshold) is
registered to it rigidly. Here the probe lifts off over the body's crown, the camera captures the body from the
camera pose, the body pixels (the orange-brown region, as Contact finds them) are deprojected
to a point cloud in the base frame, and a trimmed point-to-plane ICP from several yaw starts
aligns it with the CT's anterior skin. The probe then touches down where it was, so the
states after it (SliceMatch, Image) start as after Register.

It writes the same keys as Register (``T_base_from_ct``, ``registration``) and the same
summary section, with the HV overlap of H_US under the surface mapping for comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import SimpleITK as sitk
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.drivers.safety import MAX_FREE_SPEED_MM_S
from liverfsm.geometry import apply, centroid_mm, invert, make_T, matrix_from_rotvec, probe_down_pose, rot_z
from liverfsm.plugin import State, StateParams
from liverfsm.states.body_surface import DEFAULT_CELL_MM, SkinParams, body_points_mm, ct_skin_surface, skin_points_ct
from liverfsm.states.contact import HSV, body_mask
from liverfsm.states.motion import BodyMoves, ContactLost, MotionParams
from liverfsm.states.register import SUPINE_FEET_PLUS_X, registration_report
from liverfsm.vision.metrics import OverlapMetrics, overlap_metrics
from liverfsm.vision.register import resample_crop
from liverfsm.vision.volume import hv_volume_from_labels


class SurfaceFitParams(BaseModel):
    """How body-surface points are fitted to the CT's skin (SurfaceRegister, and HVSearch's CT-informed start)."""

    model_config = ConfigDict(extra="forbid")

    skin_hu: float = Field(-400.0, ge=-1000, le=500, description="CT voxels above this HU are body")
    max_points: int = Field(2500, ge=100, le=100000, description="camera points used by the ICP")
    ct_step_mm: float = Field(1.6, gt=0, le=10, description="spacing of the CT skin points")
    yaw_starts_deg: list[float] = Field([-10.0, -5.0, 0.0, 5.0, 10.0], description="ICP starts about base z")
    coarse_iterations: int = Field(8, ge=1, le=100, description="ICP steps from every yaw start")
    iterations: int = Field(40, ge=1, le=500, description="ICP steps from the best start")
    trim: float = Field(0.85, gt=0.1, le=1.0, description="fraction of closest pairs kept per iteration")
    fit_tolerance_mm: float = Field(3.0, gt=0, le=20, description="a camera point 'fits' within this of the CT skin (depth noise ~1-2 mm)")
    min_quality: float = Field(0.5, ge=0, le=1, description="fraction of camera points that fit below which the fit is poor")
    R_base_from_ct: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] = Field(
        SUPINE_FEET_PLUS_X, description="nominal CT orientation on the table (rows of the 3x3 rotation)"
    )


class SurfaceRegisterParams(SurfaceFitParams, StateParams):
    camera_position_mm: tuple[float, float, float] = Field((430.0, 0.0, 500.0), description="probe-tip position for the camera view, base frame")
    speed_mm_s: float = Field(30.0, gt=0, le=MAX_FREE_SPEED_MM_S, description="free-space speed to and from the camera pose")
    accel_mm_s2: float = Field(100.0, gt=0, le=1500)
    hsv_low: HSV = Field((0, 80, 30), description="lowest body colour, OpenCV HSV (hue 0-179)")
    hsv_high: HSV = Field((25, 255, 255), description="highest body colour, OpenCV HSV (hue 0-179)")
    surface_cell_mm: float = Field(DEFAULT_CELL_MM, gt=0.5, le=50, description="cell of the CT skin map for the moves after it")
    motion: MotionParams = Field(default_factory=MotionParams, description="off the body over its crown, and back to where it was")


class SurfaceRegistration(BaseModel):
    T_base_from_ct: list[list[float]]
    rms_mm: float = Field(description="trimmed point-to-plane RMS after ICP")
    quality: float = Field(description="fraction of camera body points within fit_tolerance_mm of the CT skin")
    camera_points: int
    skin_points: int
    start_yaw_deg: float
    iterations: int
    wall_time_s: float
    before: OverlapMetrics = Field(description="HV overlap of H_US under the ICP's start (centroids + prior)")
    after: OverlapMetrics = Field(description="HV overlap of H_US under the surface mapping")
    method: str = "surface"

    def T(self) -> np.ndarray:
        return np.asarray(self.T_base_from_ct, dtype=float)


def normals(points: np.ndarray, tree: cKDTree, k: int = 12) -> np.ndarray:
    """Unit normals by PCA of each point's neighbours."""
    _, idx = tree.query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def icp_point_to_plane(
    src: np.ndarray, dst: np.ndarray, dst_normals: np.ndarray, tree: cKDTree, T0: np.ndarray, iterations: int, trim: float,
    point_weight: float = 0.2,
) -> tuple[np.ndarray, float]:
    """T (src -> dst frame) minimising trimmed point-to-plane distances; (T, RMS mm).

    A weak point-to-point term keeps the directions along a smooth body's surface defined
    (point-to-plane alone lets the cloud slide over a dome).
    """
    T = T0.copy()
    rms = float("inf")
    for _ in range(iterations):
        x = apply(T, src)
        d, idx = tree.query(x)
        keep = d <= np.quantile(d, trim)
        x, q, n = x[keep], dst[idx[keep]], dst_normals[idx[keep]]
        c = x.mean(axis=0)
        xc = x - c
        r_plane = np.einsum("ij,ij->i", x - q, n)
        J_plane = np.hstack([np.cross(xc, n), n])
        skew = np.zeros((len(x), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -xc[:, 2], xc[:, 1], -xc[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = xc[:, 2], -xc[:, 1], xc[:, 0]
        J_point = point_weight * np.concatenate([-skew, np.broadcast_to(np.eye(3), skew.shape)], axis=2).reshape(-1, 6)
        r_point = point_weight * (x - q).reshape(-1)
        J = np.vstack([J_plane, J_point])
        r = np.concatenate([r_plane, r_point])
        step = np.linalg.solve(J.T @ J + 1e-9 * np.eye(6), -J.T @ r)
        R = matrix_from_rotvec(step[:3])
        T = make_T(R, c + step[3:] - R @ c) @ T
        rms = float(np.sqrt(np.mean(r_plane**2)))
        if np.linalg.norm(step[:3]) < 1e-6 and np.linalg.norm(step[3:]) < 1e-4:
            break
    return T, rms


@dataclass(frozen=True)
class SurfaceFit:
    """A rigid fit of body-surface points (base frame) to the CT's anterior skin."""

    T_ct_from_base: np.ndarray
    T_start: np.ndarray = field(repr=False)  # the yaw-0 start (centroids + prior), for the "before" overlap
    rms_mm: float
    quality: float  # fraction of the points within fit_tolerance_mm of the skin
    start_yaw_deg: float
    camera_points: int
    skin_points: int


def fit_surface(cloud: np.ndarray, ct: sitk.Image, p: "SurfaceFitParams", check: Callable[[], None] = lambda: None) -> SurfaceFit:
    """Trimmed point-to-plane ICP of ``cloud`` to the CT skin: a few steps from every yaw start, then the best to convergence."""
    skin = skin_points_ct(ct, p.skin_hu, p.ct_step_mm)
    tree = cKDTree(skin)
    skin_n = normals(skin, tree)
    if len(cloud) > p.max_points:
        cloud = cloud[np.random.default_rng(0).choice(len(cloud), p.max_points, replace=False)]
    R_prior_ct_from_base = np.asarray(p.R_base_from_ct, dtype=float).T
    best: tuple[float, np.ndarray, float] | None = None
    T_first = None
    for yaw in p.yaw_starts_deg:
        R = R_prior_ct_from_base @ rot_z(np.radians(yaw))
        T0 = make_T(R, skin.mean(axis=0) - R @ cloud.mean(axis=0))
        if yaw == 0.0 or T_first is None:
            T_first = T0
        check()
        T, rms = icp_point_to_plane(cloud, skin, skin_n, tree, T0, p.coarse_iterations, p.trim)
        if best is None or rms < best[0]:
            best = (rms, T, yaw)
    assert best is not None and T_first is not None
    T_ct_from_base, rms = icp_point_to_plane(cloud, skin, skin_n, tree, best[1], p.iterations, p.trim)
    d, _ = tree.query(apply(T_ct_from_base, cloud))
    return SurfaceFit(T_ct_from_base, T_first, rms, float(np.mean(d <= p.fit_tolerance_mm)), best[2], len(cloud), len(skin))



def hv_overlap(h_us: sitk.Image, hv_ct: sitk.Image, T_base_from_ct: np.ndarray) -> OverlapMetrics:
    """H_US mapped into the CT (150^3 at 1 mm around the CT HV centroid) against the CT HV."""
    ct_c = resample_crop(sitk.Cast(hv_ct > 0, sitk.sitkUInt8), centroid_mm(hv_ct), 1.0, 150)
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(tuple(float(v) for v in T_base_from_ct[:3, :3].ravel()))
    tx.SetTranslation(tuple(float(v) for v in T_base_from_ct[:3, 3]))
    moved = sitk.Resample(sitk.Cast(h_us > 0, sitk.sitkUInt8), ct_c, tx, sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    return overlap_metrics(sitk.GetArrayViewFromImage(moved) > 0, sitk.GetArrayViewFromImage(ct_c) > 0)


class SurfaceRegister(State[SurfaceRegisterParams]):
    """Camera point cloud of the body, ICP to the CT skin: T_base_from_ct without vessels."""

    requires = ("rig",)
    outcomes = ("done", "poor_fit")
    reads = ("ct", "h_us", "hv_label", "body_surface")
    writes = ("T_base_from_ct", "registration", "ct_skin")
    description = "register the RGB-D body surface to the CT skin (ICP): T_base_from_ct, no vessels"

    def run(self, ctx: Context) -> str:
        p: SurfaceRegisterParams = self.params
        rig = ctx.require(Rig)
        robot = rig.robot
        fast = (p.speed_mm_s, p.accel_mm_s2)
        back = robot.tcp_pose()[:3, 3].copy()
        moves = BodyMoves(ctx, p.motion)
        moves.clear_body()
        robot.move_linear(probe_down_pose(np.asarray(p.camera_position_mm, dtype=float)), *fast)
        frame = rig.camera.capture()
        try:
            moves.to(back[0], back[1])
        except ContactLost as exc:
            raise RuntimeError(f"could not touch down again after the camera view: {exc}") from None
        ctx.check()
        t0 = time.perf_counter()
        cloud = self._cloud(frame, p)
        if len(cloud) < 100:
            ctx.log(f"only {len(cloud)} body points in the camera view", level="WARN")
            return "poor_fit"
        fit = fit_surface(cloud, ctx.get("ct"), p, check=ctx.check)
        T_base_from_ct = invert(fit.T_ct_from_base)
        h_us = ctx.get("h_us")
        hv_ct = hv_volume_from_labels(ctx.get("hv_label"))
        result = SurfaceRegistration(
            T_base_from_ct=T_base_from_ct.tolist(),
            rms_mm=fit.rms_mm,
            quality=fit.quality,
            camera_points=fit.camera_points,
            skin_points=fit.skin_points,
            start_yaw_deg=fit.start_yaw_deg,
            iterations=p.iterations,
            wall_time_s=time.perf_counter() - t0,
            before=hv_overlap(h_us, hv_ct, invert(fit.T_start)),
            after=hv_overlap(h_us, hv_ct, T_base_from_ct),
        )
        ctx.set("registration", result)
        ctx.log(f"surface registration: RMS {fit.rms_mm:.2f} mm, quality {fit.quality:.2f}, HV Dice {result.before.dice:.2f} -> {result.after.dice:.2f}")
        ctx.report("registration", registration_report(ctx, result, "surface", rms_mm=result.rms_mm))
        if fit.quality < p.min_quality:
            return "poor_fit"
        ctx.set("T_base_from_ct", T_base_from_ct)
        ctx.set("ct_skin", ct_skin_surface(ctx.get("ct"), T_base_from_ct, SkinParams(hu=p.skin_hu, step_mm=p.ct_step_mm), p.surface_cell_mm))
        return "done"

    @staticmethod
    def _cloud(frame, p: SurfaceRegisterParams) -> np.ndarray:  # noqa: ANN001 - an RgbdFrame
        """Base-frame points of the body pixels with valid depth."""
        return body_points_mm(frame, body_mask(frame.rgb, p.hsv_low, p.hsv_high))
