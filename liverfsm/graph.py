"""Drawings of a mission's state machine: Mermaid for docs, DOT for Graphviz, rerun graph
archetypes for the recording (the current state highlighted)."""

from __future__ import annotations

from collections import deque

import rerun as rr

from liverfsm.mission import LoadedMission

NODE_COLOR = (110, 130, 160)
CURRENT_COLOR = (255, 160, 0)
CURRENT_SAFE_COLOR = (255, 60, 60)
DONE_COLOR = (60, 220, 60)
OUTCOME_COLOR = (150, 150, 150)  # the edges' outcome labels
SAFE_LABEL_AT = 0.3  # an edge into the safe state has its label this far along from its source
RETRY_LABEL_RISE = 22.0  # "retry" this far above a state that retries itself
NODE_SPACING = (150.0, 70.0)  # graph view units between columns and between states of one column
COLUMNS_PER_BAND = 5


def _edge_label(mission: LoadedMission, source: str, trigger: str) -> str:
    spec = mission.states[source].spec
    if trigger == "retry" and spec.retry:
        r = spec.retry
        backoff = f", backoff {r.backoff_s:g}s x{r.backoff_factor:g}" if r.backoff_s else ""
        return f"retry {'/'.join(r.on)} (max {r.max}{backoff})"
    if trigger == "exhausted":
        return "retries exhausted"
    if trigger == "abort":
        return "abort"
    if trigger == "guard_failed" and spec.guard:
        return f"guard false: {spec.guard}"
    return trigger


def to_mermaid(mission: LoadedMission) -> str:
    lines = ["stateDiagram-v2", f"    [*] --> {mission.model.initial}"]
    safe = mission.model.safe_state
    for name, rs in mission.states.items():
        spec = rs.spec
        bits = [name]
        if spec.plugin:
            bits.append(f"plugin: {spec.plugin}")
        if spec.timeout_s:
            bits.append(f"timeout {spec.timeout_s:g}s")
        if spec.approve:
            bits.append("needs approval")
        if spec.guard:
            bits.append(f"guard: {spec.guard}")
        if name == safe:
            bits.append("SAFE STATE")
        lines.append(f"    {name} : {' / '.join(bits).replace(':', '=')}")
    aborts = sorted({src for src, trig, _ in mission.transitions() if trig == "abort"})
    for src, trig, dest in mission.transitions():
        if trig == "abort":
            continue
        lines.append(f"    {src} --> {dest} : {_edge_label(mission, src, trig).replace(':', '=')}")
    if aborts:
        lines.append(f"    note right of {safe} : abort (watchdog, timeout, error, signal) from {', '.join(aborts)}")
    for name, rs in mission.states.items():
        if rs.spec.terminal:
            lines.append(f"    {name} --> [*]")
    return "\n".join(lines) + "\n"


def to_dot(mission: LoadedMission) -> str:
    safe = mission.model.safe_state
    lines = [f'digraph "{mission.name}" {{', "  rankdir=LR;", '  node [shape=box, style=rounded];']
    lines.append('  "__start" [shape=point];')
    lines.append(f'  "__start" -> "{mission.model.initial}";')
    for name, rs in mission.states.items():
        spec = rs.spec
        label = name + (f"\\n{spec.plugin}" if spec.plugin else "")
        if spec.timeout_s:
            label += f"\\ntimeout {spec.timeout_s:g}s"
        attrs = [f'label="{label}"']
        if spec.terminal == "success":
            attrs.append("shape=doublecircle, color=darkgreen")
        elif spec.terminal == "failure":
            attrs.append("shape=doublecircle, color=red")
        if name == safe:
            attrs.append("color=orange, penwidth=2")
        if spec.approve:
            attrs.append("peripheries=2")
        lines.append(f'  "{name}" [{", ".join(attrs)}];')
    for src, trig, dest in mission.transitions():
        label = _edge_label(mission, src, trig).replace('"', "'")
        style = ', style=dashed, color=orange' if trig == "abort" else (', style=dotted' if trig in ("retry", "exhausted") else "")
        lines.append(f'  "{src}" -> "{dest}" [label="{label}"{style}];')
    lines.append("}")
    return "\n".join(lines) + "\n"


def graph_layout(mission: LoadedMission) -> dict[str, tuple[float, float]]:
    """Each state's position: columns by distance from the initial state along the normal
    routes, the safe state and what follows it on a row below (they are reached from anywhere)."""
    safe = mission.model.safe_state
    routes: dict[str, list[str]] = {name: [] for name in mission.states}
    for src, trig, dest in mission.transitions():
        if trig != "abort" and dest != safe and src != dest:
            routes[src].append(dest)
    depth = {mission.model.initial: 0}
    queue = deque([mission.model.initial])
    while queue:
        name = queue.popleft()
        for nxt in routes[name]:
            if nxt not in depth:
                depth[nxt] = depth[name] + 1
                queue.append(nxt)
    rows: dict[int, int] = {}  # states placed per column
    for name in depth:  # discovery order: a state's first-declared route comes first in its column
        rows[depth[name]] = rows.get(depth[name], 0) + 1
    band_rows = max(rows.values(), default=1) + 1  # a band: COLUMNS_PER_BAND columns, then the path turns back
    dx, dy = NODE_SPACING
    placed: dict[int, int] = {}
    out: dict[str, tuple[float, float]] = {}
    for name in depth:
        d = depth[name]
        band, col = divmod(d, COLUMNS_PER_BAND)
        if band % 2:
            col = COLUMNS_PER_BAND - 1 - col  # snake: the next band runs back, so its first state sits under the last
        row = placed.get(d, 0)
        placed[d] = row + 1
        out[name] = (col * dx, (band * band_rows + row) * dy)
    below = (max((y for _, y in out.values()), default=0.0)) + 1.5 * dy
    rest = [n for n in mission.states if n not in out]
    mid = 0.5 * max((x for x, _ in out.values()), default=0.0)
    for k, name in enumerate(rest):
        out[name] = (mid + (k - (len(rest) - 1) / 2) * dx, below)
    return out


def _routes(mission: LoadedMission) -> dict[tuple[str, str], list[str]]:
    """The drawn edges (source, dest) and the outcomes that take each, in declaration order (no self-loops)."""
    routes: dict[tuple[str, str], list[str]] = {}
    for src, trigger, dest in mission.transitions():
        if src != dest:
            triggers = routes.setdefault((src, dest), [])
            if trigger not in triggers:
                triggers.append(trigger)
    return routes


def outcome_label(triggers: list[str]) -> str | None:
    """What an edge's label node says: its outcomes, "abort" left out (every state has one to the safe state:
    the legend says so); None when abort is all there is."""
    named = [t for t in triggers if t != "abort"]
    return " / ".join(named) if named else None


def graph_nodes(mission: LoadedMission, current: str | None = None) -> rr.GraphNodes:
    """The states as GraphNodes, ``current`` highlighted (red when it is the safe state or a failure), then one
    label node per edge with outcomes (GraphEdges carry no labels in rerun 0.41): at the edge's midpoint, or
    nearer its source for edges into the safe state (they converge there); "retry" above a state that retries
    itself (a self-loop is not drawn)."""
    layout = graph_layout(mission)
    names = list(mission.states)
    retrying = {src for src, trigger, dest in mission.transitions() if src == dest and trigger == "retry"}
    colors = []
    for name in names:
        spec = mission.states[name].spec
        if name != current:
            colors.append(NODE_COLOR)
        elif name == mission.model.safe_state or spec.terminal == "failure":
            colors.append(CURRENT_SAFE_COLOR)
        else:
            colors.append(DONE_COLOR if spec.terminal == "success" else CURRENT_COLOR)
    radii = [14.0 if name == current else 8.0 for name in names]
    ids, labels, positions = list(names), list(names), [layout[n] for n in names]
    outcomes = [(f"{n}->{n}", "retry", (layout[n][0], layout[n][1] - RETRY_LABEL_RISE)) for n in names if n in retrying]
    for (src, dest), triggers in _routes(mission).items():
        label = outcome_label(triggers)
        if label is not None:
            (x0, y0), (x1, y1) = layout[src], layout[dest]
            f = SAFE_LABEL_AT if dest == mission.model.safe_state else 0.5
            outcomes.append((f"{src}->{dest}", label, (x0 + f * (x1 - x0), y0 + f * (y1 - y0))))
    for node_id, label, position in outcomes:
        ids.append(node_id)
        labels.append(label)
        positions.append(position)
        colors.append(OUTCOME_COLOR)
        radii.append(2.0)
    return rr.GraphNodes(ids, positions=positions, labels=labels, colors=colors, radii=radii, show_labels=True)


def graph_edges(mission: LoadedMission) -> rr.GraphEdges:
    """The transitions as directed GraphEdges (an abort edge from every state that declares one)."""
    return rr.GraphEdges(list(_routes(mission)), graph_type=rr.GraphType.Directed)
