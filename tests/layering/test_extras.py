"""The optional-dependency extras: each layer imports with only its extra's packages installed.

Each check runs in a fresh interpreter in which every optional package outside the extra
(and its extras) fails to import, as on a machine that installed ``liverfsm[<extra>]``
only; the extras are read from pyproject.toml, so the file is what is tested.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# import name -> the distribution that provides it
PROVIDER = {
    "torch": "torch",
    "cv2": "opencv-python-headless",
    "scipy": "scipy",
    "matplotlib": "matplotlib",
    "rtde_control": "ur-rtde",
    "rtde_receive": "ur-rtde",
    "dashboard_client": "ur-rtde",
    "pyrealsense2": "pyrealsense2",
    "ray": "ray",
    "pymust": "pymust",
}
BLOCKER = """
import importlib, importlib.abc, sys
BLOCK = set(sys.argv[1].split(",")) - {""}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in BLOCK:
            raise ModuleNotFoundError(f"No module named {name!r} (not in this extra)")
sys.meta_path.insert(0, Block())
for module in sys.argv[2:]:
    importlib.import_module(module)
"""
LAYER_MODULES = {
    None: ["liverfsm.cli", "liverfsm.engine", "liverfsm.mission", "liverfsm.review", "liverfsm.builtin_states"],
    "sim": ["liverfsm.drivers.sim.backend", "liverfsm.drivers.sim.fake_ur_cli", "liverfsm.drivers.sim.phantom_cli"],
    "hardware": ["liverfsm.drivers.hardware", "liverfsm.drivers.ur5e", "liverfsm.drivers.doctor"],
    "vision": ["liverfsm.vision.segment", "liverfsm.vision.register", "liverfsm.states.contact", "liverfsm.states.image"],
    "eval": ["liverfsm.eval.cli", "liverfsm.eval.runner", "liverfsm.eval.trial", "liverfsm.eval.report"],
}


def installed_with(extra: str | None) -> set[str]:
    """The distributions ``liverfsm[extra]`` installs (extras of extras followed), lower case."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    todo, seen, out = [extra] if extra else [], set(), {re.split(r"[<>=!;\[ ]", d)[0].lower() for d in project["dependencies"]}
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        for dep in extras[name]:
            m = re.fullmatch(r"liverfsm\[([\w,]+)\]", dep)
            if m:
                todo += m.group(1).split(",")
            else:
                out.add(re.split(r"[<>=!;\[ ]", dep)[0].lower())
    return out


@pytest.mark.parametrize("extra", list(LAYER_MODULES))
def test_a_layer_imports_with_only_its_extra(extra: str | None):
    have = installed_with(extra)
    blocked = sorted(m for m, dist in PROVIDER.items() if dist not in have)
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKER, ",".join(blocked), *LAYER_MODULES[extra]], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_engine_demo_runs_on_the_core_alone(tmp_path: Path):
    blocked = sorted(m for m, dist in PROVIDER.items() if dist not in installed_with(None))
    assert {"torch", "cv2", "scipy", "rtde_control", "pyrealsense2"} <= set(blocked)
    run = BLOCKER + "from liverfsm.cli import main\nsys.exit(main(['run', sys.argv[2], '--out', sys.argv[3], '--no-record', '--autonomy', 'full']))\n"
    run = run.replace("for module in sys.argv[2:]:\n    importlib.import_module(module)\n", "")
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-c", run, ",".join(blocked), str(ROOT / "missions" / "engine_demo.yaml"), str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((out / "summary.json").read_text())["outcome"] == "success"
    assert "unavailable" not in proc.stderr, proc.stderr  # the missing extras' commands stay quiet until used


def test_a_command_of_a_missing_extra_says_what_to_install():
    blocked = sorted(m for m, dist in PROVIDER.items() if dist not in installed_with(None))
    run = BLOCKER.replace("for module in sys.argv[2:]:\n    importlib.import_module(module)\n", "")
    run += "from liverfsm.cli import main\nsys.exit(main(sys.argv[2:]))\n"
    proc = subprocess.run([sys.executable, "-c", run, ",".join(blocked), "train", "--epochs", "1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "liverfsm train: needs a package this install lacks" in proc.stderr and "liverfsm[all]" in proc.stderr, proc.stderr
