"""Compiles blark's dataclasses into Python source: this module holds a project's types
and POU signatures; :mod:`.expressions`, :mod:`.builtins` and :mod:`.statements` compile
what the bodies say, :mod:`.values` holds the typing and arithmetic rules they share.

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

from typing import Any

from blark import transform as tf

from .declarations import (
    Emitter,
    FbType,
    FunctionInfo,
    Scope,
    VarDecl,
    Where,
)
from .errors import StCompileError, UnsupportedConstruct
from .expressions import ExprCompiler
from .stdlib import BUILTIN_FBS, LIBRARY_TYPES
from .tcunit import TESTSUITE_BASE
from .types import (
    ELEMENTARY,
    ArrayType,
    ElementaryType,
    EnumType,
    StructType,
    StType,
    string_type,
)
from .values import AXIS_REF, STRING, is_real

__all__ = ["Compiler"]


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
