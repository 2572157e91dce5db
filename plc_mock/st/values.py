"""The values the ST compiler works with: an expression's Python code with its ST type
(:class:`X`), the type predicates and constants, and the arithmetic and conversion rules
of TwinCAT (integer wrap-around to the type, REAL rounded to float32, truncating ``/`` and
``MOD``), shared by the expression, statement and built-in stages.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, TypeGuard

from .types import (
    ELEMENTARY,
    ArrayType,
    ElementaryType,
    OpaqueType,
    StType,
)

LIT_INT = ElementaryType("ANY_INT", "q", 8, "int", 0, True)
LIT_REAL = ElementaryType("ANY_REAL", "d", 8, "real", 0, True)
BOOL = ELEMENTARY["BOOL"]
TIME = ELEMENTARY["TIME"]
LREAL = ELEMENTARY["LREAL"]
REAL = ELEMENTARY["REAL"]
DINT = ELEMENTARY["DINT"]
LINT = ELEMENTARY["LINT"]
ULINT = ELEMENTARY["ULINT"]
STRING = ELEMENTARY["STRING"]
AXIS_REF = OpaqueType("AXIS_REF", lambda: None)


@dataclass
class X:
    """A compiled expression: Python code, its ST type, and its value when constant."""

    code: str
    type: StType
    const: Any = None
    load: bool = False          # a plain read of a variable of exactly ``type``
    lvalue: bool = False
    wide: bool = False          # an integer intermediate that may lie outside ``type``'s range


_NUMERIC_KINDS = ("int", "real")


def is_int(t: StType) -> TypeGuard[ElementaryType]:
    return isinstance(t, ElementaryType) and t.kind == "int"


def is_real(t: StType) -> TypeGuard[ElementaryType]:
    return isinstance(t, ElementaryType) and t.kind == "real"


def is_time(t: StType) -> TypeGuard[ElementaryType]:
    return isinstance(t, ElementaryType) and t.kind == "time"


def is_bool(t: StType) -> bool:
    return t is BOOL


def is_string(t: StType) -> TypeGuard[ElementaryType]:
    return isinstance(t, ElementaryType) and t.kind == "string"


def wrap_code(code: str, t: ElementaryType) -> str:
    if t.signed:
        half = 1 << (t.bits - 1)
        return f"((({code}) + {half:#x} & {t.mask:#x}) - {half:#x})"
    return f"(({code}) & {t.mask:#x})"


def _round_half_away(value: float) -> int:
    return int(math.floor(value + 0.5)) if value >= 0 else -int(math.floor(-value + 0.5))


_CONV = re.compile(r"^([A-Z]+)_TO_([A-Z]+)$")


def is_numeric(t: StType) -> TypeGuard[ElementaryType]:
    return isinstance(t, ElementaryType) and t.kind in _NUMERIC_KINDS


def same_type(a: StType, b: StType) -> bool:
    """The very same type (arrays: same bounds and the same element type)."""
    if a is b:
        return True
    if isinstance(a, ArrayType) and isinstance(b, ArrayType):
        return a.lo == b.lo and a.hi == b.hi and same_type(a.elem, b.elem)
    return False


def _width(x: X) -> int:
    """Bits an integer operand may need: its type's, or a literal's own."""
    if x.type is LIT_INT:
        return 32 if x.const is not None and -(1 << 31) <= x.const < 1 << 32 else 64
    assert is_int(x.type)  # integer operands only
    return x.type.bits


def _arith_type(ta: ElementaryType, tb: ElementaryType) -> ElementaryType:
    """The declared type of an integer operation: the larger operand type (a literal takes
    the other's; of two as wide, the signed one)."""
    if ta is LIT_INT or ta is tb:
        return tb
    if tb is LIT_INT:
        return ta
    if ta.bits != tb.bits:
        return ta if ta.bits > tb.bits else tb
    return ta if ta.signed else tb


def _unsigned(x: X, other: StType) -> bool:
    """An operand counts as unsigned if its type is (a literal: if the other operand's is)."""
    assert is_int(x.type) and is_int(other)  # integer operands only
    if x.type is LIT_INT:
        return other is not LIT_INT and not other.signed and (x.const is None or x.const >= 0)
    return not x.type.signed


def _as_real32(x: X) -> X:
    """An operand of a REAL operation as the float32 it is converted to."""
    if x.const is not None:
        return X(repr(_f32(float(x.const))), REAL, _f32(float(x.const)))
    if x.type is REAL:
        return x
    return X(f"_f32({x.code})", REAL)


def _f32(value: float) -> float:
    from .types import f32

    return f32(value)


def _idiv_py(a: int, b: int) -> int:
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


def _imod_py(a: int, b: int) -> int:
    return a - b * _idiv_py(a, b)


def convert(value: X, src: ElementaryType, dst: ElementaryType) -> X:
    """X_TO_Y: integers wrap, REAL -> integer rounds half away from zero (TwinCAT). A 64-bit
    intermediate is first cut to the source type X (the way to force a truncation)."""
    code, const = value.code, value.const
    if value.wide and src.kind == "int":
        code = wrap_code(code, src)
        const = None if const is None else src.wrap(const)
    if dst.kind == "bool":
        return X(f"({code} != 0)", BOOL, None if const is None else const != 0)
    if dst.kind == "string":
        return X(f"_to_string({code})", STRING, None)
    if dst.kind in ("int", "time"):
        if src.kind == "real":
            inner = f"_round({code})"
            if const is not None:
                const = _round_half_away(const)
        elif src.kind == "bool":
            inner = f"int({code})"
        elif src.kind == "time" and dst.kind == "time":
            factor = src.time_unit_ns / dst.time_unit_ns
            inner = f"({code} * {int(factor)})" if factor >= 1 else f"({code} // {int(1 / factor)})"
            if const is not None:
                const = int(const * factor)
        else:
            inner = code
        result_const = None if const is None else dst.wrap(int(const))
        return X(wrap_code(inner, dst), dst, result_const)
    # to REAL / LREAL
    inner = f"float({code})"
    if dst.size == 4:
        inner = f"_f32({inner})"
    real_const = None if const is None else float(const)
    if real_const is not None and dst.size == 4:
        real_const = _f32(real_const)
    return X(inner, dst, real_const)
