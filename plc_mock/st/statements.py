"""Statements and POUs -> lines of the generated Python module.

Control flow maps one to one: IF/ELSIF/ELSE -> if/elif/else, CASE -> an if/elif
chain on a temporary, FOR -> while with the ST bound re-evaluated every pass,
WHILE/REPEAT -> while, EXIT/CONTINUE/RETURN -> break/continue/return. Every
emitted line remembers its ST file:line, so a failure inside a cycle is reported
at the ST statement that caused it.
"""

from __future__ import annotations

from typing import Any

from blark import transform as tf

from .compiler import Compiler
from .declarations import FbType, FunctionInfo, MethodInfo, Scope, VarDecl, Where, where_of
from .errors import StCompileError, UnsupportedConstruct
from .expressions import ExprCompiler
from .types import EnumType
from .values import X, is_bool, is_int

__all__ = ["emit_fb_class", "emit_function", "emit_gvl_factory"]


class StatementCompiler:
    def __init__(self, compiler: Compiler, scope: Scope, where: Where) -> None:
        self.c = compiler
        self.s = scope
        self.where = where
        self.out = compiler.out
        self.loops: list[list[str]] = []    # per open loop: lines that CONTINUE must run first
        self.return_code = "return"

    def ex(self, where: Where) -> ExprCompiler:
        return ExprCompiler(self.c, self.s, where)

    def block(self, statements: Any, depth: int) -> None:
        items = statements.statements if statements is not None else []
        start = len(self.out.lines)
        for st in items:
            self.statement(st, depth)
        if len(self.out.lines) == start:
            self.out.emit(depth, "pass", self.where)

    def statement(self, st: Any, depth: int) -> None:
        where = where_of(st, self.where)
        self.where = where
        method = getattr(self, "_s_" + type(st).__name__, None)
        if method is None:
            raise UnsupportedConstruct(str(where), type(st).__name__)
        method(st, depth, where)

    def _lines(self, depth: int, lines: list[str], where: Where) -> None:
        for line in lines:
            for part in line.split("\n"):
                self.out.emit(depth, part, where)

    def _s_AssignmentStatement(self, st: Any, depth: int, where: Where) -> None:
        ex = self.ex(where)
        value = ex.expr(st.expression)
        for target_node in st.variables:
            dest = ex.expr(target_node)
            if not dest.lvalue or dest.const is not None:
                raise StCompileError(f"{where}: cannot assign to {target_node}")
            self._check_writable(target_node, where)
            self._lines(depth, ex.assign_lines(dest, value), where)

    def _check_writable(self, target_node: Any, where: Where) -> None:
        if isinstance(target_node, tf.SimpleVariable):
            low = str(target_node.name).lower()
            decl = self.s.locals.get(low) or (self.s.fb.lookup(low) if self.s.fb else None)
            if decl is not None and decl.direction == "const":
                raise StCompileError(f"{where}: {decl.name} is a CONSTANT")

    def _s_FunctionCallStatement(self, st: Any, depth: int, where: Where) -> None:
        result: X = self.ex(where).call(st, statement=True)
        self._lines(depth, [result.code], where)

    def _s_IfStatement(self, st: Any, depth: int, where: Where) -> None:
        ex = self.ex(where)
        cond = self._condition(ex, st.if_expression, "IF")
        self.out.emit(depth, f"if {cond}:", where)
        self.block(st.statements, depth + 1)
        for clause in st.else_ifs:
            w = where_of(clause, where)
            cond = self._condition(self.ex(w), clause.if_expression, "ELSIF")
            self.out.emit(depth, f"elif {cond}:", w)
            self.block(clause.statements, depth + 1)
        if st.else_clause is not None:
            self.out.emit(depth, "else:", where)
            self.block(st.else_clause.statements, depth + 1)

    def _condition(self, ex: ExprCompiler, node: Any, what: str) -> str:
        x = ex.expr(node)
        if not is_bool(x.type):
            raise StCompileError(f"{ex.where}: {what} condition of type {x.type.name}")
        return x.code

    def _s_CaseStatement(self, st: Any, depth: int, where: Where) -> None:
        ex = self.ex(where)
        selector = ex.expr(st.expression)
        if not (is_int(selector.type) or isinstance(selector.type, EnumType)):
            raise StCompileError(f"{where}: CASE on {selector.type.name}")
        tmp = self.s.new_tmp()
        self.out.emit(depth, f"{tmp} = {selector.code}", where)
        keyword = "if"
        for case in st.cases:
            w = where_of(case, where)
            tests = [self._case_match(tmp, m, selector, w) for m in case.matches]
            self.out.emit(depth, f"{keyword} {' or '.join(tests)}:", w)
            self.block(case.statements, depth + 1)
            keyword = "elif"
        if st.else_clause is not None:
            if keyword == "if":
                self.block(st.else_clause.statements, depth)
                return
            self.out.emit(depth, "else:", where)
            self.block(st.else_clause.statements, depth + 1)

    def _case_match(self, tmp: str, match: Any, selector: X, where: Where) -> str:
        if isinstance(match, tf.PartialSubrange):
            lo = self._case_value(match.start, selector, where)
            hi = self._case_value(match.stop, selector, where)
            return f"{lo} <= {tmp} <= {hi}"
        return f"{tmp} == {self._case_value(match, selector, where)}"

    def _case_value(self, node: Any, selector: X, where: Where) -> int:
        if isinstance(node, tf.EnumeratedValue):
            if node.value is not None or node.type_name is not None:
                raise UnsupportedConstruct(str(where), "EnumeratedValue", "typed case label")
            found = self.c.enum_member(str(node.name))
            if found is None:
                x = self.ex(where).name(str(node.name))
                value = x.const
                etype = x.type
            else:
                etype, value = found
        else:
            x = self.ex(where).expr(node)
            value, etype = x.const, x.type
        if value is None:
            raise StCompileError(f"{where}: CASE label {node} is not a constant")
        if isinstance(selector.type, EnumType) and etype is not selector.type:
            raise StCompileError(f"{where}: CASE label {node} is not a {selector.type.name}")
        return value

    def _s_ForStatement(self, st: Any, depth: int, where: Where) -> None:
        ex = self.ex(where)
        control = ex.expr(st.control)
        if not control.lvalue or not is_int(control.type):
            raise StCompileError(f"{where}: FOR needs an integer variable")
        start = ex.expr(st.from_)
        stop = ex.expr(st.to)
        step = ex.expr(st.step) if st.step is not None else X("1", control.type, 1)
        if step.const is None or step.const == 0:
            raise UnsupportedConstruct(str(where), "ForStatement", "BY needs a non-zero constant")
        cmp = "<=" if step.const > 0 else ">="
        self._lines(depth, ex.assign_lines(control, start), where)
        increment = ex.assign_lines(control, ex._arith("+", control, step))
        self.out.emit(depth, f"while {control.code} {cmp} {stop.code}:", where)
        self.loops.append(increment)
        self.block(st.statements, depth + 1)
        self.loops.pop()
        self._lines(depth + 1, increment, where)

    def _s_WhileStatement(self, st: Any, depth: int, where: Where) -> None:
        cond = self._condition(self.ex(where), st.expression, "WHILE")
        self.out.emit(depth, f"while {cond}:", where)
        self.loops.append([])
        self.block(st.statements, depth + 1)
        self.loops.pop()

    def _s_RepeatStatement(self, st: Any, depth: int, where: Where) -> None:
        cond = self._condition(self.ex(where), st.expression, "UNTIL")
        self.out.emit(depth, "while True:", where)
        self.loops.append([f"if {cond}:", "    break"])
        self.block(st.statements, depth + 1)
        self.loops.pop()
        self.out.emit(depth + 1, f"if {cond}:", where)
        self.out.emit(depth + 2, "break", where)

    def _s_ExitStatement(self, st: Any, depth: int, where: Where) -> None:
        if not self.loops:
            raise StCompileError(f"{where}: EXIT outside a loop")
        self.out.emit(depth, "break", where)

    def _s_ContinueStatement(self, st: Any, depth: int, where: Where) -> None:
        if not self.loops:
            raise StCompileError(f"{where}: CONTINUE outside a loop")
        self._lines(depth, self.loops[-1], where)
        self.out.emit(depth, "continue", where)

    def _s_ReturnStatement(self, st: Any, depth: int, where: Where) -> None:
        self.out.emit(depth, self.return_code, where)

    def _s_NoOpStatement(self, st: Any, depth: int, where: Where) -> None:
        self.out.emit(depth, "pass", where)

    def _s_SetStatement(self, st: Any, depth: int, where: Where) -> None:
        self._set_reset(st, depth, where, True)

    def _s_ResetStatement(self, st: Any, depth: int, where: Where) -> None:
        self._set_reset(st, depth, where, False)

    def _set_reset(self, st: Any, depth: int, where: Where, value: bool) -> None:
        ex = self.ex(where)
        dest = ex.expr(st.variable)
        cond = self._condition(ex, st.expression, "S=/R=")
        if not is_bool(dest.type) or not dest.lvalue:
            raise StCompileError(f"{where}: S=/R= needs a BOOL variable")
        self.out.emit(depth, f"if {cond}:", where)
        self.out.emit(depth + 1, f"{dest.code} = {value}", where)


# --- declarations ---------------------------------------------------------------------------
def _temp_inits(c: Compiler, scope: Scope, decls: list[VarDecl], depth: int) -> None:
    for d in decls:
        code = c.new_value_code(d.type, d.init, d.where, scope, rt="_rt")
        c.out.emit(depth, f"v_{d.attr} = {code}", d.where)


def emit_fb_class(c: Compiler, fb: FbType, impl: Any, where: Where,
                  temps: list[VarDecl]) -> None:
    """A FUNCTION_BLOCK or PROGRAM as a Python class (``__call__`` runs its body)."""
    out = c.out
    base = fb.base.py_class if fb.base is not None else "_FbBase"
    own = [d for d in fb.vars.values() if d.direction not in ("temp",)]
    inst_attrs = [f"_mi_{m.name}_{d.attr}" for m in fb.methods.values()
                  for d in getattr(m, "instance_vars", [])]
    slots = tuple(d.attr for d in own) + tuple(inst_attrs)
    out.emit(0, f"class {fb.py_class}({base}):", where)
    out.emit(1, f"__slots__ = {slots!r}", where)
    out.emit(1, f"_st_name = {fb.name!r}", where)
    out.emit(1, "def __init__(self, rt):", where)
    out.emit(2, f"{base}.__init__(self, rt)", where)
    scope = Scope(c, fb, {})
    for d in own:
        if d.direction == "inout":
            out.emit(2, f"self.{d.attr} = None", d.where)
            continue
        out.emit(2, f"self.{d.attr} = {c.new_value_code(d.type, d.init, d.where, scope)}",
                 d.where)
    for m in fb.methods.values():
        for d in getattr(m, "instance_vars", []):
            mscope = Scope(c, fb, {})
            out.emit(2, f"self._mi_{m.name}_{d.attr} = "
                        f"{c.new_value_code(d.type, d.init, d.where, mscope)}", d.where)
    out.emit(1, "def __call__(self):", where)
    body_scope = Scope(c, fb, {d.name.lower(): d for d in temps})
    _temp_inits(c, body_scope, temps, 2)
    sc = StatementCompiler(c, body_scope, where)
    if impl is None:
        out.emit(2, "pass", where)
    else:
        sc.block(impl, 2)
    for m in fb.methods.values():
        emit_method(c, fb, m)


def emit_method(c: Compiler, fb: FbType, m: MethodInfo) -> None:
    out = c.out
    where = m.where
    assert where is not None  # the project loader gives every POU its file and line
    locals_: dict[str, VarDecl] = {}
    for d in m.inputs:
        locals_[d.name.lower()] = d
    for d in m.temps:
        locals_[d.name.lower()] = d
    ret = None
    if m.return_type is not None:
        ret = VarDecl(m.name, "ret", m.return_type, None, where)
        locals_[m.name.lower()] = ret
    scope = Scope(c, fb, locals_)
    # VAR_INST live on the instance under a per-method prefix.
    inst_fb = FbType(f"{fb.name}.{m.name}", "function_block")
    inst_fb.base = fb
    for d in m.instance_vars:
        inst_fb.vars[d.name.lower()] = VarDecl(f"_mi_{m.name}_{d.attr}", d.direction, d.type,
                                               d.init, d.where)
    scope.fb = inst_fb
    args = ", ".join(f"v_{d.attr}" for d in m.inputs)
    out.emit(1, f"def m_{m.name}(self{', ' if args else ''}{args}):", where)
    _temp_inits(c, scope, m.temps, 2)
    if ret is not None:
        out.emit(2, f"v_{ret.attr} = {c.new_value_code(ret.type, None, where, scope, '_rt')}",
                 where)
    sc = StatementCompiler(c, scope, where)
    sc.return_code = f"return v_{ret.attr}" if ret is not None else "return"
    sc.block(m.impl, 2)
    out.emit(2, sc.return_code, where)


def emit_function(c: Compiler, fn: FunctionInfo) -> None:
    out = c.out
    where = fn.where
    assert where is not None  # the project loader gives every POU its file and line
    locals_ = {d.name.lower(): d for d in fn.inputs + fn.temps}
    ret = VarDecl(fn.name, "ret", fn.return_type, None, where)
    locals_[fn.name.lower()] = ret
    scope = Scope(c, None, locals_)
    args = ", ".join(f"v_{d.attr}" for d in fn.inputs)
    out.emit(0, f"def _f_{fn.name}({args}):", where)
    _temp_inits(c, scope, fn.temps, 1)
    out.emit(1, f"v_{ret.attr} = {c.new_value_code(ret.type, None, where, scope, '_rt')}", where)
    sc = StatementCompiler(c, scope, where)
    sc.return_code = f"return v_{ret.attr}"
    sc.block(fn.impl, 1)
    out.emit(1, sc.return_code, where)


def emit_gvl_factory(c: Compiler, name: str, decls: list[VarDecl], where: Where) -> None:
    out = c.out
    slots = tuple(d.attr for d in decls)
    out.emit(0, f"class _G_{name}:", where)
    out.emit(1, f"__slots__ = {slots!r}", where)
    out.emit(0, f"def _make_gvl_{name}(rt):", where)
    out.emit(1, f"g = _G_{name}()", where)
    scope = Scope(c, None, {})
    for d in decls:
        out.emit(1, f"g.{d.attr} = {c.new_value_code(d.type, d.init, d.where, scope)}", d.where)
    out.emit(1, "return g", where)

