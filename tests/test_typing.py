"""mypy, with the pydantic plugin and pyproject.toml's ``[tool.mypy]``, over liverfsm/, states/ and drivers/.

The folders install under other package names, which mypy cannot see through the editable
install: liverfsm/typecheck.py hands each file to mypy with its installed module name (the same
code ``liverfsm typecheck`` runs on a user's plugin).
Run as a script (``python tests/test_typing.py``) it prints every error and exits 1 on any.
"""

from __future__ import annotations

import sys

import pytest

from liverfsm.typecheck import CHECKED, SOURCE_ROOT, installed_modules, mypy_errors

REPO = SOURCE_ROOT
__all__ = ["CHECKED", "REPO", "installed_modules", "mypy_errors"]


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
