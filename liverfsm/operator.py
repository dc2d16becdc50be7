"""Operator approval, as FlexBE's autonomy levels: a state marked ``approve`` waits for a yes."""

from __future__ import annotations

import sys
from typing import Protocol, TextIO


class Operator(Protocol):
    def approve(self, state: str, description: str) -> bool:
        """True to enter ``state``; False aborts to the safe state."""


class TerminalOperator:
    """Asks on the terminal; anything but y/yes declines."""

    def __init__(self, stdin: TextIO | None = None, stdout: TextIO | None = None) -> None:
        self.stdin = stdin or sys.stdin
        self.stdout = stdout or sys.stdout

    def approve(self, state: str, description: str) -> bool:
        what = f" ({description})" if description else ""
        self.stdout.write(f"Operator: enter state {state}{what}? [y/N] ")
        self.stdout.flush()
        answer = self.stdin.readline()
        return answer.strip().lower() in ("y", "yes")


class AutoApprove:
    """``--autonomy full``: every state is entered without asking."""

    def approve(self, state: str, description: str) -> bool:
        return True
