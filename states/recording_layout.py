"""The layout a reviewer opens a liver run's run.rrd in, and the colours its legend names.

One glance should show where the US image was in the body: the 3D view's eye frames the
liver region (the body point from the camera until registration, then the CT's hepatic veins
mapped into the base frame), not the 500 mm approach path or the camera frustum, which stay in
the scene beside it. A blueprint is one layout for the whole file, so the eye follows the
region over time instead: it tracks :data:`FOCUS` (``EyeControls3D.tracking_entity``: the eye
orbits the centre of that entity's bounds at the current time), two invisible corner points
:class:`liverfsm.states.recording.LiverRecording` logs when the framed region becomes better
known; the blueprint, re-sent then, sizes the eye's distance to the region.

Screen (1920x1080), every panel visible without a click::

    +------------------------+-------+------------------------------+
    |                        |before |  US + mask | RGB | depth     |
    |  3D scene (base, mm)   |regist.+------------------------------+
    |                        +-------+  mission graph   |  legend   |
    |                        |after  |                  |  state    |
    +---------+--------+-----+-------+------------------------------+
    | force + | HV area| slice-match |  state log (time, level,     |
    | limit   +--------+ score curves|  message)  | registration    |
    |         | centring             |             | metrics (TRE)  |
    +---------+--------+-------------+------------------------------+
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from liverfsm.blueprint import STATE, mission_graph_view, state_log_view

US = "world/probe/us"
CAMERA = "world/camera"
FOCUS = "world/review/focus"
TIMELINE = "mission_time"

# Eye direction from the framed region's centre: from the patient's left (+y), the feet (+x)
# and above, so the probe on the skin and the veins under it are both seen.
EYE_DIRECTION = np.array([0.55, 0.65, 0.52])
EYE_DISTANCE_PER_MM = 2.3  # eye distance per mm of the region's half-diagonal: every corner within 26 deg of the view axis, inside the viewer's field of view (the gallery's pictures show it)
BODY_REGION_MM = np.array([90.0, 90.0, 120.0])  # around the body point until registration: the liver's size, below the skin

# The annotation classes of the target points (one per kind): id, label, colour, the colour's name.
TARGET_KINDS: dict[str, tuple[int, str, tuple[int, int, int], str]] = {
    "ct": (1, "CT target (CT mm, world/ct/targets)", (255, 230, 0), "yellow"),
    "g_hat": (2, "g_hat: CT target mapped by the registration", (255, 120, 0), "orange"),
    "r": (3, "r: slice-matched estimate", (0, 230, 230), "cyan"),
    "truth": (4, "sim truth", (60, 220, 60), "green"),
}
TARGET_CLASSES = [rr.AnnotationInfo(id=i, label=label, color=rgb) for i, label, rgb, _ in TARGET_KINDS.values()]

H_US_COLOR = (40, 160, 255)  # the US HV mask and the H_US voxels: one colour for "seen by US"
CT_HV_COLOR = (255, 90, 200)  # the CT HV annotation after registration
CT_HV_BEFORE_COLOR = (200, 200, 200)  # ... and before it (centroids + prior orientation)
TCP_COLOR = (255, 60, 60)
PATH_COLOR = (230, 230, 80)
FORCE_COLOR = (80, 200, 255)
LIMIT_COLOR = (255, 40, 40)
SERIES_COLORS = ((255, 120, 0), (0, 230, 230), (255, 90, 200), (60, 220, 60), (255, 230, 0), (160, 120, 255), (255, 255, 255), (40, 160, 255))


def series_color(index: int) -> tuple[int, int, int]:
    """The colour of the ``index``-th per-target series (slice-match curves)."""
    return SERIES_COLORS[index % len(SERIES_COLORS)]


def legend_markdown() -> str:
    """What each colour in the 3D scene means (the legend panel; markdown has no colour, so the colours are named)."""
    targets = [(colour, label) for _, label, _, colour in TARGET_KINDS.values()]
    entries = [
        ("blue", "H_US voxels / the US HV mask"),
        ("magenta", "CT HV after registration"),
        ("grey", "CT HV before registration (the 'before' view)"),
        *targets[1:],
        ("yellow line / red dot", "TCP path / TCP"),
    ]
    return "\n".join(["**3D legend**", "", *[f"- **{colour}**: {meaning}" for colour, meaning in entries], "", "Labels t0.. on r only; CT targets coincide with g_hat (hidden); hover a point for its class."])


def eye_for(lo_mm: np.ndarray, hi_mm: np.ndarray) -> rrb.EyeControls3D:
    """An orbital eye that frames the box ``lo``..``hi`` (base frame, mm) from :data:`EYE_DIRECTION`."""
    lo, hi = np.asarray(lo_mm, dtype=float), np.asarray(hi_mm, dtype=float)
    centre = 0.5 * (lo + hi)
    half_diagonal_mm = max(10.0, 0.5 * float(np.linalg.norm(hi - lo)))
    direction = EYE_DIRECTION / np.linalg.norm(EYE_DIRECTION)
    position = centre + direction * EYE_DISTANCE_PER_MM * half_diagonal_mm
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position.tolist(), look_target=centre.tolist(), eye_up=[0.0, 0.0, 1.0], tracking_entity=FOCUS)


def focus_points(lo_mm: np.ndarray, hi_mm: np.ndarray) -> rr.Points3D:
    """What the eye tracks from now on (:data:`FOCUS`): the region's two corners, transparent (only their bounds' centre matters)."""
    return rr.Points3D([np.asarray(lo_mm, dtype=float), np.asarray(hi_mm, dtype=float)], radii=0.01, colors=(0, 0, 0, 0))


def placeholder_pinhole() -> rr.Pinhole:
    """A pinhole that draws nothing (transparent, zero-size): at the recording's start for the US plane and the camera,
    so their 2D entities have a pinhole ancestor before the first frame (the real one comes with it)."""
    return rr.Pinhole(focal_length=1.0, width=1, height=1, image_plane_distance=1e-3, color=(0, 0, 0, 0), line_width=0.0)


def body_region(point_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The region to frame before registration: a liver-sized box under the body point."""
    p = np.asarray(point_mm, dtype=float)
    half = BODY_REGION_MM / 2
    return p - [half[0], half[1], BODY_REGION_MM[2]], p + [half[0], half[1], 10.0]


def _scene(name: str, contents: list[str], region: tuple[np.ndarray, np.ndarray] | None) -> rrb.Spatial3DView:
    return rrb.Spatial3DView(
        origin="world",
        contents=[*contents, f"+ {FOCUS}"],
        name=name,
        eye_controls=eye_for(*region) if region is not None else None,
        line_grid=rrb.LineGrid3D(visible=True, spacing=50.0),
    )


SCENE_VIEW = "scene (base frame, mm)"
# the small plots' names fit their title bars (about 22 characters) and say what their hidden legends would
SLICE_MATCH_VIEW = "slice match: score vs mm"
HV_SEARCH_VIEW = "HV area px, red=eps_0"
CENTRING_VIEW = "centring px, red=tol"
PHASE_MARGIN_S = 2.0  # around a phase plot's data on its time axis


def time_axis(span_s: tuple[float, float] | None) -> rrb.TimeAxis:
    """A plot's time axis over ``span_s`` (mission s, with a margin), or over the whole run where it is not known yet."""
    if span_s is None:
        return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))
    lo, hi = span_s
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=lo - PHASE_MARGIN_S), end=rrb.TimeRangeBoundary.absolute(seconds=hi + PHASE_MARGIN_S)))


def liver_blueprint(
    region: tuple[np.ndarray, np.ndarray] | None = None, force_limit_n: float | None = None, phase_spans_s: dict[str, tuple[float, float]] | None = None
) -> rrb.Blueprint:
    """The review layout: its 3D eye frames ``region`` (lo, hi in the base frame) when known, then follows :data:`FOCUS`.

    ``phase_spans_s``: the mission times the HV search ("hv_search") and the centring ("centralize") logged
    between, once known: their plots' time axes (the viewer's default follows the time cursor and leaves them empty).
    """
    force_range = [0.0, 1.25 * force_limit_n] if force_limit_n else None
    spans = phase_spans_s or {}
    scene = _scene(SCENE_VIEW, ["+ world/**", "- world/registration/**", "- world/ct/targets"], region)
    before = _scene("before registration", ["+ world/h_us", "+ world/registration/**", "+ world/targets/truth"], region)
    after = _scene("after registration", ["+ world/h_us", "+ world/ct/hv", "+ world/targets/g_hat", "+ world/targets/truth"], region)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Horizontal(scene, rrb.Vertical(before, after), column_shares=[3, 1]),
                rrb.Horizontal(
                    rrb.TimeSeriesView(
                        origin="plots/force", name="force (N) and watchdog limit", axis_x=time_axis(None),
                        axis_y=rrb.ScalarAxis(range=force_range) if force_range else None, plot_legend=rrb.Corner2D.LeftTop,
                    ),
                    rrb.Vertical(
                        rrb.TimeSeriesView(origin="plots/hv_search", name=HV_SEARCH_VIEW, axis_x=time_axis(spans.get("hv_search")), plot_legend=rrb.PlotLegend(visible=False)),
                        rrb.TimeSeriesView(origin="plots/centralize", name=CENTRING_VIEW, axis_x=time_axis(spans.get("centralize")), plot_legend=rrb.PlotLegend(visible=False)),
                    ),
                    rrb.Spatial2DView(origin="plots/slice_match", name=SLICE_MATCH_VIEW),
                    column_shares=[4, 3, 3],
                ),
                row_shares=[7, 4],
            ),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(origin=US, name="ultrasound + HV mask"),
                    rrb.Spatial2DView(origin=CAMERA, contents=["+ $origin/rgb", "+ $origin/body_mask", "+ $origin/contact_px"], name="camera RGB + body"),
                    rrb.Spatial2DView(origin=CAMERA, contents=["+ $origin/depth"], name="camera depth"),
                    column_shares=[2, 3, 3],
                ),
                rrb.Horizontal(mission_graph_view(), rrb.Vertical(rrb.TextDocumentView(origin="legend", name="legend"), rrb.TextDocumentView(origin=STATE, name="state"), row_shares=[4, 1]), column_shares=[3, 2]),
                rrb.Horizontal(state_log_view(), rrb.TextDocumentView(origin="registration", name="registration metrics"), column_shares=[5, 3]),
                row_shares=[3, 3, 4],
            ),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
