"""Declarations of a compiled project: source locations, variables, function blocks,
methods and functions, and the scope that resolves a name inside one POU body.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .types import (
    ADST_BIGTYPE,
    StType,
    py_name,
)

if TYPE_CHECKING:
    from .compiler import Compiler


@dataclass(frozen=True)
class Where:
    file: str
    line: int

    def __str__(self) -> str:
        return f"{self.file}:{self.line}"


def where_of(node: Any, fallback: Where) -> Where:
    meta = getattr(node, "meta", None)
    line = getattr(meta, "line", None)
    return Where(fallback.file, line) if line else fallback


@dataclass
class VarDecl:
    name: str
    direction: str            # in | out | inout | var | temp | inst | const | ret
    type: StType
    init: Any = None          # blark initial value expression (or None)
    where: Where | None = None
    comment: str = ""

    @property
    def attr(self) -> str:
        return py_name(self.name)


class FbType(StType):
    """A FUNCTION_BLOCK or PROGRAM (user-written or built in): no memory image."""

    def __init__(self, name: str, kind: str, builtin: type | None = None) -> None:
        self.name = name
        self.kind = kind          # function_block | program | builtin
        self.size = None
        self.align = 1
        self.ads_type = ADST_BIGTYPE
        self.vars: dict[str, VarDecl] = {}
        self.methods: dict[str, Any] = {}      # lower name -> MethodInfo
        self.base: FbType | None = None
        self.builtin = builtin
        self.py_class = f"_c_{name}"

    def lookup(self, name: str) -> VarDecl | None:
        """The variable ``name`` of this block or the nearest base it EXTENDS."""
        return self._inherited("vars", name)

    def lookup_method(self, name: str) -> Any:
        """The MethodInfo of ``name`` in this block or the nearest base it EXTENDS."""
        return self._inherited("methods", name)

    def _inherited(self, table: str, name: str) -> Any:
        t: FbType | None = self
        while t is not None:
            found = getattr(t, table).get(name.lower())
            if found is not None:
                return found
            t = t.base
        return None

    def default(self) -> Any:
        raise TypeError("function block instances are built by generated code")


@dataclass
class MethodInfo:
    name: str
    owner: FbType
    inputs: list[VarDecl]
    return_type: StType | None
    node: Any = None
    impl: Any = None
    where: Where | None = None
    temps: list[VarDecl] = field(default_factory=list)
    instance_vars: list[VarDecl] = field(default_factory=list)


@dataclass
class FunctionInfo:
    name: str
    inputs: list[VarDecl]
    return_type: StType
    node: Any = None
    impl: Any = None
    where: Where | None = None
    temps: list[VarDecl] = field(default_factory=list)


class Emitter:
    """Python source lines with the ST location each one came from."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.origin: list[Where | None] = []

    def emit(self, depth: int, text: str, where: Where | None = None) -> None:
        self.lines.append("    " * depth + text)
        self.origin.append(where)


class Scope:
    """Name resolution inside one POU body (or a GVL initialiser)."""

    def __init__(self, compiler: Compiler, fb: FbType | None, locals_: dict[str, VarDecl],
                 self_code: str = "self") -> None:
        self.c = compiler
        self.fb = fb
        self.locals = locals_
        self.self_code = self_code
        self.tmp = 0

    def new_tmp(self) -> str:
        self.tmp += 1
        return f"_t{self.tmp}"


def all_vars(fb: FbType) -> list[VarDecl]:
    found: list[VarDecl] = []
    t: FbType | None = fb
    while t is not None:
        found.extend(t.vars.values())
        t = t.base
    return found
