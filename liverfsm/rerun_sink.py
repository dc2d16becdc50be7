"""The recording's event sink: the mission graph, the current state and the text log in run.rrd.

``mission/graph`` draws the routing table once and highlights the state that runs,
``mission/state`` says which state runs (and from where it came), ``mission/log`` holds every
event that has text (transitions, retries, trips, errors, the states' own messages) at its
level. It writes through the run's :class:`~liverfsm.record.RunRecorder` (no-ops without a
recording) and runs after events.jsonl's sink, so each entry sits at its event's step.
"""

from __future__ import annotations

from typing import Any

import rerun as rr

from liverfsm.events import Event
from liverfsm.graph import graph_edges, graph_nodes
from liverfsm.mission import LoadedMission
from liverfsm.record import RunRecorder


class RerunSink:
    def __init__(self, recorder: RunRecorder, mission: LoadedMission) -> None:
        self.recorder = recorder
        self.mission = mission

    def emit(self, event: Event) -> None:
        r, f = self.recorder, event.fields
        if not r.recording:  # --no-record, or after the recording closed
            return
        if event.kind == "run_started":
            r.log("mission/graph", graph_edges(self.mission), static=True)
            r.log("mission/graph", graph_nodes(self.mission))
        elif event.kind == "state_entered":
            r.log("mission/state", _markdown(f"**{f['state']}**  (attempt {f['attempt']})"))
            r.log("mission/graph", graph_nodes(self.mission, f["state"]))
        elif event.kind == "transition":
            r.log("mission/state", _markdown(f"**{f['dest']}**  (from {f['source']} on {f['trigger']})"))
            r.log("mission/graph", graph_nodes(self.mission, f["dest"]))
        if event.text is not None:
            r.log_text(event.text, level=event.level)


def _markdown(text: str) -> Any:
    return rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN)
