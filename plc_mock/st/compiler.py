"""Compiles blark's dataclasses (declarations, expressions, statements) into Python source.

One generated module holds every POU of a project: a class per FUNCTION_BLOCK and
PROGRAM (instance variables as slotted attributes, the body as ``__call__``, each
METHOD as ``m_<name>``), a function per FUNCTION, and a factory per GVL. Types are
checked while compiling, so the generated code only does what ST does at run
time: integer stores wrap to their type, REAL stores round to float32, TIME is
unsigned 32-bit milliseconds, ``/`` and ``MOD`` on integers truncate toward zero.

Anything the compiler does not implement raises :class:`UnsupportedConstruct`
with the ST file:line and the blark class name of the construct.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeGuard

from blark import transform as tf

from .errors import StCompileError, UnsupportedConstruct
from .stdlib import BUILTIN_FBS, EXT_SET_POINT_GEN_FEED_VARS, LIBRARY_TYPES
from .types import (
    ADST_BIGTYPE,
    ELEMENTARY,
    ArrayType,
    ElementaryType,
    EnumType,
    OpaqueType,
    StructType,
    StType,
    py_name,
    string_type,
)

__all__ = ["FbType", "VarDecl", "MethodInfo", "FunctionInfo", "Compiler", "ExprCompiler", "Where",
           "LIT_INT", "LIT_REAL"]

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
        t: FbType | None = self
        while t is not None:
            found = t.vars.get(name.lower())
            if found is not None:
                return found
            t = t.base
        return None

    def lookup_method(self, name: str) -> Any:
        t: FbType | None = self
        while t is not None:
            found = t.methods.get(name.lower())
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


class Compiler:
    """Holds the project's types and POU signatures and emits the generated module."""

    def __init__(self) -> None:
        self.types: dict[str, StType] = {k.lower(): v for k, v in ELEMENTARY.items()}
        self.types["axis_ref"] = AXIS_REF
        self.types.update({name.lower(): t for name, t in LIBRARY_TYPES.items()})
        for name, cls in BUILTIN_FBS.items():
            fb = FbType(name, "builtin", cls)
            for var, (direction, tname) in cls.ST_VARS.items():
                fb.vars[var.lower()] = VarDecl(var, direction, self.types[tname.lower()])
            self.types[name.lower()] = fb
        from .tcunit import TESTSUITE_BASE

        suite = FbType("FB_TestSuite", "builtin", TESTSUITE_BASE)
        self.types["fb_testsuite"] = suite
        self.functions: dict[str, FunctionInfo] = {}
        self.gvls: dict[str, tuple[str, StructType, dict[str, VarDecl], bool]] = {}
        self.programs: dict[str, FbType] = {}
        self.type_refs: dict[int, tuple[str, StType]] = {}
        self.out = Emitter()

    # --- helpers -------------------------------------------------------------------------
    def tref(self, stype: StType) -> str:
        found = self.type_refs.get(id(stype))
        if found is None:
            found = (f"_ty{len(self.type_refs)}", stype)
            self.type_refs[id(stype)] = found
        return found[0]

    def type_named(self, name: str, where: Where) -> StType:
        found = self.types.get(str(name).lower())
        if found is None:
            raise StCompileError(f"{where}: unknown type {name}")
        return found

    def enum_member(self, qualified: str) -> tuple[EnumType, int] | None:
        if "." not in qualified:
            return None
        tname, member = qualified.rsplit(".", 1)
        t = self.types.get(tname.lower())
        if isinstance(t, EnumType):
            found = t.by_lower.get(member.lower())
            if found is not None:
                return t, found[1]
        return None

    # --- types from declarations ----------------------------------------------------------
    def resolve_init_type(self, init: Any, where: Where, scope: Scope | None = None) -> StType:
        if isinstance(init, tf.TypeInitialization):
            spec = init.spec
            return self.resolve_init_type(spec, where, scope)
        if isinstance(init, tf.ArrayTypeInitialization):
            if init.indirection is not None:
                raise UnsupportedConstruct(str(where), "IndirectionType", "POINTER TO ARRAY")
            return self.array_type(init.spec, where, scope)
        if isinstance(init, tf.StringTypeInitialization):
            return self._string_type(init.spec, where, scope)
        if isinstance(init, tf.InitializedStructure):
            return self.type_named(init.name, where)
        if isinstance(init, (tf.DataType,)):
            return self._simple_type(init.type_name, where)
        if isinstance(init, tf.SimpleSpecification):
            return self._simple_type(init.type, where)
        if isinstance(init, tf.IndirectSimpleSpecification):
            if (init.indirection is not None and init.indirection.is_indirect) or \
                    init.init_parameters:
                raise UnsupportedConstruct(str(where), "IndirectSimpleSpecification",
                                           "pointers/references")
            return self.resolve_init_type(init.type, where, scope)
        raise UnsupportedConstruct(str(where), type(init).__name__)

    def _simple_type(self, type_name: Any, where: Where) -> StType:
        if isinstance(type_name, tf.StringTypeSpecification):
            return self._string_type(type_name, where, None)
        return self.type_named(type_name, where)

    def _string_type(self, spec: Any, where: Where, scope: Scope | None) -> StType:
        if str(spec.type_name).upper() != "STRING":
            raise UnsupportedConstruct(str(where), "WSTRING")
        if spec.length is None:
            return STRING
        length = self.const_int(spec.length.length, where, scope)
        return string_type(length)

    def array_type(self, spec: Any, where: Where, scope: Scope | None) -> StType:
        elem_spec = spec.type
        if isinstance(elem_spec, tf.ArraySpecification):
            elem = self.array_type(elem_spec, where, scope)
        elif isinstance(elem_spec, tf.DataType):
            if elem_spec.indirection is not None and elem_spec.indirection.is_indirect:
                raise UnsupportedConstruct(str(where), "IndirectionType", "array of pointers")
            elem = self._simple_type(elem_spec.type_name, where)
        elif isinstance(elem_spec, tf.StringTypeSpecification):
            elem = self._string_type(elem_spec, where, scope)
        else:
            raise UnsupportedConstruct(str(where), type(elem_spec).__name__)
        result = elem
        for sub in reversed(spec.subranges):
            if not isinstance(sub, tf.PartialSubrange):
                raise UnsupportedConstruct(str(where), type(sub).__name__, "ARRAY[*]")
            lo = self.const_int(sub.start, where, scope)
            hi = self.const_int(sub.stop, where, scope)
            result = ArrayType(result, lo, hi)
        return result

    def const_int(self, expr: Any, where: Where, scope: Scope | None) -> int:
        value = self.const_value(expr, where, scope)
        if not isinstance(value, int) or isinstance(value, bool):
            raise StCompileError(f"{where}: expected a constant integer, got {expr}")
        return value

    def const_value(self, expr: Any, where: Where, scope: Scope | None) -> Any:
        scope = scope or Scope(self, None, {})
        x = ExprCompiler(self, scope, where).expr(expr)
        if x.const is None:
            raise StCompileError(f"{where}: {expr} is not a constant expression")
        return x.const

    def plain_init(self, stype: StType, value: Any, where: Where, scope: Scope | None) -> Any:
        """A declaration's initial value as a plain Python value for ``stype.coerce``."""
        if isinstance(value, tf.StructureInitialization):
            if not isinstance(stype, StructType):
                raise StCompileError(f"{where}: structure initialiser for {stype.name}")
            out = {}
            for el in value.elements:
                if el.name is None:
                    raise UnsupportedConstruct(str(where), "StructureElementInitialization",
                                               "positional struct initialisers")
                f = stype.by_lower.get(str(el.name).lower())
                if f is None:
                    raise StCompileError(f"{where}: {stype.name} has no field {el.name}")
                out[f.name] = self.plain_init(f.type, el.value, where, scope)
            return out
        if isinstance(value, tf.ArrayInitialization):
            if not isinstance(stype, ArrayType):
                raise StCompileError(f"{where}: array initialiser for {stype.name}")
            items: list = []
            self._flatten_array_init(value, stype.elem, where, scope, items)
            if len(items) > stype.length:
                raise StCompileError(f"{where}: {len(items)} initial values for {stype.name}")
            items += [stype.elem.to_plain(stype.elem.default()) for _ in
                      range(stype.length - len(items))]
            return items
        const = self.const_value(value, where, scope)
        if isinstance(stype, EnumType) and isinstance(const, int):
            return const
        if is_real(stype) and isinstance(const, int):
            return float(const)
        return const

    def _flatten_array_init(self, init: Any, elem: StType, where: Where, scope: Scope | None,
                            out: list) -> None:
        for el in init.elements:
            item = el.element
            count = 1 if el.count is None else self.const_int(el.count, where, scope)
            if isinstance(item, tf.ArrayInitialization) and not item.brackets:
                if count != 1:
                    raise UnsupportedConstruct(str(where), "ArrayInitialElement", "n(a, b)")
                self._flatten_array_init(item, elem, where, scope, out)
                continue
            value = self.plain_init(elem, item, where, scope)
            out.extend([value] * count)

    def new_value_code(self, stype: StType, init: Any, where: Where | None, scope: Scope | None,
                       rt: str = "rt") -> str:
        """Python expression building a fresh variable of ``stype`` with its initial value."""
        assert where is not None  # every declaration the project loader makes has its place
        if isinstance(stype, FbType):
            if init is not None:
                raise UnsupportedConstruct(str(where), "FB initialiser")
            if stype.kind == "program":
                raise StCompileError(f"{where}: a PROGRAM cannot be instantiated")
            return f"{stype.py_class}({rt})"
        if stype is AXIS_REF:
            return f"_SimAxis({rt})"
        if isinstance(stype, ArrayType) and stype.size is None:
            if init is not None:
                raise UnsupportedConstruct(str(where), "ArrayInitialization",
                                           "initialiser for an array of FBs")
            inner = self.new_value_code(stype.elem, None, where, scope, rt)
            return f"[{inner} for _ in range({stype.length})]"
        if init is None:
            if isinstance(stype, ElementaryType):
                return repr(stype.default())
            if isinstance(stype, EnumType):
                return repr(stype.default())
            return f"{self.tref(stype)}.default()"
        plain = self.plain_init(stype, init, where, scope)
        checked = stype.coerce(plain, str(where))    # raises at load time if out of range
        if isinstance(stype, (ElementaryType, EnumType)):
            return repr(checked)
        return f"{self.tref(stype)}.coerce({plain!r}, {str(where)!r})"


class ExprCompiler:
    """Compiles one expression in a scope; every method returns an :class:`X`."""

    def __init__(self, compiler: Compiler, scope: Scope, where: Where) -> None:
        self.c = compiler
        self.s = scope
        self.where = where

    def unsupported(self, node: Any, detail: str = "") -> UnsupportedConstruct:
        return UnsupportedConstruct(str(where_of(node, self.where)), type(node).__name__, detail)

    def error(self, text: str) -> StCompileError:
        return StCompileError(f"{self.where}: {text}")

    # --- dispatch -----------------------------------------------------------------------
    def expr(self, node: Any) -> X:
        self.where = where_of(node, self.where)
        method = getattr(self, "_x_" + type(node).__name__, None)
        if method is None:
            raise self.unsupported(node)
        return method(node)

    # --- literals -----------------------------------------------------------------------
    def _x_Integer(self, node: Any) -> X:
        value = int(str(node.value).replace("_", ""), node.base)
        return self._typed_literal(value, node.type_name)

    _x_BinaryInteger = _x_OctalInteger = _x_HexInteger = _x_Integer

    def _x_BitString(self, node: Any) -> X:
        value = int(str(node.value).replace("_", ""), node.base)
        return self._typed_literal(value, node.type_name)

    _x_BinaryBitString = _x_OctalBitString = _x_HexBitString = _x_BitString

    def _typed_literal(self, value: int, type_name: Any) -> X:
        if type_name is None:
            return X(repr(value), LIT_INT, value)
        t = self.c.type_named(type_name, self.where)
        if is_bool(t):
            return X(repr(bool(value)), BOOL, bool(value))
        if is_real(t):
            return X(repr(float(value)), t, float(value))
        if not is_int(t) or not t.min <= value <= t.max:
            raise self.error(f"{type_name}#{value} is out of range")
        return X(repr(value), t, value)

    def _x_Real(self, node: Any) -> X:
        value = float(str(node.value).replace("_", ""))
        t = LIT_REAL if node.type_name is None else self.c.type_named(node.type_name, self.where)
        return X(repr(value), t, value)

    def _x_Boolean(self, node: Any) -> X:
        value = str(node.value).upper() in ("TRUE", "1")
        return X(repr(value), BOOL, value)

    def _x_Duration(self, node: Any) -> X:
        total_ms = 0.0
        for part, scale in ((node.days, 86_400_000), (node.hours, 3_600_000),
                            (node.minutes, 60_000), (node.seconds, 1000),
                            (node.milliseconds, 1)):
            if part is not None:
                total_ms += float(str(part).replace("_", "")) * scale
        if node.negative:
            raise self.error("negative TIME literal")
        value = _round_half_away(total_ms)
        if value > TIME.max:
            raise self.error("TIME literal out of range")
        return X(repr(value), TIME, value)

    def _x_String(self, node: Any) -> X:
        text = str(node.value)
        if text.startswith('"'):
            raise self.unsupported(node, "WSTRING literal")
        value = text[1:-1].replace("$'", "'").replace("$N", "\n").replace("$$", "$")
        return X(repr(value), STRING, value)

    def _x_ParenthesizedExpression(self, node: Any) -> X:
        inner = self.expr(node.expr)
        return X(f"({inner.code})", inner.type, inner.const, wide=inner.wide)

    # --- variables ----------------------------------------------------------------------
    def _x_SimpleVariable(self, node: Any) -> X:
        if node.dereferenced:
            raise self.unsupported(node, "dereference ^")
        return self.name(str(node.name))

    def name(self, name: str) -> X:
        low = name.lower()
        s = self.s
        decl = s.locals.get(low)
        if decl is not None:
            if decl.direction == "const" and decl.init is not None:
                return self._const_decl(decl)
            return X(f"v_{decl.attr}", decl.type, None, True, True)
        if s.fb is not None:
            decl = s.fb.lookup(low)
            if decl is not None:
                if decl.direction == "const" and decl.init is not None:
                    return self._const_decl(decl)
                return X(f"{s.self_code}.{decl.attr}", decl.type, None, True, True)
        for gname, _gtype, gvars, qualified_only in self.c.gvls.values():
            decl = gvars.get(low)
            if decl is not None and not qualified_only:
                return self._global(gname, decl)
        member = self._unqualified_enum(low)
        if member is not None:
            return member
        raise self.error(f"unknown name {name}")

    def _const_decl(self, decl: VarDecl) -> X:
        value = self.c.plain_init(decl.type, decl.init, decl.where or self.where, self.s)
        if isinstance(decl.type, (ElementaryType, EnumType)):
            value = decl.type.coerce(value, str(self.where))
            return X(repr(value), decl.type, value)
        return X(f"{self.s.self_code}.{decl.attr}", decl.type, None, True, True)

    def _global(self, gname: str, decl: VarDecl) -> X:
        if decl.direction == "const" and decl.init is not None:
            value = self.c.plain_init(decl.type, decl.init, decl.where or self.where, None)
            if isinstance(decl.type, (ElementaryType, EnumType)):
                value = decl.type.coerce(value, str(self.where))
                return X(repr(value), decl.type, value)
        return X(f"_g_{gname}.{decl.attr}", decl.type, None, True, True)

    def _unqualified_enum(self, low: str) -> X | None:
        hits = [(t, t.by_lower[low][1]) for t in self.c.types.values()
                if isinstance(t, EnumType) and low in t.by_lower]
        if len(hits) == 1:
            t, value = hits[0]
            return X(repr(value), t, value)
        if len(hits) > 1:
            raise self.error(f"{low} is a member of several enums; qualify it")
        return None

    def _x_MultiElementVariable(self, node: Any) -> X:
        head = node.name
        elements = list(node.elements)
        base: X | None = None
        low = str(head.name).lower()
        if head.dereferenced and low == "this":
            if self.s.fb is None:
                raise self.error("THIS^ outside a function block")
            base = X(self.s.self_code, self.s.fb)
        elif head.dereferenced:
            raise self.unsupported(head, "dereference ^")
        elif elements and isinstance(elements[0], tf.FieldSelector):
            field_name = str(elements[0].field.name)
            if low in self.c.gvls and not self._is_variable(low):
                gname, _gt, gvars, _q = self.c.gvls[low]
                decl = gvars.get(field_name.lower())
                if decl is None:
                    raise self.error(f"{gname} has no variable {field_name}")
                base = self._global(gname, decl)
                elements.pop(0)
            elif isinstance(enum := self.c.types.get(low), EnumType) \
                    and not self._is_variable(low):
                found = enum.by_lower.get(field_name.lower())
                if found is None:
                    raise self.error(f"{enum.name} has no member {field_name}")
                elements.pop(0)
                base = X(repr(found[1]), enum, found[1])
            elif low in self.c.programs and not self._is_variable(low):
                base = X(f"_p_{self.c.programs[low].name}", self.c.programs[low])
        if base is None:
            base = self.name(str(head.name))
        for el in elements:
            base = self.select(base, el)
        return base

    def _is_variable(self, low: str) -> bool:
        return low in self.s.locals or (self.s.fb is not None and self.s.fb.lookup(low) is not None)

    def select(self, base: X, el: Any) -> X:
        if isinstance(el, tf.FieldSelector):
            if el.dereferenced:
                raise self.unsupported(el, "dereference ^")
            name = str(el.field.name)
            t = base.type
            if isinstance(t, StructType):
                f = t.by_lower.get(name.lower())
                if f is None:
                    raise self.error(f"{t.name} has no field {name}")
                return X(f"{base.code}.{f.attr}", f.type, None, True, True)
            if isinstance(t, FbType):
                decl = t.lookup(name)
                if decl is None:
                    raise self.error(f"{t.name} has no variable {name}")
                return X(f"{base.code}.{decl.attr}", decl.type, None, True, True)
            raise self.error(f"{base.code} of type {t.name} has no members")
        if isinstance(el, tf.SubscriptList):
            if el.dereferenced:
                raise self.unsupported(el, "dereference ^")
            for sub in el.subscripts:
                t = base.type
                if not isinstance(t, ArrayType):
                    raise self.error(f"subscript on {t.name}, which is not an array")
                index = self.expr(sub)
                if not is_int(index.type):
                    raise self.error(f"array index of type {index.type.name}")
                if index.const is not None:
                    if not t.lo <= index.const <= t.hi:
                        raise self.error(f"index {index.const} outside [{t.lo}..{t.hi}]")
                    code = f"{base.code}[{index.const - t.lo}]"
                else:
                    code = f"{base.code}[_ix({index.code}, {t.lo}, {t.hi})]"
                base = X(code, t.elem, None, True, True)
            return base
        raise self.unsupported(el)

    # --- operators ----------------------------------------------------------------------
    def _x_UnaryOperation(self, node: Any) -> X:
        op = str(node.op).upper()
        x = self.expr(node.expr)
        if op == "NOT":
            if is_bool(x.type):
                const = None if x.const is None else not x.const
                return X(f"(not {x.code})", BOOL, const)
            if is_int(x.type) and x.type is not LIT_INT:
                inverted = None if x.const is None else x.type.wrap(~x.const)
                return X(wrap_code(f"~{x.code}", x.type), x.type, inverted)
            raise self.error(f"NOT on {x.type.name}")
        if op == "-":
            if is_int(x.type) and x.type is not LIT_INT:
                # a 64-bit intermediate like every integer operation: -INT#-32768 is 32768
                return self._int_arith("-", X("0", LIT_INT, 0), x)
            if is_int(x.type) or is_real(x.type):
                const = None if x.const is None else -x.const
                return X(f"(-{x.code})", x.type, const)
            raise self.error(f"unary minus on {x.type.name}")
        if op == "+":
            return x
        raise self.unsupported(node, f"operator {op}")

    def _x_BinaryOperation(self, node: Any) -> X:
        op = str(node.op).upper()
        left = self.expr(node.left)
        right = self.expr(node.right)
        if op in ("AND", "&", "OR", "XOR", "AND_THEN", "OR_ELSE"):
            return self._logic(op, left, right)
        if op in ("=", "<>", "<", ">", "<=", ">="):
            return self._compare(op, left, right)
        if op in ("+", "-", "*", "/", "MOD", "**"):
            return self._arith(op, left, right)
        raise self.unsupported(node, f"operator {op}")

    def _fold(self, code: str, t: StType, left: X, right: X, fn: Callable[[Any, Any], Any]) -> X:
        if left.const is not None and right.const is not None:
            value = fn(left.const, right.const)
            if isinstance(value, bool):
                return X(repr(value), t, value)
            if isinstance(t, ElementaryType) and t.kind in ("int", "time") and t is not LIT_INT:
                value = t.wrap(value)
            return X(repr(value), t, value)
        return X(code, t)

    def _logic(self, op: str, a: X, b: X) -> X:
        if is_bool(a.type) and is_bool(b.type):
            py = {"AND": "&", "&": "&", "OR": "|", "XOR": "^", "AND_THEN": "and",
                  "OR_ELSE": "or"}[op]
            fn = {"&": lambda x, y: x and y, "and": lambda x, y: x and y,
                  "|": lambda x, y: x or y, "or": lambda x, y: x or y,
                  "^": lambda x, y: x != y}[py]
            return self._fold(f"({a.code} {py} {b.code})", BOOL, a, b, fn)
        if is_int(a.type) and is_int(b.type) and op in ("AND", "&", "OR", "XOR"):
            t = self._int_result(a.type, b.type)
            py = {"AND": "&", "&": "&", "OR": "|", "XOR": "^"}[op]
            fn = {"&": lambda x, y: x & y, "|": lambda x, y: x | y, "^": lambda x, y: x ^ y}[py]
            return self._fold(f"({a.code} {py} {b.code})", t, a, b, fn)
        raise self.error(f"{op} between {a.type.name} and {b.type.name}")

    def _compare(self, op: str, a: X, b: X) -> X:
        ta, tb = a.type, b.type
        ok = (
            (self._numeric(ta) and self._numeric(tb))
            or (is_time(ta) and is_time(tb))
            or (is_bool(ta) and is_bool(tb) and op in ("=", "<>"))
            or (isinstance(ta, EnumType) and ta is tb)
            or (is_string(ta) and is_string(tb) and op in ("=", "<>"))
        )
        if not ok:
            raise self.error(f"comparison {op} between {ta.name} and {tb.name}")
        py = {"=": "==", "<>": "!="}.get(op, op)
        fn = {"==": lambda x, y: x == y, "!=": lambda x, y: x != y, "<": lambda x, y: x < y,
              ">": lambda x, y: x > y, "<=": lambda x, y: x <= y,
              ">=": lambda x, y: x >= y}[py]
        return self._fold(f"({a.code} {py} {b.code})", BOOL, a, b, fn)

    @staticmethod
    def _numeric(t: StType) -> TypeGuard[ElementaryType]:
        return isinstance(t, ElementaryType) and t.kind in _NUMERIC_KINDS

    def _int_result(self, ta: ElementaryType, tb: ElementaryType) -> ElementaryType:
        if ta is LIT_INT and tb is LIT_INT:
            return LIT_INT
        if ta is LIT_INT:
            ta = tb
        if tb is LIT_INT:
            tb = ta
        bits = max(32, ta.bits, tb.bits)
        unsigned = not ta.signed and not tb.signed and max(ta.bits, tb.bits) >= 32
        if ta.name in ("BYTE", "WORD", "DWORD", "LWORD") and ta is tb:
            return ta
        name = {(32, False): "UDINT", (32, True): "DINT", (64, False): "ULINT",
                (64, True): "LINT"}[(bits, not unsigned)]
        return ELEMENTARY[name]

    def _arith(self, op: str, a: X, b: X) -> X:
        ta, tb = a.type, b.type
        if is_time(ta) or is_time(tb):
            return self._time_arith(op, a, b)
        if not (self._numeric(ta) and self._numeric(tb)):
            raise self.error(f"arithmetic {op} between {ta.name} and {tb.name}")
        if op == "**":
            fn = lambda x, y: float(x) ** float(y)  # noqa: E731
            return self._fold(f"_expt({a.code}, {b.code})", LREAL, a, b, fn)
        if is_real(ta) or is_real(tb):
            return self._real_arith(op, a, b)
        return self._int_arith(op, a, b)

    def _real_arith(self, op: str, a: X, b: X) -> X:
        """REAL arithmetic is single precision: operands and result rounded to float32
        (as the FPU's REAL operation does); LREAL stays double."""
        ta, tb = a.type, b.type
        if op == "MOD":
            raise self.error("MOD on REAL")
        if LREAL in (ta, tb):
            t = LREAL
        elif {ta, tb} <= {LIT_REAL, LIT_INT}:
            t = LIT_REAL
        else:
            t = REAL
        fn = {"+": lambda x, y: x + y, "-": lambda x, y: x - y, "*": lambda x, y: x * y,
              "/": lambda x, y: x / y}[op]
        if t is REAL:
            a, b = _as_real32(a), _as_real32(b)
            folded = self._fold(f"_f32({a.code} {op} {b.code})", t, a, b, fn)
            if folded.const is not None:
                return X(repr(_f32(folded.const)), t, _f32(folded.const))
            return folded
        return self._fold(f"({a.code} {op} {b.code})", t, a, b, fn)

    def _int_arith(self, op: str, a: X, b: X) -> X:
        """Integer arithmetic as TwinCAT on x64 does it: the result has the larger operand
        type, but its value is a 64-bit intermediate (two's complement, modulo 2^64 when
        both operands are unsigned) that is never cut to that type; a store, a call input
        or an X_TO_Y conversion truncates it (``coerce``, ``convert``)."""
        ta, tb = a.type, b.type
        if ta is LIT_INT and tb is LIT_INT:
            fn = {"+": lambda x, y: x + y, "-": lambda x, y: x - y, "*": lambda x, y: x * y,
                  "/": _idiv_py, "MOD": _imod_py}[op]
            if op in ("/", "MOD") and b.const == 0:
                raise self.error("division by constant zero")
            return self._fold(f"({a.code} {op} {b.code})", LIT_INT, a, b, fn)
        assert is_int(ta) and is_int(tb)  # the callers send integer operands only
        t = _arith_type(ta, tb)
        unsigned = _unsigned(a, tb) and _unsigned(b, ta)
        register = ULINT if unsigned else LINT
        narrow = _width(a) <= 32 and _width(b) <= 32 and not a.wide and not b.wide
        negative = any(x.const is not None and x.const < 0 for x in (a, b))
        if op in ("+", "-", "*"):
            code = f"({a.code} {op} {b.code})"
            # Two values of at most 32 bits cannot leave 64 bits; an unsigned difference
            # (or a negative literal) wraps modulo 2^64 as the register does.
            if not narrow or (unsigned and (op == "-" or negative)):
                code = wrap_code(code, register)
            fn = {"+": lambda x, y: x + y, "-": lambda x, y: x - y,
                  "*": lambda x, y: x * y}[op]
        else:
            if b.const == 0:
                raise self.error(f"{'division' if op == '/' else 'MOD'} by constant zero")
            if op == "/":
                code = f"({a.code} // {b.code})" if unsigned else f"_idiv({a.code}, {b.code})"
                fn = _idiv_py
            else:
                code = f"({a.code} % {b.code})" if unsigned else f"_imod({a.code}, {b.code})"
                fn = _imod_py
            if not narrow:
                code = wrap_code(code, register)
        if a.const is not None and b.const is not None:
            value = register.wrap(fn(a.const, b.const))
            return X(repr(value), t, value, wide=not t.min <= value <= t.max)
        return X(code, t, wide=True)

    def _time_arith(self, op: str, a: X, b: X) -> X:
        ta, tb = a.type, b.type
        t = ta if is_time(ta) else tb
        if op in ("+", "-") and is_time(ta) and is_time(tb) and ta is tb:
            fn = (lambda x, y: x + y) if op == "+" else (lambda x, y: x - y)
            return self._fold(wrap_code(f"({a.code} {op} {b.code})", ta), ta, a, b, fn)
        if op == "*" and is_time(t) and (is_time(ta) and is_int(tb) or is_int(ta) and is_time(tb)):
            return self._fold(wrap_code(f"({a.code} * {b.code})", t), t, a, b,
                              lambda x, y: x * y)
        if op == "/" and is_time(ta) and is_int(tb):
            return self._fold(f"({a.code} // {b.code})", t, a, b, lambda x, y: x // y)
        raise self.error(f"TIME arithmetic {ta.name} {op} {tb.name}; "
                         "convert with TIME_TO_LREAL etc.")

    # --- calls --------------------------------------------------------------------------
    def _x_FunctionCall(self, node: Any) -> X:
        return self.call(node, statement=False)

    def call(self, node: Any, statement: bool) -> X:
        name_node = node.name
        positional, named, outputs = self._params(node.parameters)
        if isinstance(name_node, tf.SimpleVariable) and not name_node.dereferenced:
            fname = str(name_node.name)
            low = fname.lower()
            decl_here = self._is_variable(low)
            if low == "adr" and not decl_here:
                raise self.unsupported(node, "ADR outside MEMCPY(destAddr := ADR(..), "
                                             "srcAddr := ADR(..), n := ..): no pointers")
            if not decl_here:
                handler = _BUILTIN_FUNCTIONS.get(low)
                if handler is not None:
                    if outputs:
                        raise self.error(f"{fname} has no outputs")
                    if low == "memcpy" and not statement:
                        raise self.error("MEMCPY is supported as a statement only")
                    return handler(self, fname, positional, named)
                conv = _CONV.match(fname.upper())
                if conv is not None:
                    return self._conversion(conv.group(1), conv.group(2), positional, named)
                if low in self.c.functions:
                    return self._user_function(self.c.functions[low], positional, named,
                                               outputs)
                if self.s.fb is not None:
                    method = self.s.fb.lookup_method(low)
                    if method is not None:
                        return self._method_call(self.s.self_code, method, positional, named,
                                                 outputs)
                from .tcunit import TCUNIT_FUNCTIONS

                if low in TCUNIT_FUNCTIONS:
                    return TCUNIT_FUNCTIONS[low](self, fname, positional, named)
        # method call on an instance: a.b.Method(...)
        if isinstance(name_node, tf.MultiElementVariable) and name_node.elements and isinstance(
                name_node.elements[-1], tf.FieldSelector):
            owner_node = tf.MultiElementVariable(name=name_node.name, dereferenced=False,
                                                 elements=name_node.elements[:-1])
            mname = str(name_node.elements[-1].field.name)
            if str(name_node.name.name).lower() == "tcunit" and mname.lower() == "run" \
                    and not name_node.elements[:-1]:
                return X("_tc.run()", BOOL)
            head = name_node.name
            if owner_node.elements:
                owner = self.expr(owner_node)
            elif head.dereferenced and str(head.name).lower() == "this" and self.s.fb:
                owner = X(self.s.self_code, self.s.fb)
            else:
                owner = self.expr(head)
            if isinstance(owner.type, FbType):
                method = owner.type.lookup_method(mname)
                if method is not None:
                    return self._method_call(owner.code, method, positional, named, outputs)
        target = self.expr(name_node)
        if isinstance(target.type, FbType):
            if not statement:
                raise self.error("a function block call is a statement, not an expression")
            return self._fb_call(target, positional, named, outputs)
        raise self.error(f"{name_node} is not callable")

    def _params(self, params: list) -> tuple[list[X], dict[str, Any], list[tuple[str, Any, bool]]]:
        positional: list[X] = []
        named: dict[str, Any] = {}
        outputs: list[tuple[str, Any, bool]] = []
        for p in params:
            if isinstance(p, tf.OutputParameterAssignment):
                outputs.append((str(p.name.name), p.value, p.inverted))
            elif p.name is None:
                positional.append(self.expr(p.value))
            else:
                named[str(p.name.name).lower()] = (str(p.name.name), p.value)
        return positional, named, outputs

    def _bind(self, inputs: list[VarDecl], positional: list[X], named: dict, what: str
              ) -> list[str]:
        if len(positional) > len(inputs):
            raise self.error(f"{what} takes {len(inputs)} inputs")
        codes: list[str] = []
        for i, decl in enumerate(inputs):
            if i < len(positional):
                value = positional[i]
            elif decl.name.lower() in named:
                value = self.expr(named.pop(decl.name.lower())[1])
            else:
                value = None
            if value is None:
                codes.append(self.c.new_value_code(decl.type, decl.init,
                                                   decl.where or self.where, self.s))
            else:
                codes.append(self.coerce(value, decl.type, f"input {decl.name} of {what}"))
        if named:
            raise self.error(f"{what} has no input {next(iter(named.values()))[0]}")
        return codes

    def _user_function(self, fn: FunctionInfo, positional: list[X], named: dict,
                       outputs: list) -> X:
        if outputs:
            raise self.unsupported(fn.node, "function outputs (=>)")
        args = self._bind(fn.inputs, positional, named, fn.name)
        return X(f"_f_{fn.name}({', '.join(args)})", fn.return_type)

    def _method_call(self, owner_code: str, method: MethodInfo, positional: list[X],
                     named: dict, outputs: list) -> X:
        if outputs:
            raise self.unsupported(method.node, "method outputs (=>)")
        args = self._bind(method.inputs, positional, named, method.name)
        rtype = method.return_type or BOOL
        return X(f"{owner_code}.m_{method.name}({', '.join(args)})", rtype)

    def _fb_call(self, target: X, positional: list[X], named: dict, outputs: list) -> X:
        fb = target.type
        assert isinstance(fb, FbType)  # the caller dispatches here on an FB instance only
        if positional:
            raise self.error(f"call of {fb.name} needs named inputs (IN := ...)")
        lines: list[str] = []
        tmp = self.s.new_tmp()
        lines.append(f"{tmp} = {target.code}")
        for low, (pname, value_node) in named.items():
            decl = fb.lookup(low)
            if decl is None or decl.direction not in ("in", "inout"):
                raise self.error(f"{fb.name} has no input {pname}")
            value = self.expr(value_node)
            dest = X(f"{tmp}.{decl.attr}", decl.type, None, True, True)
            if decl.direction == "inout":
                if not value.lvalue or not self._same_type(value.type, decl.type):
                    raise self.error(f"VAR_IN_OUT {pname} of {fb.name} needs a variable of "
                                     f"type {decl.type.name}")
                if isinstance(decl.type, ElementaryType) or isinstance(decl.type, EnumType):
                    raise UnsupportedConstruct(str(self.where), "VAR_IN_OUT",
                                               "of an elementary type (by reference)")
                lines.append(f"{dest.code} = {value.code}")
            else:
                lines.extend(self.assign_lines(dest, value))
        missing = [d.name for d in _all_vars(fb) if d.direction == "inout"
                   and d.name.lower() not in named]
        if missing:
            raise self.error(f"call of {fb.name} must assign VAR_IN_OUT {', '.join(missing)}")
        lines.append(f"{tmp}()")
        for pname, dest_node, inverted in outputs:
            decl = fb.lookup(pname)
            if decl is None or decl.direction != "out":
                raise self.error(f"{fb.name} has no output {pname}")
            dest = self.expr(dest_node)
            if not dest.lvalue:
                raise self.error(f"output {pname} must go to a variable")
            src = X(f"{tmp}.{decl.attr}", decl.type, None, True)
            if inverted:
                if not is_bool(decl.type):
                    raise self.error("=> NOT on a non-BOOL output")
                src = X(f"(not {src.code})", BOOL)
            lines.extend(self.assign_lines(dest, src))
        return X("\n".join(lines), BOOL)

    def _conversion(self, src_name: str, dst_name: str, positional: list[X], named: dict) -> X:
        if len(positional) != 1 or named:
            raise self.error(f"{src_name}_TO_{dst_name} takes one argument")
        value = positional[0]
        src = self.c.types.get(src_name.lower())
        dst = self.c.types.get(dst_name.lower())
        if not isinstance(src, ElementaryType) or not isinstance(dst, ElementaryType):
            raise self.error(f"unknown conversion {src_name}_TO_{dst_name}")
        vt = value.type.base if isinstance(value.type, EnumType) else value.type
        if not (vt is src or vt in (LIT_INT, LIT_REAL) or (vt.name == src.name)):
            raise self.error(f"{src_name}_TO_{dst_name} applied to {value.type.name}")
        literal = vt if isinstance(vt, ElementaryType) and vt in (LIT_INT, LIT_REAL) else None
        return convert(value, literal or src, dst)

    # --- assignment ---------------------------------------------------------------------
    @staticmethod
    def _same_type(a: StType, b: StType) -> bool:
        if a is b:
            return True
        if isinstance(a, ArrayType) and isinstance(b, ArrayType):
            return a.lo == b.lo and a.hi == b.hi and ExprCompiler._same_type(a.elem, b.elem)
        return False

    def coerce(self, value: X, target: StType, what: str) -> str:
        """Code storing ``value`` into a variable of type ``target`` (wrap, round, check)."""
        vt = value.type
        if isinstance(vt, EnumType) and is_int(target):
            # An enum value converts implicitly to an integer (never the other way round).
            value = X(value.code, vt.base, value.const, value.load, value.lvalue, value.wide)
            vt = vt.base
        if isinstance(target, ElementaryType):
            if target.kind == "bool":
                if is_bool(vt):
                    return value.code
            elif target.kind == "int":
                if is_int(vt):
                    if value.const is not None and not value.wide:
                        if not target.min <= value.const <= target.max:
                            raise self.error(f"{value.const} does not fit {target.name} ({what})")
                        return repr(value.const)
                    if value.const is not None:
                        return repr(target.wrap(value.const))
                    if value.wide:
                        return wrap_code(value.code, target)    # truncated on the store
                    if vt is target:
                        return value.code
                    if vt is not LIT_INT and target.min <= vt.min and vt.max <= target.max:
                        return value.code
                    return wrap_code(value.code, target)
                if is_real(vt):
                    raise self.error(f"implicit {vt.name} to {target.name} ({what}); "
                                     f"use {vt.name}_TO_{target.name} or TRUNC")
            elif target.kind == "real":
                if is_real(vt) or is_int(vt):
                    if value.const is not None:
                        v = float(value.const)
                        return repr(_f32(v) if target.size == 4 else v)
                    if target.size == 8:
                        return value.code if is_real(vt) else f"float({value.code})"
                    if vt is REAL and value.load:
                        return value.code
                    return f"_f32({value.code})"
            elif target.kind == "time":
                if vt is target:
                    return value.code
                if is_time(vt):
                    return wrap_code(value.code, target)
            elif target.kind == "string":
                if is_string(vt):
                    if value.const is not None and len(value.const) >= target.size:
                        raise self.error(f"string too long for {target.name}")
                    return value.code
        elif isinstance(target, EnumType):
            if vt is target:
                return value.code
        elif isinstance(target, (StructType, ArrayType)):
            if self._same_type(vt, target):
                return value.code
        raise self.error(f"cannot assign {vt.name} to {target.name} ({what})")

    def assign_lines(self, dest: X, value: X) -> list[str]:
        if isinstance(dest.type, (StructType, ArrayType)):
            self.coerce(value, dest.type, "assignment")
            return [f"_assign({self.c.tref(dest.type)}, {dest.code}, {value.code})"]
        if isinstance(dest.type, FbType) or dest.type is AXIS_REF:
            raise self.error(f"cannot assign a {dest.type.name} instance")
        return [f"{dest.code} = {self.coerce(value, dest.type, 'assignment')}"]


def _all_vars(fb: FbType) -> list[VarDecl]:
    found: list[VarDecl] = []
    t: FbType | None = fb
    while t is not None:
        found.extend(t.vars.values())
        t = t.base
    return found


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


# --- standard functions -------------------------------------------------------------------
def _args(ex: ExprCompiler, fname: str, positional: list[X], named: dict, count: int
          ) -> list[X]:
    values = list(positional) + [ex.expr(v) for _n, v in named.values()]
    if len(values) != count:
        raise ex.error(f"{fname} takes {count} arguments")
    return values


def _math1(fn_name: str, py: str) -> Callable:
    def handler(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
        (a,) = _args(ex, fname, positional, named, 1)
        if not ExprCompiler._numeric(a.type):
            raise ex.error(f"{fname} of {a.type.name}")
        t = a.type if is_real(a.type) and a.type is not LIT_REAL else LREAL
        if t is REAL:
            return X(f"_f32({py}({a.code}))", t)
        return X(f"{py}({a.code})", t)
    return handler


def _abs(ex: ExprCompiler, fname: str, positional: list[X], named: dict) -> X:
    (a,) = _args(ex, fname, positional, named, 1)
    if not ExprCompiler._numeric(a.type):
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
    if all(ExprCompiler._numeric(t) for t in types):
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


_BUILTIN_FUNCTIONS: dict[str, Callable] = {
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

