"""The import layers: a module imports only from its own layer or the ones below it.

core (liverfsm/) < driver interface (drivers/base.py, safety.py, monitors.py: the Robot,
Camera and Probe protocols, frames, the safety caps and their monitors) < vision
(liverfsm/vision/) < states (states/) < drivers (drivers/) < sim (drivers/sim/ and
drivers/twin_sensors.py, the twin's sensors on a real arm) < the hardware backend
(drivers/hardware.py: the bench, whose camera and probe may be the twin's) < eval
(liverfsm/eval/). The modules the ``liverfsm.commands`` entry points name put layers
together for one command line and may import from every layer (imported, they count as
their folder's layer). Every import counts, also one inside a function or under
TYPE_CHECKING: the layer is what a module needs, not when it loads it.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE_DIRS = {"states": "states", "drivers": "drivers", "missions": "missions"}  # liverfsm.<x> -> folder
LAYERS = ("core", "driver interface", "vision", "states", "drivers", "sim", "hardware backend", "eval")
INTERFACE = {"drivers/base.py", "drivers/safety.py", "drivers/monitors.py"}


def command_modules(root: Path) -> set[str]:
    """Files of the modules named by pyproject's ``liverfsm.commands`` entry points."""
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    targets = project["entry-points"]["liverfsm.commands"].values()
    return {module_file(root, t.split(":")[0]) or "" for t in targets} - {""}


def layer_of(path: str) -> int:
    if path.startswith("liverfsm/eval/"):
        return LAYERS.index("eval")
    if path == "drivers/hardware.py":
        return LAYERS.index("hardware backend")
    if path.startswith("drivers/sim/") or path == "drivers/twin_sensors.py":
        return LAYERS.index("sim")
    if path in INTERFACE:
        return LAYERS.index("driver interface")
    if path.startswith("drivers/"):
        return LAYERS.index("drivers")
    if path.startswith("states/"):
        return LAYERS.index("states")
    if path.startswith("liverfsm/vision/"):
        return LAYERS.index("vision")
    return LAYERS.index("core")


def module_file(root: Path, name: str) -> str | None:
    """``liverfsm.drivers.sim.phantom`` -> ``drivers/sim/phantom.py`` (None: not ours, or no such file)."""
    parts = name.split(".")
    if parts[0] != "liverfsm":
        return None
    if len(parts) > 1 and parts[1] in PACKAGE_DIRS:
        base = Path(PACKAGE_DIRS[parts[1]], *parts[2:])
    else:
        base = Path("liverfsm", *parts[1:])
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if (root / candidate).is_file():
            return candidate.as_posix()
    return None


def imported_files(root: Path, source: str) -> list[tuple[int, str]]:
    """(line, file) of every liverfsm module the source imports (``from pkg import module`` too)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names]
            names = [n for n in names if module_file(root, n)] or [node.module]
        for name in names:
            target = module_file(root, name)
            if target is not None:
                out.append((node.lineno, target))
    return out


def layer_violations(root: Path) -> list[str]:
    """``file:line: <layer> imports <higher layer> (target)`` for every import against the layers."""
    commands = command_modules(root)
    problems = []
    for folder in ("liverfsm", "states", "drivers"):
        for path in sorted((root / folder).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            if rel in commands:
                continue
            own = layer_of(rel)
            for line, target in imported_files(root, path.read_text()):
                other = layer_of(target)
                if other > own:
                    problems.append(f"{rel}:{line}: {LAYERS[own]} imports {LAYERS[other]} ({target})")
    return sorted(problems)


def test_no_module_imports_a_higher_layer():
    assert layer_violations(ROOT) == []


def test_a_violation_is_reported_with_its_file_and_line(tmp_path: Path):
    (tmp_path / "pyproject.toml").write_text('[project.entry-points."liverfsm.commands"]\nrun = "liverfsm.cli:register"\n')
    for rel, text in {
        "liverfsm/cli.py": "from liverfsm.eval import runner\n",  # a command: may use every layer
        "liverfsm/review.py": "from liverfsm import cli\n",  # a command is its folder's layer when imported
        "liverfsm/eval/runner.py": "import liverfsm.drivers.sim.phantom\n",
        "liverfsm/engine.py": "import json\n\n\ndef f():\n    from liverfsm.states.contact import Contact\n",
        "states/contact.py": "from liverfsm.drivers.base import Rig\nfrom liverfsm.drivers import ur5e\n",
        "drivers/base.py": "",
        "drivers/ur5e.py": "from liverfsm.drivers.sim.trajectory import linear_profile\n",
        "drivers/sim/phantom.py": "from liverfsm.vision.dataset import Shard\n",
        "drivers/sim/trajectory.py": "",
        "liverfsm/vision/dataset.py": "",
    }.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    assert layer_violations(tmp_path) == [
        "drivers/ur5e.py:1: drivers imports sim (drivers/sim/trajectory.py)",
        "liverfsm/engine.py:5: core imports states (states/contact.py)",
        "states/contact.py:2: states imports drivers (drivers/ur5e.py)",
    ]
