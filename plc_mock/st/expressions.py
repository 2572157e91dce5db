"""Compiles one ST expression into Python code with its type: literals, variables and
their members, operators with TwinCAT's typing rules, calls of functions, methods,
standard functions (:mod:`.builtins`) and TcUnit's asserts (:mod:`.tcunit_asserts`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from blark import transform as tf

from .builtins import BUILTIN_FUNCTIONS
from .declarations import (
    FbType,
    FunctionInfo,
    MethodInfo,
    Scope,
    VarDecl,
    Where,
    all_vars,
    where_of,
)
from .errors import StCompileError, UnsupportedConstruct
from .tcunit_asserts import TCUNIT_FUNCTIONS
from .types import (
    ELEMENTARY,
    ArrayType,
    ElementaryType,
    EnumType,
    StructType,
    StType,
)
from .values import (
    _CONV,
    AXIS_REF,
    BOOL,
    LINT,
    LIT_INT,
    LIT_REAL,
    LREAL,
    REAL,
    STRING,
    TIME,
    ULINT,
    X,
    _arith_type,
    _as_real32,
    _f32,
    _idiv_py,
    _imod_py,
    _round_half_away,
    _unsigned,
    _width,
    convert,
    is_bool,
    is_int,
    is_numeric,
    is_real,
    is_string,
    is_time,
    same_type,
    wrap_code,
)

if TYPE_CHECKING:
    from .compiler import Compiler

__all__ = ["ExprCompiler"]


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
            (is_numeric(ta) and is_numeric(tb))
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
        if not (is_numeric(ta) and is_numeric(tb)):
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
                handler = BUILTIN_FUNCTIONS.get(low)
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
                if not value.lvalue or not same_type(value.type, decl.type):
                    raise self.error(f"VAR_IN_OUT {pname} of {fb.name} needs a variable of "
                                     f"type {decl.type.name}")
                if isinstance(decl.type, ElementaryType) or isinstance(decl.type, EnumType):
                    raise UnsupportedConstruct(str(self.where), "VAR_IN_OUT",
                                               "of an elementary type (by reference)")
                lines.append(f"{dest.code} = {value.code}")
            else:
                lines.extend(self.assign_lines(dest, value))
        missing = [d.name for d in all_vars(fb) if d.direction == "inout"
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
            if same_type(vt, target):
                return value.code
        raise self.error(f"cannot assign {vt.name} to {target.name} ({what})")

    def assign_lines(self, dest: X, value: X) -> list[str]:
        if isinstance(dest.type, (StructType, ArrayType)):
            self.coerce(value, dest.type, "assignment")
            return [f"_assign({self.c.tref(dest.type)}, {dest.code}, {value.code})"]
        if isinstance(dest.type, FbType) or dest.type is AXIS_REF:
            raise self.error(f"cannot assign a {dest.type.name} instance")
        return [f"{dest.code} = {self.coerce(value, dest.type, 'assignment')}"]
