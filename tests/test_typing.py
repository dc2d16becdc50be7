"""mypy, with the pydantic plugin and pyproject.toml's ``[tool.mypy]``, over liverfsm/, states/ and drivers/.

The folders install under other package names (pyproject's ``package-dir``: states/ is
``liverfsm.states``, drivers/ is ``liverfsm.drivers``), which mypy cannot see through the
editable install, so each file is handed to mypy with the module name it has when installed.
Run as a script (``python tests/test_typing.py``) it prints every error and exits 1 on any.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CHECKED = ("liverfsm", "states", "drivers")


def installed_modules(repo: Path = REPO) -> list[tuple[Path, str]]:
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


def mypy_errors(repo: Path = REPO, extra: list[tuple[Path, str]] | None = None) -> list[str]:
    """Every line mypy reports (errors and their notes), file paths relative to ``repo``.

    ``extra``: more (file, module name) to check with the package (a user's plugin module).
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


def test_installed_module_names() -> None:
    names = dict((path.relative_to(REPO).as_posix(), name) for path, name in installed_modules())
    assert names["states/contact.py"] == "liverfsm.states.contact"
    assert names["drivers/sim/backend.py"] == "liverfsm.drivers.sim.backend"
    assert names["liverfsm/vision/register.py"] == "liverfsm.vision.register"
    assert names["drivers/__init__.py"] == "liverfsm.drivers"


@pytest.mark.slow
def test_mypy_reports_no_errors() -> None:
    lines = mypy_errors()
    errors = [line for line in lines if ": error:" in line]
    assert not errors, f"mypy: {len(errors)} errors\n" + "\n".join(lines)


if __name__ == "__main__":
    found = mypy_errors()
    print("\n".join(found))
    n = sum(": error:" in line for line in found)
    print(f"mypy: {n} errors")
    sys.exit(1 if n else 0)
