"""Guards: a small expression language over context values, parsed and never ``eval``ed.

Grammar (lowest precedence first)::

    expr    := or
    or      := and ("or" and)*
    and     := not ("and" not)*
    not     := "not" not | compare
    compare := sum (("==" | "!=" | "<" | "<=" | ">" | ">=") sum)?
    sum     := term (("+" | "-") term)*
    term    := unary (("*" | "/") unary)*
    unary   := "-" unary | atom
    atom    := NUMBER | STRING | "true" | "false" | "none" | "ctx" ("." NAME)+ | "(" expr ")"

``ctx.key.field`` reads a context key, then attributes of pydantic models or keys of
mappings. Names starting with an underscore are refused, so a guard cannot reach
Python internals.
"""

from __future__ import annotations

import operator
import re
from dataclasses import dataclass
from typing import Any, Callable, Union

_TOKEN = re.compile(
    r"\s*(?:(?P<number>\d+(?:\.\d*)?(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?)"
    r"|(?P<string>'[^']*'|\"[^\"]*\")"
    r"|(?P<op>==|!=|<=|>=|<|>|\+|-|\*|/|\(|\)|\.)"
    r"|(?P<name>[A-Za-z_][A-Za-z0-9_]*))"
)

_COMPARE: dict[str, Callable[[Any, Any], bool]] = {
    "==": operator.eq,
    "!=": operator.ne,
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
}
_ARITH: dict[str, Callable[[Any, Any], Any]] = {
    "+": operator.add,
    "-": operator.sub,
    "*": operator.mul,
    "/": operator.truediv,
}


class GuardError(ValueError):
    """A guard that does not parse, or that cannot be evaluated on the context."""


@dataclass(frozen=True)
class Const:
    value: Any


@dataclass(frozen=True)
class Ref:
    path: tuple[str, ...]  # ("key", "field", ...)


@dataclass(frozen=True)
class Unary:
    op: str
    operand: "Node"


@dataclass(frozen=True)
class Binary:
    op: str
    left: "Node"
    right: "Node"


Node = Union[Const, Ref, Unary, Binary]


def _tokenize(text: str) -> list[tuple[str, str]]:
    tokens: list[tuple[str, str]] = []
    pos = 0
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            raise GuardError(f"unexpected character {text[pos:].lstrip()[:1]!r} at column {pos + 1}")
        kind = m.lastgroup
        assert kind is not None
        tokens.append((kind, m.group(kind)))
        pos = m.end()
    return tokens


class _Parser:
    def __init__(self, text: str) -> None:
        self.tokens = _tokenize(text)
        self.i = 0

    def peek(self) -> tuple[str, str] | None:
        return self.tokens[self.i] if self.i < len(self.tokens) else None

    def take(self, value: str | None = None) -> tuple[str, str]:
        tok = self.peek()
        if tok is None:
            raise GuardError("unexpected end of expression" + (f", expected {value!r}" if value else ""))
        if value is not None and tok[1] != value:
            raise GuardError(f"expected {value!r}, found {tok[1]!r}")
        self.i += 1
        return tok

    def at(self, *values: str) -> bool:
        tok = self.peek()
        return tok is not None and tok[1] in values and tok[0] in ("op", "name")

    def parse(self) -> Node:
        node = self.or_()
        if self.peek() is not None:
            raise GuardError(f"unexpected {self.peek()[1]!r} after a complete expression")  # type: ignore[index]
        return node

    def or_(self) -> Node:
        node = self.and_()
        while self.at("or"):
            self.take()
            node = Binary("or", node, self.and_())
        return node

    def and_(self) -> Node:
        node = self.not_()
        while self.at("and"):
            self.take()
            node = Binary("and", node, self.not_())
        return node

    def not_(self) -> Node:
        if self.at("not"):
            self.take()
            return Unary("not", self.not_())
        return self.compare()

    def compare(self) -> Node:
        node = self.sum_()
        if self.at(*_COMPARE):
            op = self.take()[1]
            node = Binary(op, node, self.sum_())
            if self.at(*_COMPARE):
                raise GuardError("chained comparisons are not supported; join them with 'and'")
        return node

    def sum_(self) -> Node:
        node = self.term()
        while self.at("+", "-"):
            op = self.take()[1]
            node = Binary(op, node, self.term())
        return node

    def term(self) -> Node:
        node = self.unary()
        while self.at("*", "/"):
            op = self.take()[1]
            node = Binary(op, node, self.unary())
        return node

    def unary(self) -> Node:
        if self.at("-"):
            self.take()
            return Unary("-", self.unary())
        return self.atom()

    def atom(self) -> Node:
        kind, value = self.take()
        if kind == "number":
            return Const(float(value) if any(c in value for c in ".eE") else int(value))
        if kind == "string":
            return Const(value[1:-1])
        if value == "(":
            node = self.or_()
            self.take(")")
            return node
        if kind == "name":
            if value in ("true", "false"):
                return Const(value == "true")
            if value == "none":
                return Const(None)
            if value == "ctx":
                path: list[str] = []
                while self.at("."):
                    self.take()
                    k, name = self.take()
                    if k != "name":
                        raise GuardError(f"expected a name after '.', found {name!r}")
                    if name.startswith("_"):
                        raise GuardError(f"names starting with '_' are not allowed: {name!r}")
                    path.append(name)
                if not path:
                    raise GuardError("'ctx' must be followed by '.key'")
                return Ref(tuple(path))
            raise GuardError(f"unknown name {value!r}: context values are read as ctx.<key>")
        raise GuardError(f"unexpected {value!r}")


@dataclass(frozen=True)
class Guard:
    """A parsed guard: ``Guard.parse(text).evaluate(lookup)``."""

    text: str
    tree: Node

    @classmethod
    def parse(cls, text: str) -> "Guard":
        if not text.strip():
            raise GuardError("empty guard")
        return cls(text, _Parser(text).parse())

    def keys(self) -> set[str]:
        """The context keys the guard reads (for the mission's read-before-write check)."""
        found: set[str] = set()

        def walk(node: Node) -> None:
            if isinstance(node, Ref):
                found.add(node.path[0])
            elif isinstance(node, Unary):
                walk(node.operand)
            elif isinstance(node, Binary):
                walk(node.left)
                walk(node.right)

        walk(self.tree)
        return found

    def evaluate(self, lookup: Callable[[str], Any]) -> bool:
        """Evaluate with ``lookup(key)`` giving context values; the result must be a bool."""
        value = _eval(self.tree, lookup)
        if not isinstance(value, bool):
            raise GuardError(f"guard {self.text!r} gave {value!r}, not true/false")
        return value


def _eval(node: Node, lookup: Callable[[str], Any]) -> Any:
    if isinstance(node, Const):
        return node.value
    if isinstance(node, Ref):
        value = lookup(node.path[0])
        for name in node.path[1:]:
            if isinstance(value, dict):
                if name not in value:
                    raise GuardError(f"ctx.{'.'.join(node.path)}: no key {name!r}")
                value = value[name]
            elif hasattr(value, name):
                value = getattr(value, name)
            else:
                raise GuardError(f"ctx.{'.'.join(node.path)}: no field {name!r}")
        return value
    if isinstance(node, Unary):
        operand = _eval(node.operand, lookup)
        return (not _truth(operand)) if node.op == "not" else -operand
    if node.op == "and":
        return _truth(_eval(node.left, lookup)) and _truth(_eval(node.right, lookup))
    if node.op == "or":
        return _truth(_eval(node.left, lookup)) or _truth(_eval(node.right, lookup))
    left, right = _eval(node.left, lookup), _eval(node.right, lookup)
    try:
        if node.op in _COMPARE:
            return bool(_COMPARE[node.op](left, right))
        return _ARITH[node.op](left, right)
    except (TypeError, ZeroDivisionError) as exc:
        raise GuardError(f"cannot compute {left!r} {node.op} {right!r}: {exc}") from None


def _truth(value: Any) -> bool:
    if not isinstance(value, bool):
        raise GuardError(f"{value!r} is not true/false")
    return value
