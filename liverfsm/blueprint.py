"""The recording's layout when no domain supplies one: the mission's graph, state and log.

Saved into every run.rrd at the start, so opening any recording shows where the mission was;
a domain (the liver states) replaces it with its own through ``RunRecorder.send_blueprint``.
The entity paths here are the engine's own (see :mod:`liverfsm.engine`).
"""

from __future__ import annotations

import rerun.blueprint as rrb

GRAPH = "mission/graph"
STATE = "mission/state"
LOG = "mission/log"


def mission_views() -> list[rrb.View]:
    """The engine's views, for a domain blueprint to include."""
    return [
        rrb.TextDocumentView(origin=STATE, name="state"),
        rrb.TextDocumentView(origin=GRAPH, name="mission graph"),
    ]


def state_log_view() -> rrb.TextLogView:
    return rrb.TextLogView(origin=LOG, name="state log")


def default_blueprint() -> rrb.Blueprint:
    """Graph and current state beside the state log, on the mission clock."""
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*mission_views(), row_shares=[1, 3]), state_log_view(), column_shares=[1, 1]),
        rrb.TimePanel(timeline="mission_time"),
        collapse_panels=True,
    )
