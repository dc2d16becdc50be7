"""SliceMatch: refine each target's inferior-superior position by matching US masks against the
CT (paper appendix, Algorithm "Target Localization and Imaging with Slice-matching").

For each target g: g_hat = T_base_from_ct(g); the probe moves to g' = [g_hat_x, p_cy, Z] and
sweeps S mm along x in n waypoints; each frame's full-vessel mask is scored against a CT
reference by OMIA (FFT cross-correlation); the best waypoint's x is the refined r_x.
``reference: plane`` (default) resamples the HV label on the plane the probe would image at
g' under T_base_from_ct, which stays right for a yawed phantom; ``reference: axial`` is the
paper's CT axial slice at the target's index, at 1 mm/px.

``mode: sweep`` (the default) uses the whole sweep at once instead of the best single frame:
each frame is compared with the CT plane at its own x plus a candidate offset, and the offset
that fits all frames best is the registration's local error along x
(:func:`liverfsm.vision.sweep_match.sweep_offset`); ``mode: single`` is the paper's. The
sweep's offset is kept only when it clearly beats offset 0, is a peak (the score falls on both
sides of it, not the knee of a ramp) and lies away from the search's edge, and only where the
annotation covers every CT plane compared (the IVC's annotated stretch); otherwise the
registration's g_hat_x stands. Each estimate reports the evidence: the gain over offset 0 and
the peak's smaller drop to either side (:func:`offset_evidence`). Targets within ``share_mm`` of an earlier
sweep's centre reuse its offset. The sweeps are visited up the line in the order of
:func:`liverfsm.states.path_order.sweep_order` (the estimates keep the targets' order).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, model_validator

from liverfsm.context import Context
from liverfsm.drivers.base import Rig
from liverfsm.geometry import apply, invert, probe_down_pose
from liverfsm.plugin import State, StateParams
from liverfsm.states.motion import BodyMoves, MotionParams, settled_frame
from liverfsm.states.path_order import sweep_order
from liverfsm.states.recording import liver_recording
from liverfsm.vision.omia import OmiaMatcher, resample_mask
from liverfsm.vision.segment import make_segmenter, segment_frame
from liverfsm.vision.slice import ct_axial_slice_mask, ct_plane_mask, label_extent_mm
from liverfsm.vision.sweep_match import SweepMatch, sweep_offset
from liverfsm.vision.volume import IVC_LABEL


class SliceMatchParams(StateParams):
    mode: Literal["sweep", "single"] = Field("sweep", description="sweep: fit the whole sweep's offset; single: the paper's best frame")
    max_offset_mm: float = Field(10.0, ge=0, le=40, description="sweep mode: largest registration error along x searched for")
    min_gain: float = Field(
        0.02, ge=0, le=1, description="sweep mode: keep g_hat_x unless the best offset scores this much above offset 0 (flat curves carry no information)"
    )
    min_gain_per_mm: float = Field(
        0.005, ge=0, le=1,
        description="sweep mode: and this much per mm of the offset (an offset of d mm must score 0.005 d above offset 0: "
        "measured, a real d-mm error gains 0.005-0.012 per mm, the drift of a flat curve towards the search's far end 0.001-0.003)",
    )
    min_peak_drop: float = Field(
        0.25, ge=0, le=1,
        description="sweep mode: and the score must fall by this fraction of that gain within peak_side_mm on both sides of the best "
        "offset (a peak, not the knee of a ramp: measured, the offsets kept wrongly on bench and hard were knees whose far side "
        "stays within 0.002-0.006 of the best; docs/evaluation-notes.md, 'Slice matching against a known error')",
    )
    peak_side_mm: float = Field(2.0, gt=0, le=10, description="sweep mode: how far either side of the best offset the peak's drop is read")
    share_mm: float = Field(
        1.0, ge=0, le=40,
        description="sweep mode: a target whose g_hat_x lies this close to an earlier sweep's centre reuses its offset (10 was tried: "
        "one wrong sweep then moved half of a 100-target grid, default 98 -> 90 % at +-1 mm on bench seed 1; docs/evaluation-notes.md)",
    )
    search_mm: float = Field(20.0, ge=0, le=80, description="S: length of the sweep centred at g_hat_x")
    n_waypoints: int = Field(
        11, ge=1, le=201,
        description="n: waypoints over S (the authors: 21 over 20 mm, 1 mm steps; sweep mode shoots every offset_step_mm-multiple, "
        "11 over 20 mm: 2 mm steps, half the stops, the offsets still 1 mm apart)",
    )
    offset_step_mm: float = Field(
        1.0, gt=0, le=10,
        description="sweep mode: spacing of the CT planes and of the candidate offsets; the waypoints' spacing S / (n - 1) must be a whole multiple of it",
    )
    reference: Literal["plane", "axial"] = Field("plane", description="plane: HV label on the probe's plane; axial: the paper's CT slice")
    score: Literal["omia", "normalised"] = Field("normalised", description="omia: the paper's raw area; normalised: OMIA / sqrt(|Y| |Y~|)")
    max_shift_mm: float | None = Field(8.0, gt=0, description="largest in-plane shift the score may use (None: any, as the paper)")
    segmenter: Literal["unet", "classical"] = Field("unet")
    motion: MotionParams = Field(default_factory=MotionParams)


    @model_validator(mode="after")
    def _waypoints_on_the_plane_grid(self) -> "SliceMatchParams":
        if self.mode == "sweep" and self.n_waypoints > 1:
            stride = self.search_mm / (self.n_waypoints - 1) / self.offset_step_mm
            if stride < 1 - 1e-6 or abs(stride - round(stride)) > 1e-6:
                raise ValueError(
                    f"the waypoints' spacing search_mm / (n_waypoints - 1) = {self.search_mm / (self.n_waypoints - 1):g} mm "
                    f"must be a whole multiple of offset_step_mm ({self.offset_step_mm:g} mm)"
                )
        return self

    def frame_stride(self, frame_step_mm: float) -> int:
        """How many CT planes (offset_step_mm apart) lie between two waypoints ``frame_step_mm`` apart."""
        return max(1, int(round(frame_step_mm / self.offset_step_mm)))


class OffsetEvidence(BaseModel):
    """What a sweep's score curve says for its best offset (score units)."""

    gain: float = Field(description="the best offset's score above offset 0")
    side_drop: float | None = Field(description="the smaller fall of the score peak_side_mm either side of the best (None: past the search's edge)")


class TargetEstimate(BaseModel):
    index: int
    ct_mm: list[float]
    g_hat_mm: list[float] = Field(description="T_base_from_ct(g): the registration's estimate")
    r_mm: list[float] = Field(description="refined estimate [Q_x, g_hat_y, g_hat_z]")
    sweep_x_mm: list[float]
    scores: list[float] = Field(description="single mode: per frame; sweep mode: per offset")
    offsets_mm: list[float] = Field(default_factory=list, description="sweep mode: the candidate offsets scored")
    evidence: OffsetEvidence | None = Field(None, description="sweep mode: what the score curve says for its best offset")
    accepted: bool = Field(False, description="sweep mode: the sweep's offset moved r_x off g_hat_x")


def offset_evidence(match: SweepMatch, peak_side_mm: float) -> OffsetEvidence:
    """The best offset's gain over offset 0 and how far the score falls on its weaker side."""
    scores = np.asarray(match.scores)
    offsets = np.asarray(match.offsets_mm)
    zero = int(np.argmin(np.abs(offsets)))
    best = int(np.argmax(scores))
    step = float(offsets[1] - offsets[0]) if len(offsets) > 1 else 1.0
    side = max(1, int(round(peak_side_mm / step)))
    inside = best - side >= 0 and best + side < len(scores)
    drop = float(min(scores[best] - scores[best - side], scores[best] - scores[best + side])) if inside else None
    return OffsetEvidence(gain=float(scores[best] - scores[zero]), side_drop=drop)


def accept_offset(match: SweepMatch, min_gain: float, min_gain_per_mm: float, min_peak_drop: float = 0.0, peak_side_mm: float = 2.0) -> bool:
    """Trust the sweep's offset only if it clearly beats no offset, is a peak and is not at the search's edge.

    Far from the hepatic veins the CT planes barely change along x: the score curve is flat
    and its maximum is noise, often at the edge, or a slow drift towards one end. Keeping the
    registration's estimate there is better than moving to a random offset. The evidence asked
    for grows with the offset: a good registration is rarely far off, and a real error of d mm
    raises the score roughly in proportion to d. Where vessels run along x on one side of the
    sweep, the curve is a ramp that rises steeply to offset 0 and then stays level: its
    maximum lies anywhere on the level side. ``min_peak_drop`` asks the score to fall on both
    sides of the best offset by that fraction of its gain within ``peak_side_mm``.
    """
    scores = np.asarray(match.scores)
    best = int(np.argmax(scores))
    at_edge = best in (0, len(scores) - 1)
    needed = max(min_gain, min_gain_per_mm * abs(match.best_offset_mm))
    evidence = offset_evidence(match, peak_side_mm)
    if at_edge or evidence.gain < needed:
        return False
    if min_peak_drop <= 0:
        return True
    return evidence.side_drop is not None and evidence.side_drop >= min_peak_drop * evidence.gain


class SliceMatch(State[SliceMatchParams]):
    """Per target: sweep around g_hat_x, score each mask against the CT reference, keep the best x."""

    requires = ("rig",)
    outcomes = ("done",)
    reads = ("T_base_from_ct", "hv_label", "targets", "p_branch", "body_surface", "ct_skin")
    writes = ("target_estimates",)
    description = "refine each target's x by OMIA slice matching (paper appendix)"

    def run(self, ctx: Context) -> str:
        p: SliceMatchParams = self.params
        rig = ctx.require(Rig)
        rec = liver_recording(ctx)
        segmenter = make_segmenter(p.segmenter, "full")
        T = np.asarray(ctx.get("T_base_from_ct"), dtype=float)
        label = ctx.get("hv_label")
        p_branch = np.asarray(ctx.get("p_branch"), dtype=float)
        estimates: list[TargetEstimate] = []
        extent = label_extent_mm(label, IVC_LABEL)
        ivc_s = None if extent is None else (float(extent[0][2]), float(extent[1][2]))  # CT z = superior
        sweeps: dict[tuple[float, ...], tuple[list, list]] = {}  # targets at the same x share one sweep
        self._shot: dict[float, tuple[Any, Any]] = {}  # x -> (frame, mask): overlapping sweeps shoot a waypoint once
        judged: dict[tuple[float, ...], tuple[SweepMatch, OffsetEvidence, bool]] = {}  # per sweep: match, evidence, kept
        moves = BodyMoves(ctx, p.motion)
        targets = np.asarray(ctx.get("targets"), dtype=float).reshape(-1, 3)
        for i in sweep_order(apply(T, targets)[:, 0]):
            g = targets[i]
            g_hat = apply(T, g)
            xs, key = self._waypoints(p, g_hat, list(sweeps))
            if key not in sweeps:
                sweeps[key] = self._shoot(ctx, moves, segmenter, xs, p_branch[1])
            frames, masks = sweeps[key]
            evidence: OffsetEvidence | None = None
            accepted = False
            if p.mode == "sweep" and len(xs) > 1:
                if key not in judged:
                    match = self._sweep(p, label, T, np.asarray(xs), p_branch, frames, masks)
                    covered = self._annotated(p, ivc_s, T, np.asarray(xs), p_branch)
                    kept = covered and accept_offset(match, p.min_gain, p.min_gain_per_mm, p.min_peak_drop, p.peak_side_mm)
                    judged[key] = (match, offset_evidence(match, p.peak_side_mm), kept)
                match, evidence, accepted = judged[key]
                scores, offsets = match.scores, match.offsets_mm
                r_x = g_hat[0] - (match.best_offset_mm if accepted else 0.0)
            else:
                scores = self._single(p, label, T, g, g_hat, p_branch, frames, masks)
                r_x, offsets = xs[int(np.argmax(scores))], []
            r = np.array([r_x, g_hat[1], g_hat[2]])
            rec.slice_scores(i, offsets if offsets else xs, scores, (g_hat[0] - r_x) if offsets else r_x)
            estimates.append(
                TargetEstimate(
                    index=i, ct_mm=g.tolist(), g_hat_mm=g_hat.tolist(), r_mm=r.tolist(),
                    sweep_x_mm=[float(x) for x in xs], scores=scores, offsets_mm=offsets, accepted=accepted, evidence=evidence,
                )
            )
            why = "" if evidence is None else f", gain {evidence.gain:.3f}, side drop " + ("past the edge" if evidence.side_drop is None else f"{evidence.side_drop:.3f}")
            ctx.log(f"target {i}: g_hat_x {g_hat[0]:.1f} -> r_x {r[0]:.1f} mm (best score {max(scores):.3g}{why})")
        estimates.sort(key=lambda e: e.index)
        ctx.set("target_estimates", estimates)
        rec.estimates(np.array([e.r_mm for e in estimates]))
        return "done"

    @staticmethod
    def _waypoints(p: SliceMatchParams, g_hat: np.ndarray, swept: list[tuple[float, ...]]) -> tuple[list[float], tuple[float, ...]]:
        """Algorithm lines 2-4: the x of each waypoint around g'_x, and the key of their sweep
        (an earlier sweep near enough stands for it).

        Sweep mode puts every sweep's waypoints on one grid along the line (multiples of their
        spacing in the base frame): the sweep starts at the grid point nearest g_hat_x - S/2,
        within half a spacing of the paper's, and sweeps that overlap share their waypoints,
        which :meth:`_shoot` shoots once (the default 6 targets: 22-26 stops instead of 66).
        """
        if p.n_waypoints == 1:
            xs = [float(g_hat[0])]
        elif p.mode == "sweep":
            step = p.search_mm / (p.n_waypoints - 1)
            k0 = int(np.round((g_hat[0] - p.search_mm / 2) / step))
            xs = [float((k0 + k) * step) for k in range(p.n_waypoints)]
        else:
            xs = list(np.linspace(g_hat[0] - p.search_mm / 2, g_hat[0] + p.search_mm / 2, p.n_waypoints))
        if p.mode == "single" and not any(abs(x - g_hat[0]) < 1e-6 for x in xs):
            xs.append(g_hat[0])  # Algorithm line 4: g' itself is always scored
        xs.sort()
        key = tuple(round(x, 1) for x in xs)
        if p.mode == "sweep" and len(xs) > 1 and key not in swept:
            # the offset a sweep measures is the registration's local error along x, which
            # varies slowly: a sweep centred within share_mm of this target's stands for it
            near = [k for k in swept if abs(0.5 * (k[0] + k[-1]) - g_hat[0]) <= p.share_mm]
            if near:
                key = min(near, key=lambda k: abs(0.5 * (k[0] + k[-1]) - g_hat[0]))
                xs = list(key)
        return xs, key

    def _shoot(self, ctx: Context, moves: BodyMoves, segmenter: Any, xs: list[float], y_mm: float) -> tuple[list, list]:
        """Stop and shoot at each waypoint not shot before (in increasing x): the frames and their full-vessel masks.

        Every sweep runs on the line y = p_branch y at the held force, so a waypoint an earlier
        sweep stopped at is the same pose: its frame stands.
        """
        for x in xs:
            if round(x, 3) not in self._shot:
                self._shot[round(x, 3)] = self._shoot_one(ctx, moves, segmenter, x, y_mm)
        frames, masks = zip(*(self._shot[round(x, 3)] for x in xs))
        return list(frames), list(masks)

    def _shoot_one(self, ctx: Context, moves: BodyMoves, segmenter: Any, x_mm: float, y_mm: float) -> tuple[Any, Any]:
        return shoot_waypoint(ctx, moves, segmenter, x_mm, y_mm, self.params.motion)


    @staticmethod
    def _single(p: SliceMatchParams, label, T, g, g_hat, p_branch, frames, masks) -> list[float]:  # noqa: ANN001
        """The paper's score of each frame against one CT reference made at g'."""
        frame = frames[0]
        if p.reference == "plane":
            z = float(np.mean([f.T_base_from_probe[2, 3] for f in frames]))
            T_ct_from_probe = invert(T) @ probe_down_pose(np.array([g_hat[0], p_branch[1], z]))
            matcher = OmiaMatcher(ct_plane_mask(label, T_ct_from_probe, frame.image.shape, frame.spacing_mm, fan=frame.fan), frame.image.shape)
            spacing = frame.spacing_mm[1]
        else:
            ref = ct_axial_slice_mask(label, g, T, spacing_mm=1.0)
            matcher = OmiaMatcher(ref, resample_mask(np.zeros(frame.image.shape, bool), frame.spacing_mm, 1.0).shape)
            spacing = 1.0
        shift = None if p.max_shift_mm is None else int(round(p.max_shift_mm / spacing))
        scores = []
        for mask in masks:
            us = mask if p.reference == "plane" else resample_mask(mask, frame.spacing_mm, 1.0)
            scores.append(matcher.match(us, shift, normalised=p.score == "normalised").score)
        return scores

    @staticmethod
    def _annotated(p: SliceMatchParams, ivc_s: tuple[float, float] | None, T: np.ndarray, xs: np.ndarray, p_branch: np.ndarray) -> bool:
        """Whether every CT plane the sweep is compared with lies where the IVC is annotated.

        The full-vessel masks show the IVC in every frame; beyond the annotated stretch the CT
        planes lack it, and the best offset is pulled towards the annotation, not the truth.
        """
        if ivc_s is None:
            return False
        reach = p.max_offset_mm + 0.5 * (xs[-1] - xs[0])
        centre = 0.5 * (xs[0] + xs[-1])
        ends = np.array([[centre - reach, p_branch[1], p_branch[2]], [centre + reach, p_branch[1], p_branch[2]]])
        s = apply(invert(T), ends)[:, 2]
        return bool(ivc_s[0] <= s.min() and s.max() <= ivc_s[1])

    @staticmethod
    def _sweep(p: SliceMatchParams, label, T, xs: np.ndarray, p_branch, frames, masks) -> SweepMatch:  # noqa: ANN001
        """The whole sweep against CT planes at each frame's x plus every candidate offset."""
        planes = sweep_ct_planes(p, label, T, xs, p_branch, frames)
        return match_sweep(p, np.stack(masks), planes, float(xs[1] - xs[0]), frames[0].spacing_mm)


def shoot_waypoint(ctx: Context, moves: BodyMoves, segmenter: Any, x_mm: float, y_mm: float, motion: MotionParams) -> tuple[Any, Any]:
    """Algorithm lines 5-7 at one waypoint: move, stop, shoot, segment (full vessels), record; (frame, mask)."""
    moves.to(x_mm, y_mm)
    frame = settled_frame(ctx.require(Rig), motion)
    mask = segment_frame(segmenter, frame)
    liver_recording(ctx).us_frame(frame, mask)
    return frame, mask


def sweep_ct_planes(p: SliceMatchParams, label, T: np.ndarray, xs: np.ndarray, p_branch: np.ndarray, frames: list) -> np.ndarray:  # noqa: ANN001
    """The HV label on the planes the probe would image under ``T`` every ``offset_step_mm`` over
    the sweep's x, extended ``max_offset_mm`` either side: (s(len(xs) - 1) + 1 + 2K, rows, cols)
    for s = :meth:`SliceMatchParams.frame_stride`, the frames' grid and fan."""
    return sweep_planes(label, T, xs, float(p_branch[1]), frames, p.offset_step_mm, p.max_offset_mm)


def sweep_planes(
    volume, T_base_from_volume: np.ndarray, xs: np.ndarray, y_mm: float, frames: list, step_mm: float, max_offset_mm: float  # noqa: ANN001
) -> np.ndarray:
    """A labelled ``volume`` on the planes the probe would image at x every ``step_mm`` from
    ``max_offset_mm`` before the sweep's first waypoint to as far past its last, on the line
    y = ``y_mm`` at the frames' mean height: (s(len(xs) - 1) + 1 + 2K, rows, cols) for s waypoint
    steps per plane step, the frames' grid and fan (what :func:`sweep_offset` pairs them with)."""
    frame = frames[0]
    stride = max(1, int(round(float(xs[1] - xs[0]) / step_mm)))
    K = int(round(max_offset_mm / step_mm))
    z = float(np.mean([f.T_base_from_probe[2, 3] for f in frames]))
    T_volume_from_base = invert(T_base_from_volume)
    plane_x = xs[0] + (np.arange(stride * (len(xs) - 1) + 1 + 2 * K) - K) * step_mm
    return np.stack([
        ct_plane_mask(volume, T_volume_from_base @ probe_down_pose(np.array([x, y_mm, z])), frame.image.shape, frame.spacing_mm, fan=frame.fan)
        for x in plane_x
    ])


def match_sweep(p: SliceMatchParams, masks: np.ndarray, planes: np.ndarray, frame_step_mm: float, spacing_mm: tuple[float, float]) -> SweepMatch:
    """The sweep's masks (waypoints ``frame_step_mm`` apart) against its CT planes (``offset_step_mm``
    apart, :func:`sweep_ct_planes`), the in-plane shift bounded by ``max_shift_mm``."""
    shift = 10**6 if p.max_shift_mm is None else int(round(p.max_shift_mm / spacing_mm[1]))
    return sweep_offset(masks, planes, p.offset_step_mm, max_shift_px=(shift, shift), frame_stride=p.frame_stride(frame_step_mm))
