"""The ``liverfsm`` command: run | validate | graph | states | schema, plus commands that
installed packages add through the ``liverfsm.commands`` entry-point group (phantom, train,
eval, sim-ur, doctor, ...).

Bad input exits 2 with one ``file:line: what is wrong`` line per problem and no traceback
(``--debug`` shows it).
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import json
import os
import re
import sys
import threading
from pathlib import Path
from typing import Any, Sequence

import yaml
from pydantic import BaseModel, ValidationError

from liverfsm.backend import RunOptions
from liverfsm.engine import EXIT_BAD_INPUT, EXIT_FAILURE, Engine, RunResult, one_line
from liverfsm.events import ConsoleSink
from liverfsm.files import FileProblem, read_regular_text
from liverfsm.record import RunDirError, lock_run_dir
from liverfsm.graph import to_dot, to_mermaid
from liverfsm.mission import LoadedMission, Mission, load_mission
from liverfsm.operator import AutoApprove, TerminalOperator
from liverfsm.plugin import RegistryError, backend_options_registry, command_entry_points, state_registry
from liverfsm.review import add_parser as add_review_parser
from liverfsm.review import print_summary
from liverfsm.yamlsource import SourceError


class RunInfo(BaseModel):
    """run.json: how a run was started, so ``--resume`` can rebuild it."""

    mission_file: str
    base_dir: str
    overrides: list[str]
    backend: str
    options: RunOptions
    autonomy: str


VIEWER_RE = re.compile(r"^rerun(\+https?)?://[A-Za-z0-9.\-\[\]:]+:\d{1,5}(/[A-Za-z0-9_/\-]*)?$")


def _say(*parts: Any) -> None:
    """Print to stdout; a closed pipe (``liverfsm run ... | head``) is not the run's failure."""
    try:
        print(*parts, flush=True)
    except BrokenPipeError:
        _silence_stdout()


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush cannot fail on a closed pipe."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def _bad(message: str) -> int:
    print(" ".join(message.split()) if "\n" in message else message, file=sys.stderr)
    return EXIT_BAD_INPUT


def _print_problems(exc: SourceError) -> int:
    for problem in exc.problems:
        print(problem.format(), file=sys.stderr)
    return EXIT_BAD_INPUT


def _default_run_dir(name: str) -> Path:
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path("logs") / f"{name}-{stamp}"


def cmd_run(args: argparse.Namespace) -> int:
    """Check, then run a mission; live lines of what happens (unless ``--quiet``), then its summary."""
    resume = Path(args.resume) if args.resume else None
    overrides = list(args.set or [])
    source = _run_source(args, resume)
    if isinstance(source, int):
        return source
    mission_path, options, base_dir = source
    try:
        mission = load_mission(mission_path, overrides, backend_override=args.backend)
    except SourceError as exc:
        return _print_problems(exc)
    if base_dir is not None:
        mission.base_dir = base_dir
    options, option_problems = _backend_options(args, mission, options, resumed=resume is not None)
    problem = _run_problem(args, mission, mission_path, option_problems)
    if problem is not None:
        return problem
    run_dir = Path(args.out) if args.out else _default_run_dir(mission.name)
    try:
        lock = lock_run_dir(run_dir)
    except RunDirError as exc:
        return _bad(f"--out {exc}")
    options = options.model_copy(update={"run_dir": run_dir})
    info = RunInfo(
        mission_file=str(mission_path),
        base_dir=mission.base_dir,
        overrides=overrides,
        backend=mission.model.drivers.backend,
        options=options,
        autonomy=args.autonomy,
    )
    if not _write_run_files(run_dir, mission, info):
        lock.close()
        return EXIT_BAD_INPUT
    if resume is not None:
        _say_resuming(resume)
    viewer = None if args.viewer in (None, "none") else args.viewer
    engine = Engine(
        mission,
        run_dir,
        options=options,
        operator=TerminalOperator() if args.autonomy == "supervised" else AutoApprove(),
        record=not args.no_record,
        viewer=viewer,
        resume_from=resume,
        sinks=[] if args.quiet else [ConsoleSink(_say)],
    )
    _say(f"running {mission.name} -> {run_dir}")
    try:
        result = engine.run()
    finally:
        lock.close()
    if result.exit_code == EXIT_BAD_INPUT and result.reason:
        return _bad(result.reason)
    _say_result(result, run_dir, args.quiet)
    return result.exit_code


def _run_source(args: argparse.Namespace, resume: Path | None) -> "tuple[Path, RunOptions, str | None] | int":
    """The mission file, options and base folder to run (a resume's from its run.json), or an exit status."""
    if resume is None:
        if not args.mission:
            return _bad("liverfsm run: a MISSION file (or --resume RUN_DIR) is required")
        return Path(args.mission), RunOptions(), None
    info_path = resume / "run.json"
    if not info_path.exists():
        return _bad(f"{resume}: not a run directory with a checkpoint (no run.json)")
    if not (resume / "checkpoint" / "state.json").exists():
        return _bad(f"{resume}: no completed state to resume after (no checkpoint)")
    try:
        info = RunInfo.model_validate_json(read_regular_text(info_path))
    except FileProblem as exc:
        return _bad(str(exc))
    except ValidationError as exc:
        return _bad(f"{info_path}:1: {one_line(exc)}")
    return resume / "mission.yaml", info.options, info.base_dir


def _run_problem(args: argparse.Namespace, mission: LoadedMission, mission_path: Path, option_problems: list[str]) -> int | None:
    """Exit 2 for what the mission check cannot see: the backend's options, approval without a terminal, the viewer."""
    if option_problems:
        for line in option_problems:
            print(line, file=sys.stderr)
        return EXIT_BAD_INPUT
    needs_operator = [n for n, rs in mission.states.items() if rs.spec.approve]
    if args.autonomy == "supervised" and needs_operator and not sys.stdin.isatty():
        return _bad(
            f"{mission_path}: states {', '.join(needs_operator)} need operator approval but no terminal is attached; "
            "run with a terminal or --autonomy full"
        )
    viewer = None if args.viewer in (None, "none") else args.viewer
    if viewer not in (None, "spawn") and not VIEWER_RE.match(viewer):
        return _bad(f"--viewer {viewer[:80]!r}: expected 'spawn', 'none' or a rerun gRPC address such as rerun+http://127.0.0.1:9876/proxy")
    return None


def _write_run_files(run_dir: Path, mission: LoadedMission, info: RunInfo) -> bool:
    """mission.yaml (the effective mission) and run.json (how to resume); False (said why) if they cannot be written."""
    try:
        (run_dir / "mission.yaml").write_text(yaml.safe_dump(mission.document.data, sort_keys=False))
        (run_dir / "run.json").write_text(info.model_dump_json(indent=1))
    except OSError as exc:
        _bad(f"--out {run_dir}: cannot write the run directory: {exc.strerror or exc}")
        return False
    return True


def _say_resuming(resume: Path) -> None:
    try:  # the engine checks the checkpoint (exit 2 if it is not this mission's); this only tells the user
        state = json.loads(read_regular_text(resume / "checkpoint" / "state.json"))
        _say(f"resuming {resume} after state {state['completed']} ({state['outcome']}); continuing at {state['next_state']}")
    except (ValueError, KeyError, TypeError):
        pass


def _say_result(result: RunResult, run_dir: Path, quiet: bool) -> None:
    """How the run ended: the summary ``liverfsm review`` prints, or with ``--quiet`` one line."""
    if quiet:
        reason = f" ({result.reason})" if result.reason else ""
        _say(f"{result.outcome}: final state {result.final_state}{reason}; see {run_dir}/summary.json")
        return
    text = io.StringIO()
    try:
        print_summary(run_dir, text)
    except (OSError, ValueError) as exc:  # summary.json unreadable: the run's own result says why
        text.write(f"summary: {exc}\n")
    _say(text.getvalue().rstrip("\n"))


def _backend_options(
    args: argparse.Namespace, mission: LoadedMission, options: RunOptions, resumed: bool
) -> tuple[RunOptions, list[str]]:
    """The mission's backend's options from the command line (a resumed run keeps its own), and
    problem lines: options it rejects, or another backend's flags it cannot honour."""
    name = mission.model.drivers.backend
    own = mission.backend.Options
    problems: list[str] = []
    if not resumed:
        values: dict[str, Any] = {}
        for other, cls in _backend_option_models().items():
            given = cls.values_from(args)
            if cls is own:
                values.update(given)
            elif given:
                problems += cls.unusable(given, name)
        options = options.model_copy(update={"backend": values})
    try:
        problems += own.model_validate(options.backend).problems(list(mission.states))
    except ValidationError as exc:
        problems.append(f"liverfsm run: {one_line(exc)}")
    return options, problems


def _backend_option_models() -> dict[str, Any]:
    """Backend name -> its options model (the ``liverfsm.backend_options`` group; a broken one is skipped)."""
    registry = backend_options_registry()
    out = {}
    for name in registry.names():
        try:
            out[name] = registry.get(name)
        except RegistryError as exc:
            print(f"liverfsm: options of backend {name!r} unavailable: {exc}", file=sys.stderr)
    return out


def cmd_validate(args: argparse.Namespace) -> int:
    try:
        mission = load_mission(args.mission, list(args.set or []), backend_override=args.backend)
    except SourceError as exc:
        return _print_problems(exc)
    _say(f"{args.mission}: ok ({len(mission.states)} states, initial {mission.model.initial}, safe state {mission.model.safe_state})")
    return 0


def cmd_graph(args: argparse.Namespace) -> int:
    try:
        mission = load_mission(args.mission, list(args.set or []))
    except SourceError as exc:
        return _print_problems(exc)
    sys.stdout.write(to_mermaid(mission) if args.format == "mermaid" else to_dot(mission))
    return 0


def _type_name(annotation: Any) -> str:
    """``int``, ``'a' | 'b'``, ``float | None``, ``MotionParams``: readable, not typing's repr."""
    import typing

    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(annotation))
    if origin is not None:
        args = ", ".join(_type_name(a) for a in typing.get_args(annotation))
        name = getattr(origin, "__name__", str(origin))
        return args.replace(", ", " | ") if name in ("Union", "UnionType") else f"{name}[{args}]"
    return getattr(annotation, "__name__", str(annotation)).replace("NoneType", "None")


def _bounds(metadata: list[Any]) -> str:
    symbols = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    out = []
    for m in metadata:
        for attr, sym in symbols.items():
            value = getattr(m, attr, None)
            if value is not None:
                out.append(f"{sym} {value}")
    return ", ".join(out)


def _field_rows(model: type[BaseModel], prefix: str = "") -> list[str]:
    """One line per param (nested models flattened to dotted names, as --set spells them)."""
    rows = []
    for name, field in model.model_fields.items():
        default = "required" if field.is_required() else field.get_default(call_default_factory=True)
        if isinstance(default, BaseModel):
            rows.append(f"      {prefix}{name}: {type(default).__name__}  {field.description or ''}".rstrip())
            rows.extend(_field_rows(type(default), f"{prefix}{name}."))
            continue
        bounds = _bounds(field.metadata)
        shown = "required" if default == "required" else repr(default)
        rows.append(f"      {prefix}{name}: {_type_name(field.annotation)} = {shown}{'  [' + bounds + ']' if bounds else ''}  {field.description or ''}".rstrip())
    return rows


def _plugins(refs: list[str]) -> tuple[list[tuple[str, type[Any]]], list[str]]:
    """(name or reference, class) for ``refs`` (every registered plugin when empty), and what did not load.

    A ``module:Class`` reference resolves as in a mission file kept in the current folder.
    """
    registry = state_registry(base_dir=Path.cwd())
    found, failed = [], []
    for name in refs or registry.names():
        try:
            found.append((name, registry.get(name)))
        except RegistryError as exc:
            failed.append(f"{name}: cannot load ({exc})")
    return found, failed


def cmd_states(args: argparse.Namespace) -> int:
    found, failed = _plugins(list(args.plugin or []))
    for line in failed:
        print(line, file=sys.stderr if args.plugin else sys.stdout)
    for name, cls in found:
        print(f"{name}  ({cls.__module__}:{cls.__qualname__})")
        if cls.description or cls.__doc__:
            print(f"    {(cls.description or (cls.__doc__ or '').strip().splitlines()[0])}")
        print(f"    outcomes: {', '.join(cls.outcomes)}")
        if cls.reads or cls.writes:
            print(f"    reads: {', '.join(cls.reads) or '-'}; writes: {', '.join(cls.writes) or '-'}")
        if cls.requires:
            print(f"    requires: {', '.join(cls.requires)}")
        rows = _field_rows(cls.Params)
        print("    params:" + ("" if rows else " none"))
        for row in rows:
            print(row)
    return EXIT_BAD_INPUT if args.plugin and failed else 0


def mission_schema(refs: Sequence[str] = ()) -> dict[str, Any]:
    """JSON Schema of a mission file, with each plugin's params under an if/then on ``plugin``.

    ``refs`` (``module:Class``) add the params of plugins that are not registered.
    """
    schema = Mission.model_json_schema()
    defs = schema.setdefault("$defs", {})
    rules = []
    names = []
    found, _ = _plugins([])
    more = [r for r in refs if r not in {n for n, _ in found}]
    extra, failed = _plugins(more) if more else ([], [])
    if failed:
        raise RegistryError("; ".join(failed))
    for name, cls in found + extra:
        if ":" not in name:
            names.append(name)
        params = cls.Params.model_json_schema(ref_template="#/$defs/{model}")
        defs.update(params.pop("$defs", {}))
        rules.append({"if": {"properties": {"plugin": {"const": name}}, "required": ["plugin"]}, "then": {"properties": {"params": params}}})
    state_def = defs["StateSpec"]
    state_def["allOf"] = rules
    state_def["properties"]["plugin"] = {
        "anyOf": [{"enum": names}, {"type": "string", "pattern": r"^[\w.]+:[\w.]+$"}, {"type": "null"}],
        "description": "plugin name or module:Class",
    }
    schema["title"] = "liverfsm mission"
    return schema


def cmd_schema(args: argparse.Namespace) -> int:
    try:
        schema = mission_schema(list(args.plugin or []))
    except RegistryError as exc:
        print(f"liverfsm schema: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(json.dumps(schema, indent=2))
    return 0


def _add_mission_args(p: argparse.ArgumentParser, mission_optional: bool = False) -> None:
    p.add_argument("mission", nargs="?" if mission_optional else None, help="mission YAML file")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a mission value (dotted path, YAML value); repeatable")
    p.add_argument("--backend", choices=None, help="driver backend (sim | hardware | ...), overrides drivers.backend")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="liverfsm", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run a mission")
    _add_mission_args(p, mission_optional=True)
    for name, options_model in _backend_option_models().items():  # the sim's --seed, --profile, --fault
        options_model.add_arguments(p.add_argument_group(f"{name} backend options"))
    p.add_argument("--out", help="run directory (default logs/<mission>-<UTC time>)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a run after its last completed state")
    p.add_argument("--autonomy", choices=["supervised", "full"], default="supervised", help="supervised: states marked approve wait for the operator")
    p.add_argument("--no-record", action="store_true", help="do not write run.rrd")
    p.add_argument("--viewer", default=None, help="stream live: 'spawn' or a rerun gRPC address")
    p.add_argument("--quiet", action="store_true", help="no live lines and no closing summary: only the run's one-line result")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("validate", help="check a mission without running it")
    _add_mission_args(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("graph", help="draw a mission's state machine")
    _add_mission_args(p)
    p.add_argument("--format", choices=["mermaid", "dot"], default="mermaid")
    p.set_defaults(func=cmd_graph)

    p = sub.add_parser("states", help="list state plugins with outcomes and params")
    p.add_argument("plugin", nargs="*", help="only these: plugin names or module:Class (from the current folder too)")
    p.set_defaults(func=cmd_states)

    p = sub.add_parser("schema", help="print the JSON Schema of mission files")
    p.add_argument("plugin", nargs="*", help="module:Class plugins to add to the registered ones (from the current folder too)")
    p.set_defaults(func=cmd_schema)

    add_review_parser(sub)

    for ep in command_entry_points():
        try:
            ep.load()(sub)
        except ImportError as exc:  # an extra not installed: say so when the command is used, not at every start
            _add_unavailable_command(sub, ep.name, exc)
        except Exception as exc:  # a broken add-on must not break the core commands
            print(f"liverfsm: command {ep.name!r} unavailable: {exc}", file=sys.stderr)
    return parser


def _add_unavailable_command(sub: argparse._SubParsersAction, name: str, exc: ImportError) -> None:
    """A command whose optional packages are missing: listed, and explained when invoked."""
    reason = f"needs a package this install lacks ({exc}): ./install.sh, or pip install 'liverfsm[all]'"
    p = sub.add_parser(name, help=f"(unavailable: {reason})", add_help=False, prefix_chars="\x1f")  # every argument is "rest"
    p.add_argument("rest", nargs="*")

    def unavailable(args: argparse.Namespace) -> int:
        print(f"liverfsm {name}: {reason}", file=sys.stderr)
        return EXIT_FAILURE

    p.set_defaults(func=unavailable)


def _exit_past_abandoned_states(code: int) -> None:
    """Exit now with ``code`` if a state's worker was abandoned (it ignored its cancel) and still runs.

    Interpreter shutdown would kill that daemon thread inside whatever native code it is in
    (ITK, torch): glibc aborts with "FATAL: exception not rethrown" and the process dies of
    SIGABRT instead of exiting 143 after a SIGTERM; a recording stuck in rerun's shutdown would
    hang the exit. Every run file is finalized by now.
    """
    stuck = ("state-", "recorder-close")  # a state's worker; a recording that did not close in time
    if any(t.daemon and t.is_alive() and t.name.startswith(stuck) for t in threading.enumerate()):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
        if argv is None:  # run as the program, not called from Python
            _exit_past_abandoned_states(code)
        return code
    except SourceError as exc:
        return _print_problems(exc)
    except (FileNotFoundError, ValueError, RecursionError) as exc:
        if args.debug:
            raise
        print(f"liverfsm {args.command}: {one_line(exc)[:300]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:
        _silence_stdout()
        return 0
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if args.debug:
            raise
        print(f"liverfsm {args.command}: {type(exc).__name__}: {exc} (run with --debug for the traceback)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
