"""Drawings of a mission's state machine: Mermaid for the recording and docs, DOT for Graphviz."""

from __future__ import annotations

from liverfsm.mission import LoadedMission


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
