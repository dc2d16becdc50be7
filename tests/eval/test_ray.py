"""The Ray executor on a local Ray (2 CPUs, one session for the module): the same figures as the
local executor, a trial whose worker is killed is retried, and a study on Ray writes its
outputs and, resumed, runs only what is missing. Trials are the tiny evaluation's (ideal
profile, one seed each, no target imaging): a few seconds each."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from liverfsm.cli import main
from liverfsm.eval.aggregate import EvalResults
from liverfsm.eval.compare import figures
from liverfsm.eval.runner import RESULT_FILE, EvalConfig, ExecutorOptions, run_evaluation
from liverfsm.eval.study import load_study
from liverfsm.eval.sweep import run_sweep

ray = pytest.importorskip("ray")

pytestmark = pytest.mark.slow

SEED = 1
RAY_TASK_TITLE = "ray::trial_task"  # a Ray worker's process title while it runs the task


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    ray.init(num_cpus=2, object_store_memory=200 * 1024**2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def tiny(out: Path, **kw: Any) -> EvalConfig:
    return EvalConfig(experiments=["segmentation", "registration"], trials=1, seed=SEED, profile="ideal", methods=["default"],
                      workers=1, out=out, plots=False, **kw)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("local")
    run_evaluation(tiny(out))
    return json.loads((out / "results.json").read_text())


def test_same_seeds_same_figures_on_local_and_ray(local_ray: None, local_run: dict[str, Any], tmp_path: Path) -> None:
    results = run_evaluation(tiny(tmp_path, executor="ray"))
    assert results.config["executor"] == "ray"
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["registration"]["best"]["tre_median_mm"] is not None and doc["segmentation"][0]["dice"]["mean"] > 0.4
    assert figures(doc) == figures(local_run)
    # the Ray worker shares this file system, so the trial's own files are where the local pool puts them
    trial = tmp_path / "trials" / f"seed_{SEED:04d}"
    assert (trial / RESULT_FILE).exists() and (trial / "prefix" / "summary.json").exists() and (trial / "reg_best").is_dir()


def _descendants(root: int) -> dict[int, str]:
    """pid -> command line of every process below ``root`` (the local Ray's raylet and workers are ours)."""
    children: dict[int, list[tuple[int, str]]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append((int(d.name), cmd))
    out: dict[int, str] = {}
    stack = [root]
    while stack:
        for pid, cmd in children.get(stack.pop(), []):
            out[pid] = cmd
            stack.append(pid)
    return out


def test_a_killed_worker_is_retried_and_the_evaluation_completes(local_ray: None, local_run: dict[str, Any], tmp_path: Path) -> None:
    config = tiny(tmp_path, executor="ray").model_copy(update={"experiments": ["segmentation"]})
    box: dict[str, EvalResults | BaseException] = {}

    def evaluate() -> None:
        try:
            box["results"] = run_evaluation(config)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            box["error"] = exc

    thread = threading.Thread(target=evaluate)
    thread.start()
    trial = tmp_path / "trials" / f"seed_{SEED:04d}"
    deadline = time.monotonic() + 240
    victim = None
    while victim is None and time.monotonic() < deadline:  # the task is running and has started its mission
        running = [pid for pid, cmd in _descendants(os.getpid()).items() if cmd.startswith(RAY_TASK_TITLE)]
        if running and (trial / "prefix").is_dir():
            victim = running[0]
        time.sleep(0.2)
    assert victim is not None, "the trial task never started"
    time.sleep(1.0)
    os.kill(victim, signal.SIGKILL)
    thread.join(timeout=300)
    assert not thread.is_alive() and "error" not in box, box.get("error")
    assert not Path(f"/proc/{victim}").exists() or "zombie" in Path(f"/proc/{victim}/status").read_text().lower()
    results = box["results"]
    assert isinstance(results, EvalResults) and len(results.trials) == 1 and results.trials[0].prefix_ok
    # the retried trial is the same trial: its segmentation equals the local run's of the same seed
    assert figures(results.model_dump(mode="json")["segmentation"]) == figures(local_run["segmentation"])


STUDY = """\
study: {name: tiny_grid}
experiments: [segmentation]
trials: 2
seed: 1
profiles: [ideal]
methods: [default]
axes:
  frames: {states.Acquire.params.n_frames: [32, 48]}
  hover_mm: {states.Contact.params.hover_mm: [50, 60]}
"""


def _stamps(out: Path) -> dict[str, float]:
    return {str(p.relative_to(out)): p.stat().st_mtime for p in out.glob(f"points/*/trials/*/{RESULT_FILE}")}


def test_a_sweep_on_ray_writes_its_outputs_and_resumes_only_what_is_missing(local_ray: None, tmp_path: Path) -> None:
    spec = tmp_path / "study.yaml"
    spec.write_text(STUDY)
    out = tmp_path / "out"
    options = ExecutorOptions(executor="ray")
    # half the study first: one hover value
    half = run_sweep(load_study(spec, ["axes.hover_mm={states.Contact.params.hover_mm: [50]}"]), out, options, plots=False)
    assert (half.points, half.trials_planned, half.trials_run) == (2, 4, 4)
    before = _stamps(out)
    assert len(before) == 4
    # the whole study, through the command: only the other hover value's trials run
    assert main(["sweep", str(spec), "--out", str(out), "--executor", "ray"]) == 0
    after = _stamps(out)
    assert len(after) == 8 and all(after[k] == v for k, v in before.items())
    rows = (out / "results.csv").read_text().splitlines()
    assert rows[0].split(",")[:5] == ["point", "key", "profile", "frames", "hover_mm"]
    assert len(rows) == 1 + 4  # no target imaging: one row per point
    table = [dict(zip(rows[0].split(","), r.split(","))) for r in rows[1:]]
    assert [(r["frames"], r["hover_mm"]) for r in table] == [("32", "50"), ("32", "60"), ("48", "50"), ("48", "60")]
    assert all(0.4 < float(r["segmentation_dice_full"]) <= 1 and float(r["procedure_s"]) > 0 and r["trials"] == "2" for r in table)
    report = (out / "report.md").read_text()
    assert "## Best point per metric" in report and "| 3 | 48 | 60 | - |" in report and "8 trials: 4 from the cache, 4 run now" in report
    for png in ("sweep_frames.png", "sweep_hover_mm.png"):
        assert (out / png).stat().st_size > 5000 and f"]({png})" in report
    # each point is an evaluation of its own
    point = json.loads(next(out.glob("points/*/point.json")).read_text())
    assert point["values"] and point["overrides"]
    # interrupted: a trial's result is gone; the rerun runs that trial alone
    gone = sorted(after)[0]
    (out / gone).unlink()
    again = run_sweep(load_study(spec), out, options, plots=False)
    assert (again.trials_planned, again.trials_cached, again.trials_run) == (8, 7, 1)
    final = _stamps(out)
    assert all(final[k] == v for k, v in after.items() if k != gone) and gone in final
