"""No state module reads the truth: the same code runs on the sim and on the bench (issue 17).

The twin's truth reaches a run only through the observers (liverfsm/observe.py); a state that
asked it (``rig.truth``, the twin's probe, the true probe pose) would score itself, or worse,
decide on it. This reads every module of states/ and fails on any such access.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

STATES = Path(__file__).resolve().parents[2] / "states"
# members only the Truth protocol has (surface_z_mm, table_z_mm and T_base_from_ct are also
# measured quantities and context keys of the states: they are not listed)
TRUTH_ONLY = {"truth", "true_probe_pose", "seen_by_probe", "T_seen_from_true", "ct_to_base", "label_image", "hv_masks", "label_acquisitions", "world"}
PROBING = {"getattr", "hasattr", "setattr"}
TRUTH_DATA = {"truth_labels"}  # the columns the truth observer adds to a state's files (a GridScan's shards)


def truth_accesses(source: str) -> list[str]:
    """Where a module touches the truth: ``line: what``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and node.attr in TRUTH_ONLY:
            found.append(f"{node.lineno}: .{node.attr}")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in PROBING:
            names = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            found += [f"{node.lineno}: {node.func.id}(..., {n!r})" for n in names if n in TRUTH_ONLY]
        elif isinstance(node, ast.Constant) and node.value in TRUTH_DATA:
            found.append(f"{node.lineno}: {node.value!r}")
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            if node.module.startswith("liverfsm.drivers.sim"):
                found.append(f"{node.lineno}: from {node.module} import ...")
            found += [f"{node.lineno}: import {a.name}" for a in node.names if a.name == "Truth"]
        elif isinstance(node, ast.Import):
            found += [f"{node.lineno}: import {a.name}" for a in node.names if a.name.startswith("liverfsm.drivers.sim")]
    return sorted(found, key=lambda f: int(f.split(":")[0]))


@pytest.mark.parametrize("module", sorted(p.name for p in STATES.glob("*.py")))
def test_state_module_never_touches_the_truth(module: str) -> None:
    assert truth_accesses((STATES / module).read_text()) == []


def test_the_check_finds_each_kind_of_access() -> None:
    source = """
from liverfsm.drivers.sim.world import SimWorld
from liverfsm.drivers.base import Rig, Truth
import liverfsm.drivers.sim.backend
def run(rig, ctx):
    a = rig.truth
    b = getattr(rig.probe, "label_image", None)
    c = hasattr(ctx.resources, "truth")
    d = rig.probe.arm.true_probe_pose()
    e = load_shard(folder, shard)["truth_labels"]
    return rig.robot.tcp_pose(), ctx.get("T_base_from_ct")
"""
    assert truth_accesses(source) == [
        "2: from liverfsm.drivers.sim.world import ...",
        "3: import Truth",
        "4: import liverfsm.drivers.sim.backend",
        "6: .truth",
        "7: getattr(..., 'label_image')",
        "8: hasattr(..., 'truth')",
        "9: .true_probe_pose",
        "10: 'truth_labels'",
    ]
