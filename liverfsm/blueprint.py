"""The recording's layout when no domain supplies one: the mission's graph, state and log.

Saved into every run.rrd at the start, so opening any recording shows where the mission was;
a domain (the liver states) replaces it with its own through ``RunRecorder.send_blueprint``.
The entity paths here are the engine's own (see :mod:`liverfsm.engine`): ``mission/graph``
holds the state machine as GraphNodes/GraphEdges (the current state highlighted over time,
:func:`liverfsm.graph.graph_nodes`), ``mission/state`` the current state as text and
``mission/log`` the text log.
"""

from __future__ import annotations

import rerun.blueprint as rrb

GRAPH = "mission/graph"
STATE = "mission/state"
LOG = "mission/log"
TIMELINE = "mission_time"


def mission_graph_view() -> rrb.GraphView:
    """The state machine drawn natively where :func:`liverfsm.graph.graph_layout` puts it (no force simulation moving it)."""
    return rrb.GraphView(
        origin=GRAPH,
        name="mission graph (current state highlighted; edges without a label: abort)",
        force_link=rrb.archetypes.ForceLink(enabled=False),
        force_many_body=rrb.archetypes.ForceManyBody(enabled=False),
        force_position=rrb.archetypes.ForcePosition(enabled=False),
        force_collision_radius=rrb.archetypes.ForceCollisionRadius(enabled=False),
        force_center=rrb.archetypes.ForceCenter(enabled=False),
    )


def mission_views() -> list[rrb.View]:
    """The engine's views, for a domain blueprint to include."""
    return [rrb.TextDocumentView(origin=STATE, name="state"), mission_graph_view()]


def state_log_view() -> rrb.TextLogView:
    """The log with the columns a reviewer reads: mission time, level, message (the entity path is always mission/log)."""
    return rrb.TextLogView(
        origin=LOG,
        name="state log",
        columns=rrb.archetypes.TextLogColumns(
            timeline_columns=[rrb.encodings.TimelineColumn(TIMELINE), rrb.encodings.TimelineColumn("step", visible=False), rrb.encodings.TimelineColumn("frame", visible=False), rrb.encodings.TimelineColumn("log_time", visible=False)],
            text_log_columns=[
                rrb.encodings.TextLogColumn("LogLevel"),
                rrb.encodings.TextLogColumn("Body"),
                rrb.encodings.TextLogColumn("EntityPath", visible=False),
            ],
        ),
    )


def default_blueprint() -> rrb.Blueprint:
    """Graph and current state beside the state log, on the mission clock."""
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*mission_views(), row_shares=[1, 3]), state_log_view(), column_shares=[1, 1]),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        collapse_panels=True,
    )
