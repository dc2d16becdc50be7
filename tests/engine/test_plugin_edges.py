"""The typed plugin edge: params bound by the class header, ``ctx.require``, ``requires`` checked
against the backend, and ``module:Class`` references resolved from the mission file's folder."""

from __future__ import annotations

import sys
from pathlib import Path
from textwrap import dedent

import pytest
from pydantic import Field

from liverfsm.api import Context, Monitor, MonitorParams, Resources, Rig, State, StateParams, Trip
from liverfsm.backend import NoResources
from liverfsm.cancel import CancelScope
from liverfsm.clock import VirtualClock
from liverfsm.mission import load_mission
from liverfsm.plugin import state_registry
from liverfsm.yamlsource import SourceError
from tests.engine.helpers import HEADER, SAFE, TOY, run_in_process, write_mission


class LimitParams(MonitorParams):
    limit: float = Field(1.0, gt=0)


class Limit(Monitor[LimitParams]):
    def check(self, sample: object) -> Trip | None:
        return None


class HopParams(StateParams):
    by_mm: float = 1.0


def test_the_class_header_sets_params() -> None:
    class Hop(State[HopParams]):
        def run(self, ctx: Context) -> str:
            return "done"

    class FartherHop(Hop):  # a subclass keeps its parent's params
        pass

    assert Hop.Params is HopParams and FartherHop.Params is HopParams and Limit.Params is LimitParams
    assert Hop("h", HopParams(by_mm=2.0)).params.by_mm == 2.0
    with pytest.raises(TypeError, match=r"Params = StateParams but the class is State\[HopParams\]"):

        class Liar(State[HopParams]):
            Params = StateParams

            def run(self, ctx: Context) -> str:
                return "done"


def test_require_hands_over_the_resources_of_the_kind_asked_for() -> None:
    resources = NoResources()
    ctx = Context(VirtualClock(), CancelScope(), resources=resources)
    assert ctx.require(Resources) is resources
    with pytest.raises(TypeError, match="this state needs a Rig from the mission's backend .*got NoResources"):
        ctx.require(Rig)


def test_a_state_that_requires_what_the_backend_lacks_is_refused_at_its_plugin_line(tmp_path: Path) -> None:
    path = write_mission(tmp_path, dedent(f"""\
        initial: A
        safe_state: Safe
        states:
          A:
            plugin: safe_retract
            on: {{done: Done}}
        """) + SAFE)
    with pytest.raises(SourceError) as info:
        load_mission(path)
    where = 1 + path.read_text().splitlines().index("    plugin: safe_retract")
    lines = [f"{p.where}: {p.message}" for p in info.value.problems]
    assert lines == [f"{path}:{where}: plugin 'safe_retract' requires a 'rig', which backend '{TOY}:ToyBackend' does not provide (it provides nothing)"]


PLUGIN = '''
from liverfsm.api import Context, State, StateParams


class StepParams(StateParams):
    n: int = {n}


class Step(State[StepParams]):
    outcomes = ("done",)
    writes = ("steps",)

    def run(self, ctx: Context) -> str:
        ctx.set("steps", self.params.n)
        return "done"
'''

MISSION = dedent("""\
    initial: S
    safe_state: Safe
    states:
      S:
        plugin: "REF"
        on: {done: Done}
    """) + SAFE


def _folder_mission(folder: Path, module: str, n: int) -> Path:
    folder.mkdir()
    (folder / f"{module}.py").write_text(PLUGIN.format(n=n))
    return write_mission(folder, MISSION.replace("REF", f"{module}:Step"))


def test_module_class_resolves_from_the_mission_folder_and_runs(tmp_path: Path) -> None:
    one = _folder_mission(tmp_path / "one", "lf_edge_step", 3)
    result, summary, events = run_in_process(one, tmp_path / "run1")
    assert result.final_state == "Done"
    # the same module name beside another mission is that mission's own module
    two = _folder_mission(tmp_path / "two", "lf_edge_step", 5)
    assert load_mission(two).states["S"].plugin.Params().n == 5  # type: ignore[union-attr]
    assert load_mission(one).states["S"].plugin.Params().n == 3  # type: ignore[union-attr]
    del sys.modules["lf_edge_step"]


def test_a_folder_module_never_shadows_an_importable_one(tmp_path: Path) -> None:
    (tmp_path / "json.py").write_text("raise RuntimeError('the folder was imported')\n")
    with pytest.raises(Exception, match="is not a State subclass"):
        state_registry(tmp_path).get("json:JSONDecoder")
    with pytest.raises(Exception, match="cannot import module 'lf_edge_absent'"):
        state_registry(tmp_path).get("lf_edge_absent:Step")
