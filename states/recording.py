"""What the liver states record to rerun, where it goes, and the layout a reviewer opens.

The point of a recording is to put the ultrasound image where it was in the body: each US
frame is logged under the probe pose it was captured at, on a metric image plane (a pinhole
whose image plane is the probe's y-z plane at the pixel spacing), beside the CT's hepatic
veins before and after registration and the targets. Everything is in the robot base frame,
millimetres. Time lines: ``mission_time`` (mission clock, virtual on the sim), ``step``
(events.jsonl sequence) and ``frame`` (one per US or camera frame logged).

Entity layout::

    world                           AnnotationContext: the target classes (CT target, g_hat, r, sim truth)
    world/robot/tcp                 Transform3D, TCP position at 50 Hz from the control ticks (a point marks it)
    world/robot/trajectory          LineStrips3D, the TCP path so far (points >= 1 mm apart)
    world/probe                     Transform3D, T_base_from_probe: its translation at 50 Hz from the ticks
                                    (the probe tip is the TCP), the whole pose per US frame
    world/probe/us                  Transform3D + Pinhole: the metric image plane in the probe frame (from the first frame on;
                                    before it, from t = 0, a pinhole that draws nothing: the 2D entities under it have one)
    world/probe/us/image            EncodedImage (JPEG), every US frame a state reads
    world/probe/us/mask             SegmentationImage, its HV mask (cleared for frames no state segments)
    world/camera                    Transform3D + Pinhole of the RGB-D camera at capture (a pinhole that draws nothing from t = 0 on)
    world/camera/rgb                EncodedImage (JPEG)
    world/camera/depth              DepthImage (uint16 mm)
    world/camera/body_mask          SegmentationImage, the body region
    world/camera/contact_px         Points2D, the body centroid in the image
    world/contact/body_point        Points3D, the centroid deprojected (base frame)
    world/contact/p0                Points3D, probe tip at the target force
    world/h_us                      Points3D, H_US vessel voxels (decimated)
    world/registration/before       Transform3D, T_base_from_ct from the centroids and orientation prior only
    world/registration/before/hv    Points3D, the CT HV annotation (CT mm) under it
    world/ct                        Transform3D, T_base_from_ct after registration
    world/ct/hv                     Points3D, the CT HV annotation (CT mm, decimated)
    world/ct/targets                Points3D, the targets in CT mm (class CT target; they coincide with g_hat)
    world/targets/g_hat             Points3D, registration's target estimates (base, class g_hat)
    world/targets/estimate          Points3D, slice-matched estimates r (base, class r, labelled t0..)
    world/targets/truth             Points3D, the sim's true target positions (class sim truth)
    world/review/focus              Points3D, two transparent corners of the region the 3D eye follows (body, then CT HV)
    plots/force/contact             Scalars, |F| in N: the peak of each 20 ms window, so no spike is decimated away
    plots/force/limit               Scalars, the force watchdog's limit
    plots/hv_search/area            Scalars, HV area per waypoint (px)
    plots/hv_search/epsilon_0       Scalars, the area that counts as found
    plots/centralize/offset_px      Scalars, branching point offset from the image centre
    plots/centralize/tolerance_px   Scalars, +tolerance (and .../tolerance_neg_px the -tolerance)
    plots/slice_match/target_NN     LineStrips2D, score per candidate against offset/x in mm (y = -(score - SCORE_FLOOR) x SCORE_SCALE)
    plots/slice_match/target_NN/chosen  Points2D, the offset the state applied
    plots/slice_match/axes          LineStrips2D (+ axes/ticks Points2D), the score floor/1 lines and their labels
    registration/metrics            TextDocument, before/after overlap, quality, TRE and probe-frame error on the sim
    legend                          TextDocument, what each colour in the 3D scene means
    mission/graph                   GraphNodes (current state highlighted, per state entry) + GraphEdges
    mission/state, mission/log      the engine's current state and text log with levels

States call :func:`liver_recording` once and then its methods; without recording every call
is a cheap no-op.
"""

from __future__ import annotations

import math
import threading
from typing import Any, Sequence

import cv2
import numpy as np
import rerun as rr
import SimpleITK as sitk
from pydantic import BaseModel

from liverfsm.context import Context
from liverfsm.drivers.base import RgbdFrame, Rig, RobotTick, UsFrame
from liverfsm.geometry import T_probe_from_image, apply
from liverfsm.record import RunRecorder
from liverfsm.states.recording_layout import (
    CAMERA, CT_HV_BEFORE_COLOR, CT_HV_COLOR, FOCUS, FORCE_COLOR, H_US_COLOR, LIMIT_COLOR, PATH_COLOR, TARGET_CLASSES, TARGET_KINDS, TCP_COLOR, US,
    body_region, focus_points, legend_markdown, liver_blueprint, placeholder_pinhole, series_color,
)
from liverfsm.watchdog import Monitor, Trip

JPEG_QUALITY = 85
TELEMETRY_HZ = 50.0
FLUSH_S = 1.0
TRAJECTORY_STEP_MM = 1.0
TRAJECTORY_EVERY_S = 5.0  # the whole path is re-sent: not every flush
MAX_POINTS = 20000
US_PLANE_OFFSET_MM = 5.0  # pinhole apex this far off the image plane: a thin frame around the image
US_FRAME_COLOR = (220, 220, 220)
SCORE_SCALE = 40.0  # slice-match plot: plot units per unit of score (the offsets span about 20 mm)
SCORE_FLOOR = 0.5  # ... and the score on its x axis line (the matches score 0.5 to 1; lower ones are drawn below it)

HV_CLASS = rr.AnnotationInfo(id=1, label="hepatic vein", color=H_US_COLOR)
BODY_CLASS = rr.AnnotationInfo(id=1, label="body", color=(255, 140, 0))
BACKGROUND = rr.AnnotationInfo(id=0, label="background", color=(0, 0, 0, 0))


def T_probe_from_plane(shape: tuple[int, int], spacing_mm: tuple[float, float], offset_mm: float = US_PLANE_OFFSET_MM) -> np.ndarray:
    """The pinhole's frame for a US image: its image plane (z = offset) is the probe's y-z plane.

    With focal lengths offset/spacing and the principal point at 0, the pixel centre
    (col + 0.5, row + 0.5) lands where :func:`T_probe_from_image` puts pixel (col, row). The
    pinhole looks along -probe x from offset mm on the +x side (a proper rotation: no mirror).
    """
    cols = shape[1]
    T = np.eye(4)
    T[:3, :3] = [[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    T[0, 3] = offset_mm
    T[1, 3] = cols / 2.0 * spacing_mm[1]
    return T


def us_pinhole(shape: tuple[int, int], spacing_mm: tuple[float, float], offset_mm: float = US_PLANE_OFFSET_MM) -> rr.Pinhole:
    rows, cols = shape
    return rr.Pinhole(
        focal_length=[offset_mm / spacing_mm[1], offset_mm / spacing_mm[0]],
        principal_point=[0.0, 0.0],
        width=cols,
        height=rows,
        image_plane_distance=offset_mm,
        line_width=0.5,
        color=US_FRAME_COLOR,  # the plane's frame, light on the viewer's dark background
    )


def transform(T: np.ndarray) -> rr.Transform3D:
    T = np.asarray(T, dtype=float)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> rr.EncodedImage:
    """A JPEG EncodedImage of a grey or RGB uint8 image (about a tenth of the raw size)."""
    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img, dtype=np.uint8), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")


def decimate(points: np.ndarray, limit: int = MAX_POINTS) -> np.ndarray:
    """Every k-th point so that at most ``limit`` remain (deterministic)."""
    k = max(1, int(math.ceil(len(points) / limit)))
    return points[::k]


def mask_points_mm(image: sitk.Image, limit: int = MAX_POINTS) -> np.ndarray:
    """Physical positions (mm) of an image's non-zero voxels, decimated to ``limit``."""
    idx = np.argwhere(sitk.GetArrayViewFromImage(image) > 0)[:, ::-1].astype(float)  # (x, y, z) indices
    idx = decimate(idx, limit)
    direction = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    spacing = np.asarray(image.GetSpacing(), dtype=float)
    return np.asarray(image.GetOrigin(), dtype=float) + (idx * spacing) @ direction.T


class Telemetry(Monitor):
    """A monitor that never trips: it records the robot's ticks at ``rate_hz`` instead of 500 Hz.

    Per tick it keeps the force norm's peak (the same norm the force watchdog checks); each
    period it keeps one sample (TCP, peak) and every ``flush_s`` it sends them as columns. A
    tick over ``limit_n`` is kept and sent at once, so the tick that trips the force watchdog
    is in the recording even though the motion stops right after it.
    """

    def __init__(self, recorder: RunRecorder, limit_n: float | None, rate_hz: float = TELEMETRY_HZ, flush_s: float = FLUSH_S) -> None:
        super().__init__("telemetry", None)  # type: ignore[arg-type]
        self.recorder = recorder
        self.limit_n = limit_n
        self.period_s = 1.0 / rate_hz
        self.flush_s = flush_s
        self._lock = threading.Lock()
        self._t: list[float] = []
        self._tcp: list[list[float]] = []
        self._force: list[float] = []
        self._peak = 0.0
        self._next_t = -math.inf
        self._flushed_t = -math.inf
        self._path: list[list[float]] = []
        self._path_t = -math.inf
        self._path_sent = 0
        self._marked = False
        self.R_base_from_probe = np.eye(3)  # the latest US frame's probe orientation (set by LiverRecording.us_frame)

    def check(self, sample: Any) -> Trip | None:
        if type(sample) is not RobotTick:
            return None
        f0, f1, f2 = sample.force_n.tolist()
        norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        over = self.limit_n is not None and norm > self.limit_n
        with self._lock:
            if norm > self._peak:
                self._peak = norm
            t = sample.t_s
            if t < self._next_t - 1e-6 and not over:  # tolerance: tick times carry float drift
                return None
            self._t.append(t)
            self._tcp.append(sample.tcp_mm.tolist())
            self._force.append(self._peak)
            self._peak = 0.0
            self._next_t = t + self.period_s
            batch = self._take() if over or t - self._flushed_t >= self.flush_s else None
        if batch is not None:
            self._send(*batch)
        return None

    def flush(self, final: bool = True) -> None:
        """Send what is buffered now, the whole path included."""
        with self._lock:
            batch = self._take(final)
        if batch is not None:
            self._send(*batch)

    def _take(self, final: bool = False) -> tuple[list[float], np.ndarray, list[float], list[list[float]] | None] | None:
        """Empty the buffer (under the lock); the path too if it grew (every few seconds, or ``final``). Sent outside the lock."""
        if not self._t:
            return None
        t, tcp, force = self._t, np.asarray(self._tcp, dtype=float), self._force
        self._t, self._tcp, self._force = [], [], []
        self._flushed_t = t[-1]
        for p in tcp.tolist():
            if not self._path or math.dist(p, self._path[-1]) >= TRAJECTORY_STEP_MM:
                self._path.append(p)
        send_path = len(self._path) > 1 and len(self._path) != self._path_sent and (final or t[-1] - self._path_t >= TRAJECTORY_EVERY_S)
        if send_path:
            self._path_t, self._path_sent = t[-1], len(self._path)
        return t, tcp, force, (list(self._path) if send_path else None)

    def _send(self, t: list[float], tcp: np.ndarray, force: list[float], path: list[list[float]] | None) -> None:
        r = self.recorder
        if not self._marked:  # the TCP marker from the first tick on, not at the origin before it
            self._marked = True
            r.log("world/robot/tcp", rr.Points3D([[0.0, 0.0, 0.0]], radii=3.0, colors=TCP_COLOR, labels=["TCP"]), t_s=t[0])
        r.send_columns("world/robot/tcp", t, rr.Transform3D.columns(translation=tcp))
        # the US image follows the probe between frames: the tick's position, the last frame's orientation
        # (a Transform3D row is one whole transform, so both go in every row)
        r.send_columns("world/probe", t, rr.Transform3D.columns(translation=tcp, mat3x3=np.repeat(self.R_base_from_probe.reshape(1, 9), len(t), axis=0)))
        r.send_columns("plots/force/contact", t, rr.Scalars.columns(scalars=force))
        if self.limit_n is not None:
            r.send_columns("plots/force/limit", [t[0], t[-1]], rr.Scalars.columns(scalars=[self.limit_n] * 2))
        if path is not None:
            r.log("world/robot/trajectory", rr.LineStrips3D([path], radii=0.4, colors=PATH_COLOR), t_s=t[-1])


def force_limit_n(monitors: Sequence[Monitor]) -> float | None:
    """The force watchdog's limit, from whichever monitor has a ``max_force_n`` param."""
    for m in monitors:
        limit = getattr(m.params, "max_force_n", None)
        if limit is not None:
            return float(limit)
    return None


class LiverRecording:
    """The liver mission's logger of one run (made once per run by :func:`liver_recording`)."""

    def __init__(self, recorder: RunRecorder | None, rig: Rig | None) -> None:
        self.recorder = recorder
        self.on = recorder is not None and recorder.recording
        self._us_geometry: tuple[tuple[int, int], tuple[float, float]] | None = None
        self.telemetry: Telemetry | None = None
        self._force_limit_n: float | None = None
        self._score_axes = False
        self._body_mm: np.ndarray | None = None  # the body point the camera found: the skin, where the US plane starts
        self._phase_spans_s: dict[str, tuple[float, float]] = {}  # first and last mission time of the HV search's and the centring's plots
        if not self.on:
            return
        r = recorder
        assert r is not None
        watchdogs = getattr(getattr(rig, "robot", None), "watchdogs", None)
        self._force_limit_n = force_limit_n(watchdogs.monitors) if watchdogs is not None else None
        r.send_blueprint(liver_blueprint(None, self._force_limit_n))
        r.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        r.log("world", rr.AnnotationContext(list(TARGET_CLASSES)), static=True)
        r.log(US, rr.AnnotationContext([BACKGROUND, HV_CLASS]), static=True)
        r.log(CAMERA, rr.AnnotationContext([BACKGROUND, BODY_CLASS]), static=True)
        for parent in (US, CAMERA):  # the 3D view's 2D entities have a pinhole ancestor from the start (it draws nothing)
            r.log(parent, placeholder_pinhole(), t_s=0.0)
        r.log("legend", rr.TextDocument(legend_markdown(), media_type=rr.MediaType.MARKDOWN), static=True)
        r.log("plots/force/contact", rr.SeriesLines(names="|F| peak per 20 ms (N)", colors=FORCE_COLOR, widths=1.5), static=True)
        r.log("plots/force/limit", rr.SeriesLines(names="force watchdog limit (N)", colors=LIMIT_COLOR, widths=2.0), static=True)
        r.log("plots/hv_search/area", rr.SeriesPoints(names="HV area (px)", colors=H_US_COLOR, marker_sizes=4.0), static=True)
        r.log("plots/hv_search/epsilon_0", rr.SeriesLines(names="epsilon_0: found above (px)", colors=LIMIT_COLOR), static=True)
        r.log("plots/centralize/offset_px", rr.SeriesPoints(names="branch offset from centre (px)", colors=H_US_COLOR, marker_sizes=4.0), static=True)
        for name in ("tolerance_px", "tolerance_neg_px"):
            r.log(f"plots/centralize/{name}", rr.SeriesLines(names="+/- tolerance (px)", colors=LIMIT_COLOR), static=True)
        if watchdogs is not None:
            self.telemetry = Telemetry(r, self._force_limit_n)
            watchdogs.monitors.insert(0, self.telemetry)  # first: it sees the tick that trips
            r.on_close(self.telemetry.flush)

    # -- frames -----------------------------------------------------------------------------
    def us_frame(self, frame: UsFrame, mask: np.ndarray | None) -> None:
        """One US frame on its image plane in 3D, with its HV mask (None: this frame is not segmented)."""
        if not self.on:
            return
        r = self.recorder
        assert r is not None
        geometry = (tuple(frame.image.shape[:2]), tuple(frame.spacing_mm))
        if geometry != self._us_geometry:
            self._us_geometry = geometry  # type: ignore[assignment]
            shape, spacing = geometry
            # at this frame, not static: no image plane stands at the base origin before the first frame
            r.log(US, transform(T_probe_from_plane(shape, spacing)), t_s=frame.t_s)  # type: ignore[arg-type]
            r.log(US, us_pinhole(shape, spacing), t_s=frame.t_s)  # type: ignore[arg-type]
        r.next_frame()
        t = frame.t_s
        r.log("world/probe", transform(frame.T_base_from_probe), t_s=t)
        if self.telemetry is not None:
            self.telemetry.R_base_from_probe = np.asarray(frame.T_base_from_probe, dtype=float)[:3, :3].copy()
        r.log(f"{US}/image", jpeg(frame.image), t_s=t)
        if mask is None:
            r.log(f"{US}/mask", rr.Clear(recursive=False), t_s=t)
        else:
            r.log(f"{US}/mask", rr.SegmentationImage(np.asarray(mask, dtype=np.uint8), opacity=0.45), t_s=t)

    def camera(self, frame: RgbdFrame, mask: np.ndarray) -> None:
        """The camera view: colour, depth and the body mask, on the camera's pinhole in 3D."""
        if not self.on:
            return
        r = self.recorder
        assert r is not None
        k = frame.intrinsics
        r.next_frame()
        t = frame.t_s
        r.log(CAMERA, transform(frame.T_base_from_camera), t_s=t)
        r.log(CAMERA, rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy], width=k.width, height=k.height, image_plane_distance=60.0), t_s=t)
        r.log(f"{CAMERA}/rgb", jpeg(frame.rgb), t_s=t)
        r.log(f"{CAMERA}/depth", rr.DepthImage(np.clip(frame.depth_mm, 0, 65535).astype(np.uint16), meter=1000.0), t_s=t)
        r.log(f"{CAMERA}/body_mask", rr.SegmentationImage(np.asarray(mask, dtype=np.uint8), opacity=0.35), t_s=t)

    def pick(self, frame: RgbdFrame, uv: tuple[float, float], point_mm: np.ndarray) -> None:
        """The body centroid picked in the camera image and deprojected to the base frame."""
        if not self.on:
            return
        r = self.recorder
        assert r is not None
        r.log(f"{CAMERA}/contact_px", rr.Points2D([uv], radii=4.0, colors=(0, 255, 0), labels=["body centroid"]), t_s=frame.t_s)
        r.log("world/contact/body_point", rr.Points3D([point_mm], radii=3.0, colors=(0, 255, 0), labels=["body centroid"]), t_s=frame.t_s)
        self._body_mm = np.asarray(point_mm, dtype=float)
        self._frame_region(body_region(point_mm), frame.t_s)  # the body until registration

    def _frame_region(self, region: tuple[np.ndarray, np.ndarray], t_s: float | None = None) -> None:
        """The 3D eye follows ``region`` from now on (FOCUS), at a distance that frames it (the re-sent blueprint)."""
        r = self.recorder
        assert r is not None
        r.log(FOCUS, focus_points(*region), t_s=t_s)
        r.send_blueprint(liver_blueprint(region, self._force_limit_n, self._phase_spans_s))

    def _spanned(self, phase: str) -> None:
        t = self.recorder.now()  # type: ignore[union-attr]
        lo, hi = self._phase_spans_s.get(phase, (t, t))
        self._phase_spans_s[phase] = (min(lo, t), max(hi, t))

    def contact(self, p0_mm: Sequence[float], force_n: float) -> None:
        if self.on:
            self.recorder.log("world/contact/p0", rr.Points3D([p0_mm], radii=3.0, colors=(0, 200, 255), labels=[f"p0 {force_n:.1f} N"]))  # type: ignore[union-attr]

    # -- per-state numbers ------------------------------------------------------------------
    def hv_area(self, area_px: int, epsilon_0_px: int) -> None:
        if self.on:
            r = self.recorder
            r.log("plots/hv_search/area", rr.Scalars(float(area_px)))  # type: ignore[union-attr]
            r.log("plots/hv_search/epsilon_0", rr.Scalars(float(epsilon_0_px)))  # type: ignore[union-attr]
            self._spanned("hv_search")

    def centring(self, offset_px: float, tolerance_px: float) -> None:
        if self.on:
            r = self.recorder
            r.log("plots/centralize/offset_px", rr.Scalars(float(offset_px)))  # type: ignore[union-attr]
            r.log("plots/centralize/tolerance_px", rr.Scalars(float(tolerance_px)))  # type: ignore[union-attr]
            r.log("plots/centralize/tolerance_neg_px", rr.Scalars(-float(tolerance_px)))  # type: ignore[union-attr]
            self._spanned("centralize")

    def label_confidence(self, confidence: float) -> None:
        """An auto-label's per-frame confidence (AutoLabel), beside the frame and its label."""
        if self.on:
            self.recorder.log("plots/auto_label/confidence", rr.Scalars(float(confidence)))  # type: ignore[union-attr]

    def h_us(self, image: sitk.Image) -> None:
        if self.on:
            self.recorder.log("world/h_us", rr.Points3D(mask_points_mm(image), radii=0.35, colors=H_US_COLOR))  # type: ignore[union-attr]

    def registration(
        self, result: Any, hv: sitk.Image, R_base_from_ct_prior: np.ndarray, targets_ct: np.ndarray | None, summary: BaseModel | None = None
    ) -> None:
        """The CT HV in the base frame before (centroids + prior) and after registration, the targets per kind, the metrics.

        ``result`` is a :class:`liverfsm.vision.register.RegistrationResult`; "before" is the
        mapping its before-overlap is measured at (H' = H_US moved onto the CT centroid, prior
        orientation only). ``summary`` is summary.json's registration section as stored (on the
        sim the observer has added its TRE and probe-frame error). The 3D eye is re-framed on the
        CT HV in the base frame.
        """
        if not self.on:
            return
        r = self.recorder
        assert r is not None
        g_us, g_ct = np.asarray(result.g_us_mm, dtype=float), np.asarray(result.g_ct_mm, dtype=float)
        R = np.asarray(R_base_from_ct_prior, dtype=float)[:3, :3]
        T_before = np.eye(4)
        T_before[:3, :3] = R
        T_before[:3, 3] = g_us - R @ g_ct
        points = mask_points_mm(hv)
        r.log("world/registration/before", transform(T_before))
        r.log("world/registration/before/hv", rr.Points3D(points, radii=0.35, colors=CT_HV_BEFORE_COLOR))
        r.log("world/ct", transform(result.T()))
        r.log("world/ct/hv", rr.Points3D(points, radii=0.35, colors=CT_HV_COLOR))
        if targets_ct is not None and len(targets_ct):
            r.log("world/ct/targets", target_points(targets_ct, "ct"))
            r.log("world/targets/g_hat", target_points(apply(result.T(), targets_ct), "g_hat"))
        section = summary.model_dump(mode="json", exclude_none=True) if summary is not None else None
        r.log("registration/metrics", rr.TextDocument(registration_markdown(result, section), media_type=rr.MediaType.MARKDOWN))
        framed = apply(result.T(), points)  # the CT HV in the base frame, and the skin above it (the US plane)
        if self._body_mm is not None:
            framed = np.vstack([framed, self._body_mm + [0.0, 0.0, 10.0]])
        self._frame_region((framed.min(axis=0), framed.max(axis=0)))

    def true_targets(self, points_mm: np.ndarray) -> None:
        """The sim's true target positions (base frame), logged by the run's truth observer."""
        if self.on and len(points_mm):
            self.recorder.log("world/targets/truth", target_points(np.asarray(points_mm, dtype=float), "truth"))  # type: ignore[union-attr]

    def slice_scores(self, index: int, abscissa_mm: Sequence[float], scores: Sequence[float], chosen_mm: float | None = None) -> None:
        """A target's slice-matching score curve (per offset in sweep mode, per sweep x in single mode) and the chosen abscissa.

        Drawn as a 2D plot (x: mm, y: -(score - SCORE_FLOOR) x SCORE_SCALE; rerun's 2D y runs
        down) so each target is its own selectable curve; the score floor and 1 lines are drawn once.
        """
        if not (self.on and len(scores)):
            return
        r = self.recorder
        assert r is not None
        x = np.asarray(abscissa_mm, dtype=float)
        y = -SCORE_SCALE * (np.asarray(scores, dtype=float) - SCORE_FLOOR)
        color = series_color(index)
        base = f"plots/slice_match/target_{index:02d}"
        r.log(base, rr.LineStrips2D([np.column_stack([x, y])], radii=0.15, colors=color, labels=[f"t{index}"], show_labels=False))
        if chosen_mm is not None:
            k = int(np.argmin(np.abs(x - chosen_mm)))
            r.log(f"{base}/chosen", rr.Points2D([[chosen_mm, y[k]]], radii=0.6, colors=color, labels=[f"t{index} {chosen_mm:+.1f}"], show_labels=True))
        if not self._score_axes:
            self._score_axes = True
            lo, hi = float(x.min()), float(x.max())
            top = -SCORE_SCALE * (1.0 - SCORE_FLOOR)
            mid = 0.5 * (lo + hi)
            r.log("plots/slice_match/axes", rr.LineStrips2D([[[lo, 0.0], [hi, 0.0]], [[lo, top], [hi, top]], [[mid, 0.0], [mid, top]]], radii=0.05, colors=(120, 120, 120)))
            labels = [f"score {SCORE_FLOOR:g} | {lo:+.0f} mm", "score 1", f"{hi:+.0f} mm"]
            r.log("plots/slice_match/axes/ticks", rr.Points2D([[lo, 0.0], [lo, top], [hi, 0.0]], radii=0.1, colors=(160, 160, 160), labels=labels, show_labels=True))

    def estimates(self, estimates_mm: np.ndarray) -> None:
        if self.on and len(estimates_mm):
            self.recorder.log("world/targets/estimate", target_points(np.asarray(estimates_mm, dtype=float), "r", labelled=True))  # type: ignore[union-attr]


def target_points(points_mm: np.ndarray, kind: str, labelled: bool = False) -> rr.Points3D:
    """One kind of target (a key of TARGET_KINDS) as a set of the kind's class (its colour and legend entry); labels t0.. only where ``labelled``."""
    n = len(points_mm)
    class_id = TARGET_KINDS[kind][0]
    labels = [f"t{i}" for i in range(n)] if labelled else None
    return rr.Points3D(np.asarray(points_mm, dtype=float), radii=2.0 if labelled else 1.6, class_ids=[class_id] * n, labels=labels, show_labels=labelled)


def registration_markdown(result: Any, summary: dict[str, Any] | None) -> str:
    """The registration metrics panel: overlap before/after, quality, and (on the sim) TRE and probe-frame error."""
    b, a = result.before, result.after
    rows = [f"| {name} | {getattr(b, name):.3f} | {getattr(a, name):.3f} |" for name in type(b).model_fields]
    lines = [f"**{result.method}**, start yaw {result.start_yaw_deg:g} deg, quality {result.quality:.3f}, {result.iterations} it, {result.wall_time_s:.1f} s", ""]
    errors = [(key, title) for key, title in (("tre_mm", "TRE"), ("tre_probe_mm", "probe-frame error"), ("calibration_error_mm", "calibration error")) if summary and key in summary]
    if errors:
        lines += ["| target error (mm) | median | p90 | max |", "|---|---|---|---|"]
        lines += [f"| {title} | {summary[key]['median']:.2f} | {summary[key]['p90']:.2f} | {summary[key]['max']:.2f} |" for key, title in errors]  # type: ignore[index]
    else:
        lines += ["TRE: no ground truth on this backend"]
    lines += ["", "| overlap | before | after |", "|---|---|---|", *rows, "", f"metric {result.metric_value:.4g}"]
    return "\n".join(lines)


def liver_recording(ctx: Context) -> LiverRecording:
    """The run's liver logger: made on the first call (blueprint, telemetry hook), shared after."""
    recorder = ctx.recorder
    rig = ctx.resources if isinstance(ctx.resources, Rig) else None
    if recorder is None:
        return LiverRecording(None, rig)
    return recorder.attachment("liver", lambda: LiverRecording(recorder, rig))
