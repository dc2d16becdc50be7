"""``liverfsm typecheck FILE...``: mypy over a user's plugin modules together with liverfsm.

A plugin's params, its ``ctx.require(Rig)`` and the driver calls are typed; this checks a
state module (or a watchdog) against them and reports the errors in the user's files only:
in a source checkout with the pydantic plugin and liverfsm's own ``[tool.mypy]`` settings, in
an ordinary install (no pyproject beside the package) with mypy's defaults or the user's config.

In a source checkout (the editable install ``install.sh`` makes) the folders install under
other package names (pyproject's ``package-dir``: states/ is ``liverfsm.states``, drivers/ is
``liverfsm.drivers``), which mypy cannot see through the editable install, so every package
file is handed to mypy with the module name it has when installed; ``tests/test_typing.py``
checks the package itself this way. A user's file is named by its stem, as a mission finds a
module beside it (``plugin: hover:Hover`` -> ``hover.py``), or ``FILE:module.name``.

Exit status: 0 no error, 1 errors (printed as ``file:line: error: ...``), 2 bad input or
mypy missing (the ``test`` extra).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import liverfsm

# Where the source checkout lies: the folder above the liverfsm package, if it holds the pyproject.
SOURCE_ROOT = Path(liverfsm.__file__).resolve().parents[1]
CHECKED = ("liverfsm", "states", "drivers")


def installed_modules(repo: Path = SOURCE_ROOT) -> list[tuple[Path, str]]:
    """(file, module name) for every .py file under CHECKED, named as pyproject's package-dir installs it."""
    package_dir = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    folders = {folder: package for package, folder in package_dir.items()}
    out = []
    for top in CHECKED:
        for path in sorted((repo / top).rglob("*.py")):
            rel = path.relative_to(repo)
            folder = str(rel.parent)
            while folder not in folders:  # a folder without its own package-dir entry (liverfsm/vision)
                folder, _, _ = folder.rpartition("/")
            rest = [*rel.parent.relative_to(folder).parts, path.stem]
            name = ".".join([folders[folder], *(p for p in rest if p not in (".",))])
            out.append((path, name.removesuffix(".__init__")))
    return out


def mypy_errors(repo: Path = SOURCE_ROOT, extra: list[tuple[Path, str]] | None = None) -> list[str]:
    """Every line mypy reports (errors and their notes) over the package and ``extra``, paths relative to ``repo``.

    ``extra``: more (file, module name) to check with the package (a user's plugin module).
    Raises ImportError when mypy is not installed.
    """
    from mypy import build
    from mypy.main import process_options
    from mypy.modulefinder import BuildSource

    _, options = process_options(["--config-file", str(repo / "pyproject.toml"), "-c", "pass"])
    options.cache_dir = str(repo / ".mypy_cache")
    sources = [BuildSource(str(path), name) for path, name in installed_modules(repo) + list(extra or [])]
    try:
        result = build.build(sources, options)
    except Exception as exc:  # mypy's CompileError: a blocking error (a syntax error) stops the whole check
        messages = getattr(exc, "messages", None)
        if messages is None:
            raise
        return list(messages)
    return [line.replace(str(repo) + "/", "") for line in result.errors]


def parse_target(text: str) -> tuple[Path, str]:
    """``FILE`` or ``FILE:module.name`` -> (resolved file, module name); ValueError when not a .py file."""
    file, sep, module = text.rpartition(":")
    if not sep or Path(text).exists():
        file, module = text, ""
    path = Path(file).resolve()
    if path.suffix != ".py" or not path.is_file():
        raise ValueError(f"{text}: not a Python file")
    name = module or path.stem
    if not name.replace(".", "_").isidentifier():
        raise ValueError(f"{text}: {name!r} is not a module name (give FILE:module.name)")
    return path, name


def user_errors(targets: list[tuple[Path, str]]) -> list[str]:
    """mypy's lines about the user's files only (the package itself is checked by its own tests)."""
    in_checkout = (SOURCE_ROOT / "pyproject.toml").is_file() and (SOURCE_ROOT / "states").is_dir()
    if in_checkout:
        lines = mypy_errors(SOURCE_ROOT, targets)
    else:  # an ordinary install: mypy finds liverfsm in site-packages by itself, with the user's own mypy settings
        from mypy import api

        out, err, _ = api.run([*(str(p) for p, _ in targets)])
        lines = [*out.splitlines(), *err.splitlines()]
    files = {p for p, _ in targets}
    return [line for line in lines if _reported_file(line) in files]


def _reported_file(line: str) -> Path | None:
    """The file a mypy line is about, resolved (mypy prints paths relative to the current folder, ours to the checkout)."""
    name = line.split(":", 1)[0]
    if not name.endswith(".py"):
        return None
    path = Path(name)
    if not path.is_absolute():
        path = SOURCE_ROOT / path if (SOURCE_ROOT / path).exists() else Path.cwd() / path
    return path.resolve()


def cmd_typecheck(args: argparse.Namespace) -> int:
    try:
        targets = [parse_target(t) for t in args.files]
    except ValueError as exc:
        print(f"liverfsm typecheck: {exc}", file=sys.stderr)
        return 2
    try:
        lines = user_errors(targets)
    except ImportError:
        print("liverfsm typecheck: mypy is not installed: pip install 'liverfsm[test]' (install.sh installs it)", file=sys.stderr)
        return 2
    for line in lines:
        print(line)
    n = sum(": error:" in line for line in lines)
    print(f"typecheck: {n} error(s) in {len(targets)} file(s)", file=sys.stderr)
    return 1 if n else 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("typecheck", help="mypy over your plugin modules against liverfsm's types")
    p.add_argument("files", nargs="+", metavar="FILE[:module]", help="a .py file (module name: its stem, or give FILE:module.name)")
    p.set_defaults(func=cmd_typecheck)
