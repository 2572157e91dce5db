"""The standard functions the project's ST calls (IEC 61131-3 and the Tc2 libraries it
uses): each compiles its call into Python code with its result type, checked as TwinCAT
checks it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from blark import transform as tf

from .stdlib import EXT_SET_POINT_GEN_FEED_VARS
from .types import (
    ELEMENTARY,
    ArrayType,
    ElementaryType,
    EnumType,
    StructType,
    StType,
)
from .values import (
    AXIS_REF,
    BOOL,
    DINT,
    LIT_INT,
    LIT_REAL,
    LREAL,
    REAL,
    STRING,
    X,
    is_bool,
    is_int,
    is_numeric,
    is_real,
    is_string,
    is_time,
    wrap_code,
)

if TYPE_CHECKING:
    from .expressions import ExprCompiler

__all__ = ["BUILTIN_FUNCTIONS"]


def _args(ex: ExprCompiler, fname: str, positional: list[X], named: dict, count: int
          ) -> list[X]:
    values = list(positional) + [ex.expr(v) for _n, v in named.values()]
    if len(values) != count:
        raise ex.error(f"{fname} takes {count} arguments")
    return values


def _math1(fn_name: str, py: str) -> Callable:
    def handler(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
        (a,) = _args(ex, fname, positional, named, 1)
        if not is_numeric(a.type):
            raise ex.error(f"{fname} of {a.type.name}")
        t = a.type if is_real(a.type) and a.type is not LIT_REAL else LREAL
        if t is REAL:
            return X(f"_f32({py}({a.code}))", t)
        return X(f"{py}({a.code})", t)
    return handler


def _abs(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    (a,) = _args(ex, fname, positional, named, 1)
    if not is_numeric(a.type):
        raise ex.error(f"ABS of {a.type.name}")
    return X(f"abs({a.code})", a.type, None if a.const is None else abs(a.const), wide=a.wide)


def _minmax(py: str) -> Callable:
    def handler(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
        values = list(positional) + [ex.expr(v) for _n, v in named.values()]
        if len(values) < 2:
            raise ex.error(f"{fname} takes at least two arguments")
        t = _common(ex, fname, values)
        return X(f"{py}({', '.join(v.code for v in values)})", t,
                 wide=any(v.wide for v in values))
    return handler


def _common(ex: ExprCompiler, fname: str, values: list[X]) -> StType:
    types = [v.type for v in values]
    if all(is_time(t) for t in types):
        return types[0]
    if all(is_numeric(t) for t in types):
        if any(is_real(t) for t in types):
            return LREAL if LREAL in types or all(t in (LIT_REAL, LIT_INT) for t in types) \
                else REAL
        typed = [t for t in types if is_int(t) and t is not LIT_INT]  # no REAL: all integers
        result = typed[0] if typed else LIT_INT
        for t in typed[1:]:
            result = ex._int_result(result, t)
        return result
    raise ex.error(f"{fname} of {', '.join(t.name for t in types)}")


def _limit(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    if named:
        values = [ex.expr(named[k][1]) for k in ("mn", "in", "mx") if k in named]
        values = list(positional) + values
    else:
        values = positional
    if len(values) != 3:
        raise ex.error("LIMIT takes MN, IN, MX")
    mn, value, mx = values
    t = _common(ex, fname, values)
    return X(f"min(max({value.code}, {mn.code}), {mx.code})", t,
             wide=any(v.wide for v in values))


def _sel(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    g, in0, in1 = _args(ex, fname, positional, named, 3)
    if not is_bool(g.type):
        raise ex.error("SEL needs a BOOL selector")
    t = in0.type if in0.type is in1.type else _common(ex, fname, [in0, in1])
    return X(f"({in1.code} if {g.code} else {in0.code})", t, wide=in0.wide or in1.wide)


def _trunc(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    (a,) = _args(ex, fname, positional, named, 1)
    if not is_real(a.type):
        raise ex.error("TRUNC of a non-REAL")
    return X(wrap_code(f"int({a.code})", DINT), DINT)


def _expt(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    a, b = _args(ex, fname, positional, named, 2)
    return ex._arith("**", a, b)


def _concat(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    values = list(positional) + [ex.expr(v) for _n, v in named.values()]
    if not all(is_string(v.type) for v in values):
        raise ex.error("CONCAT of non-STRING")
    return X("(" + " + ".join(v.code for v in values) + ")", STRING)


def _sizeof(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    (a,) = _args(ex, fname, positional, named, 1)
    if a.type.size is None:
        raise ex.error(f"SIZEOF of {a.type.name}, which has no memory image")
    return X(repr(a.type.size), ELEMENTARY["UDINT"], a.type.size)


def _adr_of(ex: ExprCompiler, node: Any, what: str) -> tuple[X, int]:
    """The variable inside ``ADR(variable)`` and its size: the executor has no pointers,
    so ADR exists only as a MEMCPY argument."""
    if not (isinstance(node, tf.FunctionCall) and isinstance(node.name, tf.SimpleVariable)
            and str(node.name.name).upper() == "ADR" and len(node.parameters) == 1
            and node.parameters[0].name is None):
        raise ex.error(f"MEMCPY {what} must be ADR(variable)")
    x = ex.expr(node.parameters[0].value)
    if not x.lvalue or x.type.size is None:
        raise ex.error(f"MEMCPY {what}: ADR of something that is not a variable with a "
                       "memory image")
    return x, x.type.size


def _byte_exact_scalar(t: StType, n: int) -> bool:
    return t.size == n and (isinstance(t, EnumType) or (
        isinstance(t, ElementaryType) and t.kind in ("int", "bool")))


def _memcpy(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    if positional or set(named) != {"destaddr", "srcaddr", "n"}:
        raise ex.error("MEMCPY needs destAddr := ADR(var), srcAddr := ADR(var), n := ...")
    dst, dst_size = _adr_of(ex, named["destaddr"][1], "destAddr")
    src, src_size = _adr_of(ex, named["srcaddr"][1], "srcAddr")
    n = ex.expr(named["n"][1])
    if not isinstance(n.const, int) or not 0 < n.const <= min(dst_size, src_size):
        raise ex.error(f"MEMCPY n must be a constant of 1..{min(dst_size, src_size)} "
                       f"bytes (the smaller of destination and source)")
    if _byte_exact_scalar(dst.type, n.const) and _byte_exact_scalar(src.type, n.const):
        # Same-size integers, enums and BOOL bytes: the image of one is the value of the
        # other, read as the destination type (the fast path the gate uses every cycle).
        if dst.type is BOOL:
            value = f"{ex.c.tref(BOOL)}.from_flat(int({src.code}) & 0xFF)"
        else:
            base = dst.type.base if isinstance(dst.type, EnumType) else dst.type
            assert isinstance(base, ElementaryType)  # _byte_exact_scalar: an integer or enum
            value = wrap_code(f"int({src.code})", base)
        return X(f"{dst.code} = {value}", ELEMENTARY["UDINT"])
    call = f"{ex.c.tref(dst.type)}.memcpy({dst.code}, {ex.c.tref(src.type)}, {src.code}, {n.const})"
    if isinstance(dst.type, (StructType, ArrayType)):
        return X(call, ELEMENTARY["UDINT"])
    return X(f"{dst.code} = {call}", ELEMENTARY["UDINT"])


def _ext_set_point_gen_feed(ex: ExprCompiler, fname: str, positional: list[X], named: dict
                            ) -> X:
    """Tc2_MC2's FUNCTION MC_ExtSetPointGenFeed(Position, Velocity, Acceleration, Direction,
    Axis): every input given (the Axis is a VAR_IN_OUT), by name or in order."""
    if len(positional) + len(named) != len(EXT_SET_POINT_GEN_FEED_VARS):
        raise ex.error(f"{fname} takes Position, Velocity, Acceleration, Direction and Axis")
    codes = []
    for i, (name, tname) in enumerate(EXT_SET_POINT_GEN_FEED_VARS):
        if i < len(positional):
            value = positional[i]
        elif name.lower() in named:
            value = ex.expr(named[name.lower()][1])
        else:
            raise ex.error(f"{fname}: {name} not given")
        if tname == "AXIS_REF":
            if value.type is not AXIS_REF:
                raise ex.error(f"{fname}: Axis must be an AXIS_REF, not {value.type.name}")
            codes.append(value.code)
        else:
            codes.append(ex.coerce(value, ELEMENTARY[tname], f"input {name} of {fname}"))
    return X(f"_ext_feed({codes[4]}, {codes[0]}, {codes[1]}, {codes[2]}, {codes[3]})", BOOL)


def _system_time(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    _args(ex, fname, positional, named, 0)
    return X("_rt.system_time_100ns()", ELEMENTARY["ULINT"])


BUILTIN_FUNCTIONS: dict[str, Callable] = {
    "abs": _abs,
    "sqrt": _math1("SQRT", "_math.sqrt"),
    "sin": _math1("SIN", "_math.sin"),
    "cos": _math1("COS", "_math.cos"),
    "tan": _math1("TAN", "_math.tan"),
    "atan": _math1("ATAN", "_math.atan"),
    "exp": _math1("EXP", "_math.exp"),
    "ln": _math1("LN", "_math.log"),
    "min": _minmax("min"),
    "max": _minmax("max"),
    "limit": _limit,
    "sel": _sel,
    "trunc": _trunc,
    "expt": _expt,
    "concat": _concat,
    "f_getsystemtime": _system_time,
    "sizeof": _sizeof,
    "memcpy": _memcpy,
    "mc_extsetpointgenfeed": _ext_set_point_gen_feed,
}
