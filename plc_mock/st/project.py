"""Loading a TwinCAT 3 PLC project: parse with blark, declare, compile, instantiate.

``load_project(root)`` reads the ``.plcproj`` at or below ``root`` and parses
exactly its ``Compile`` items (``*.TcDUT``, ``*.TcGVL``, ``*.TcPOU``) once
(blark); a source on disk the project does not list, or a listed file that is
missing, is refused (see ``plcproj``). It then builds the types (enums, then
structs in dependency order), the GVL layouts, the FB/PROGRAM/FUNCTION
signatures, checks that each task calls a PROGRAM, and compiles every body into
one Python code object. ``Project.instantiate`` gives a fresh
:class:`Runtime` (own memory, axes and clock) from that code object in
milliseconds, so tests can make many.
"""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import blark
import blark.parse
from blark import transform as tf

from gateway._atomic import atomic_write

from . import stdlib, types
from .compiler import Compiler
from .declarations import FbType, FunctionInfo, MethodInfo, Scope, VarDecl, Where
from .errors import StCompileError, UnsupportedConstruct
from .memory import INDEX_GROUP_INPUTS, INDEX_GROUP_MEMORY, INDEX_GROUP_OUTPUTS
from .plcproj import SOURCE_SUFFIXES, PlcTask, find_plcproj, read_plcproj
from .runtime import GENERATED_FILENAME, Runtime
from .statements import emit_fb_class, emit_function, emit_gvl_factory
from .tcunit import FB_TestSuite, _FbBase
from .values import _idiv_py, _imod_py, _round_half_away

__all__ = ["load_project", "Project", "SOURCE_SUFFIXES"]

_CACHE_FORMAT = 1
_PRAGMA = re.compile(r"\{attribute\s+'([A-Za-z_]+)'(?:\s*:=\s*'([^']*)')?\s*\}")


@dataclass
class _Pou:
    name: str
    node: Any
    where: Where
    impl: Any = None
    methods: dict[str, list] = field(default_factory=dict)   # lower name -> [node, impl, where]


def _pragmas(node: Any) -> dict[str, str]:
    meta = getattr(node, "meta", None)
    found: dict[str, str] = {}
    for token in getattr(meta, "comments", None) or []:
        for m in _PRAGMA.finditer(str(token)):
            found[m.group(1).lower()] = m.group(2) or ""
    return found


def _line_comment(node: Any) -> str:
    meta = getattr(node, "meta", None)
    for token in getattr(meta, "comments", None) or []:
        text = str(token)
        if text.startswith("//") and getattr(token, "line", None) == getattr(meta, "line", -1):
            return text[2:].strip()
    return ""


class Project:
    """The parsed and compiled sources of one PLC project (``root``: its folder or .plcproj)."""

    def __init__(self, root: Path) -> None:
        root = Path(root)
        self.plcproj_path = find_plcproj(root)
        self.root = root if root.is_dir() else self.plcproj_path.parent
        listing = read_plcproj(self.plcproj_path, self.root.parent)
        self.files = list(listing.sources)
        self.tasks: tuple[PlcTask, ...] = listing.tasks
        self.references: dict[str, str] = listing.references
        self.c = Compiler()
        self.dut_nodes: list[tuple[Any, Where]] = []
        self.gvl_nodes: list[tuple[Any, Where]] = []
        self.pous: dict[str, _Pou] = {}
        for path in self.files:
            self._parse_file(path)
        self._declare_types()
        self._declare_pous()
        self._check_tasks()
        self._declare_gvls()
        self._emit()

    # --- parsing ------------------------------------------------------------------------
    def _rel(self, path: Path) -> str:
        try:
            return str(path.relative_to(self.root.parent))
        except ValueError:
            return str(path)

    def _parse_file(self, path: Path) -> None:
        rel = self._rel(path)
        for identifier, items in _parse_cached(path, rel):
            owner, _, part = identifier.partition("/")
            for item in items:
                where = Where(rel, getattr(item.meta, "line", None) or 1)
                if isinstance(item, tf.DataTypeDeclaration):
                    self.dut_nodes.append((item, where))
                elif isinstance(item, tf.GlobalVariableDeclarations):
                    self.gvl_nodes.append((item, where))
                elif isinstance(item, (tf.FunctionBlock, tf.Program, tf.Function)):
                    self.pous[str(item.name).lower()] = _Pou(str(item.name), item, where)
                elif isinstance(item, tf.Method):
                    pou = self.pous[owner.split(".")[0].lower()]
                    pou.methods[str(item.name).lower()] = [item, None, where]
                elif isinstance(item, tf.StatementList) and part == "implementation":
                    pou_name, _, method = owner.partition(".")
                    pou = self.pous[pou_name.lower()]
                    if method:
                        pou.methods[method.lower()][1] = item
                    else:
                        pou.impl = item
                else:
                    raise UnsupportedConstruct(str(where), type(item).__name__)

    # --- declarations -------------------------------------------------------------------
    def _declare_types(self) -> None:
        pending: list[tuple[Any, Where, dict[str, str]]] = []
        for item, where in self.dut_nodes:
            decl = item.declaration
            pragmas = _pragmas(item)
            if isinstance(decl, tf.EnumeratedTypeDeclaration):
                self._declare_enum(decl, where)
            elif isinstance(decl, tf.StructureTypeDeclaration):
                pending.append((decl, where, pragmas))
            else:
                raise UnsupportedConstruct(str(where), type(decl).__name__)
        while pending:
            progress = False
            for entry in list(pending):
                decl, where, pragmas = entry
                if all(self._type_known(d.init) for d in decl.declarations):
                    self._declare_struct(decl, where, pragmas)
                    pending.remove(entry)
                    progress = True
            if not progress:
                decl, where, _ = pending[0]
                raise StCompileError(f"{where}: {decl.name} uses an unknown type "
                                     "(or the structs refer to each other in a cycle)")

    def _type_known(self, init: Any) -> bool:
        name = getattr(init, "base_type_name", None)
        return name is None or str(name).split("(")[0].split("[")[0].strip().lower() in \
            self.c.types

    def _declare_enum(self, decl: Any, where: Where) -> None:
        spec = decl.init.spec
        base_name = str(spec.type_name or "INT")
        base = self.c.type_named(base_name, where)
        if not isinstance(base, types.ElementaryType) or base.kind != "int":
            raise StCompileError(f"{where}: enum {decl.name}: base type {base_name} is not an "
                                 "integer type")
        members: dict[str, int] = {}
        value = -1
        for v in spec.values or []:
            if v.value is not None:
                value = self.c.const_int(v.value, where, None)
            else:
                value += 1
            members[str(v.name)] = value
        if decl.init.value is not None:
            raise UnsupportedConstruct(str(where), "EnumeratedTypeInitialization",
                                       "default value for an enum type")
        self.c.types[str(decl.name).lower()] = types.EnumType(str(decl.name), base, members)

    def _declare_struct(self, decl: Any, where: Where, pragmas: dict[str, str]) -> None:
        if decl.extends is not None or decl.indirection is not None:
            raise UnsupportedConstruct(str(where), "StructureTypeDeclaration", "EXTENDS/POINTER")
        pack = int(pragmas.get("pack_mode", "8") or 8)
        st = types.StructType(str(decl.name), pack)
        for el in decl.declarations:
            w = Where(where.file, getattr(el.meta, "line", None) or where.line)
            ftype = self.c.resolve_init_type(el.init, w)
            for var in el.variables:
                if var.location is not None:
                    raise UnsupportedConstruct(str(w), "DeclaredVariable", "AT in a STRUCT")
                default = None
                init_value = getattr(el.init, "value", None) or getattr(el.init, "init", None)
                if init_value is not None:
                    plain = self.c.plain_init(ftype, init_value, w, None)
                    ftype.coerce(plain, str(w))

                    def default(t=ftype, p=plain, s=str(w)):
                        return t.coerce(p, s)
                st.add_field(str(var.variable.name), ftype, default, _line_comment(el))
        st.finish(require_layout=True)
        self.c.types[st.name.lower()] = st

    def _var_blocks(self, blocks: list, where: Where, scope_fb: FbType | None
                    ) -> list[VarDecl]:
        scope = Scope(self.c, scope_fb, {})
        out: list[VarDecl] = []
        kinds = {
            tf.InputDeclarations: "in", tf.OutputDeclarations: "out",
            tf.InputOutputDeclarations: "inout", tf.VariableDeclarations: "var",
            tf.TemporaryVariableDeclarations: "temp", tf.MethodInstanceVariableDeclarations: "inst",
            tf.FunctionVariableDeclarations: "temp",
        }
        for block in blocks:
            direction = kinds.get(type(block))
            bw = Where(where.file, getattr(block.meta, "line", None) or where.line)
            if direction is None:
                raise UnsupportedConstruct(str(bw), type(block).__name__)
            attrs = getattr(block, "attrs", None)
            if attrs is not None and "constant" in str(attrs).lower():
                direction = "const"
            for item in block.items:
                w = Where(where.file, getattr(item.meta, "line", None) or bw.line)
                if not isinstance(item, (tf.VariableOneInitDeclaration,
                                         tf.ArrayVariableInitDeclaration,
                                         tf.StructuredVariableInitDeclaration,
                                         tf.StringVariableInitDeclaration
                                         if hasattr(tf, "StringVariableInitDeclaration")
                                         else tf.VariableOneInitDeclaration)):
                    raise UnsupportedConstruct(str(w), type(item).__name__)
                vtype = self.c.resolve_init_type(item.init, w, scope)
                init_value = getattr(item.init, "value", None)
                if isinstance(item.init, tf.InitializedStructure):
                    init_value = item.init.init
                for var in item.variables:
                    if getattr(var, "location", None) is not None:
                        raise UnsupportedConstruct(str(w), "DeclaredVariable", "AT in a POU")
                    decl = VarDecl(str(var.variable.name), direction, vtype, init_value, w,
                                   _line_comment(item))
                    out.append(decl)
                    if direction == "const":
                        scope.locals[decl.name.lower()] = decl
        return out

    def _declare_pous(self) -> None:
        fbs: dict[str, tuple[FbType, _Pou]] = {}
        for low, pou in self.pous.items():
            node = pou.node
            if isinstance(node, tf.Function):
                continue
            kind = "program" if isinstance(node, tf.Program) else "function_block"
            fb = FbType(pou.name, kind)
            if kind == "program":
                self.c.programs[low] = fb
            else:
                self.c.types[low] = fb
            fbs[low] = (fb, pou)
        for fb, pou in fbs.values():
            node = pou.node
            if isinstance(node, tf.FunctionBlock):
                if node.implements is not None:
                    raise UnsupportedConstruct(str(pou.where), "Implements", "interfaces")
                if node.extends is not None:
                    base_name = str(node.extends.interfaces[0])
                    base = self.c.types.get(base_name.lower())
                    if not isinstance(base, FbType):
                        raise StCompileError(f"{pou.where}: EXTENDS unknown FB {base_name}")
                    fb.base = base
        for fb, pou in fbs.values():
            for d in self._var_blocks(pou.node.declarations, pou.where, fb):
                if d.direction == "inst":
                    raise StCompileError(f"{d.where}: VAR_INST outside a METHOD")
                if fb.lookup(d.name) is not None:
                    raise StCompileError(f"{d.where}: {d.name} declared twice")
                fb.vars[d.name.lower()] = d
            for mlow, (mnode, mimpl, mwhere) in pou.methods.items():
                decls = self._var_blocks(mnode.declarations, mwhere, fb)
                rtype = None
                if mnode.return_type is not None:
                    rtype = self.c.resolve_init_type(mnode.return_type, mwhere)
                m = MethodInfo(str(mnode.name), fb, [d for d in decls if d.direction == "in"],
                               rtype, mnode, mimpl, mwhere)
                m.temps = [d for d in decls if d.direction in ("temp", "var", "const")]
                m.instance_vars = [d for d in decls if d.direction == "inst"]
                bad = [d for d in decls if d.direction in ("out", "inout")]
                if bad:
                    raise UnsupportedConstruct(str(bad[0].where), "MethodOutputs",
                                               "VAR_OUTPUT/VAR_IN_OUT in a METHOD")
                fb.methods[mlow] = m
        for low, pou in self.pous.items():
            if not isinstance(pou.node, tf.Function):
                continue
            rtype = self.c.resolve_init_type(pou.node.return_type, pou.where)
            decls = self._var_blocks(pou.node.declarations, pou.where, None)
            bad = [d for d in decls if d.direction in ("out", "inout", "inst")]
            if bad:
                raise UnsupportedConstruct(str(bad[0].where), "FunctionOutputs",
                                           "VAR_OUTPUT/VAR_IN_OUT in a FUNCTION")
            self.c.functions[low] = FunctionInfo(
                pou.name, [d for d in decls if d.direction == "in"], rtype, pou.node, pou.impl,
                pou.where, [d for d in decls if d.direction in ("temp", "var", "const")])
        self._fbs = fbs

    def _check_tasks(self) -> None:
        for task in self.tasks:
            for name in task.calls:
                if name.lower() not in self.c.programs:
                    raise StCompileError(f"{self._rel(task.file)}:1: task {task.name} calls "
                                         f"{name}, which is not a PROGRAM of the project")

    def _declare_gvls(self) -> None:
        self.gvl_layouts: dict[str, tuple[types.StructType, list[int]]] = {}
        self._gvl_decls: dict[str, tuple[list[VarDecl], Where]] = {}
        for item, where in self.gvl_nodes:
            name = str(item.name)
            pragmas = _pragmas(item)
            if item.attrs is not None and "constant" not in str(item.attrs).lower():
                raise UnsupportedConstruct(str(where), "GlobalVariableAttributes", str(item.attrs))
            constant = item.attrs is not None
            layout = types.StructType(name, 8)
            decls: list[VarDecl] = []
            groups: list[int] = []
            gvars: dict[str, VarDecl] = {}
            self.c.gvls[name.lower()] = (name, layout, gvars, "qualified_only" in pragmas)
            for g in item.items:
                w = Where(where.file, getattr(g.meta, "line", None) or where.line)
                if not isinstance(g, tf.GlobalVariableDeclaration):
                    # blark accepts a declaration without its ';'; TwinCAT does not.
                    raise StCompileError(f"{w}: '{str(g).splitlines()[-1].strip()}' is not a "
                                         "global variable declaration (missing ';'?)")
                vtype = self.c.resolve_init_type(g.init, w)
                init_value = getattr(g.init, "value", None)
                if isinstance(g.init, tf.InitializedStructure):
                    init_value = g.init.init
                location = g.spec.location
                group = INDEX_GROUP_MEMORY
                if location is not None:
                    text = str(location.value if hasattr(location, "value") else location)
                    if text.upper().startswith("%I"):
                        group = INDEX_GROUP_INPUTS
                    elif text.upper().startswith("%Q"):
                        group = INDEX_GROUP_OUTPUTS
                for var in g.spec.variables:
                    d = VarDecl(str(var), "const" if constant else "var", vtype, init_value, w,
                                _line_comment(g))
                    decls.append(d)
                    groups.append(group)
                    gvars[d.name.lower()] = d
                    layout.add_field(d.name, vtype, None, d.comment)
            layout.finish(require_layout=False)
            self.gvl_layouts[name] = (layout, groups)
            self._gvl_decls[name] = (decls, where)

    # --- code generation ----------------------------------------------------------------
    def _emit(self) -> None:
        c = self.c
        for fn in c.functions.values():
            emit_function(c, fn)
        done: set[str] = set()

        def emit(fb: FbType, pou: _Pou) -> None:
            if fb.name.lower() in done:
                return
            if fb.base is not None and fb.base.kind != "builtin":
                emit(fb.base, self._fbs[fb.base.name.lower()][1])
            temps = [d for d in fb.vars.values() if d.direction == "temp"]
            emit_fb_class(c, fb, pou.impl, pou.where, temps)
            done.add(fb.name.lower())

        for fb, pou in self._fbs.values():
            emit(fb, pou)
        for name, (decls, where) in self._gvl_decls.items():
            emit_gvl_factory(c, name, decls, where)
        self.source = "\n".join(c.out.lines) + "\n"
        self.origin = list(c.out.origin)
        try:
            self.code = compile(self.source, GENERATED_FILENAME, "exec")
        except SyntaxError as exc:  # a compiler bug, not a user error: show where
            origin = self.origin[(exc.lineno or 1) - 1]
            raise StCompileError(f"{origin}: internal error, generated code does not compile: "
                                 f"{exc.msg}: {exc.text!r}") from exc
        self.program_names = [fb.name for fb in c.programs.values()]

    # --- public -------------------------------------------------------------------------
    def gvl_name(self, name: str) -> str:
        found = self.c.gvls.get(name.lower())
        if found is None:
            raise KeyError(f"no GVL {name!r}")
        return found[0]

    def new_namespace(self, rt: Runtime) -> dict[str, Any]:
        ns: dict[str, Any] = {
            "__name__": "plc_mock.st.generated",
            "_rt": rt,
            "_tc": rt.tcunit,
            "_math": math,
            "_f32": types.f32,
            "_idiv": _idiv_py,
            "_imod": _imod_py,
            "_round": _round_half_away,
            "_expt": lambda a, b: float(a) ** float(b),
            "_to_string": _to_string,
            "_ix": _ix,
            "_assign": types.assign_value,
            "_SimAxis": stdlib.SimAxis,
            "_ext_feed": stdlib.ext_set_point_gen_feed,
            "_FbBase": _FbBase,
            "_c_FB_TestSuite": FB_TestSuite,
        }
        for name, cls in stdlib.BUILTIN_FBS.items():
            ns[f"_c_{name}"] = cls
        for ref, stype in self.c.type_refs.values():
            ns[ref] = stype
        exec(self.code, ns)  # noqa: S102 - our own generated module
        return ns

    def instantiate(self, programs: list[str] | tuple[str, ...] = ("MAIN",), cycle_ms: int = 10,
                    **kwargs: Any) -> Runtime:
        """A fresh runtime scheduling ``programs`` (in this order) every ``cycle_ms``."""
        return Runtime(self, list(programs), cycle_ms, **kwargs)

    def tcunit_tests(self) -> list[tuple[str, str]]:
        """(suite FB, test name) of every ``TEST('...')`` in the sources, in order."""
        found: list[tuple[str, str]] = []
        for fb, pou in self._fbs.values():
            base = fb
            while base.base is not None:
                base = base.base
            if base.name != "FB_TestSuite":
                continue
            for _node, mimpl, _ in pou.methods.values():
                for st in (mimpl.statements if mimpl else []):
                    if isinstance(st, tf.FunctionCallStatement) and \
                            str(getattr(st.name, "name", "")).upper() == "TEST":
                        found.append((fb.name, str(st.parameters[0].value.value)[1:-1]))
        return found


_PARSED: dict[str, list[tuple[str, list]]] = {}


def _cache_dir() -> Path:
    base = os.environ.get("CDPR_CACHE_DIR") or str(Path.home() / ".cache" / "cdpr-gateway")
    return Path(base) / "st-parse"


def _parse_cached(path: Path, rel: str) -> list[tuple[str, list]]:
    """blark's transformed items of one file, cached by content (blark's Earley parser needs
    seconds per POU; the cache makes a reload of unchanged files take milliseconds)."""
    content = path.read_bytes()
    key = hashlib.sha256(content + f"|{blark.__version__}|{_CACHE_FORMAT}".encode()).hexdigest()
    found = _PARSED.get(key)
    if found is not None:
        return found
    disk = _cache_dir() / f"{key}.pickle"
    try:
        found = pickle.loads(disk.read_bytes())
    except Exception:  # noqa: BLE001 - a missing or unreadable cache entry just means: parse
        found = None
    if found is None:
        try:
            results = list(blark.parse.parse(path))
        except Exception as exc:  # noqa: BLE001 - blark raises many kinds on bad XML
            raise StCompileError(f"{rel}:1: cannot read: {exc}") from exc
        found = []
        for result in results:
            if result.exception is not None:
                line = getattr(result.exception, "line", 1)
                raise StCompileError(f"{rel}:{line}: does not parse: "
                                     f"{str(result.exception).splitlines()[0]}")
            identifier = result.item.identifier if result.item else ""
            found.append((identifier, list(result.transform().items)))
        try:
            disk.parent.mkdir(parents=True, exist_ok=True)
            with atomic_write(disk) as handle:
                handle.write(pickle.dumps(found))
        except OSError:
            pass                     # a read-only home only costs parse time
    _PARSED[key] = found
    return found


def _ix(index: int, lo: int, hi: int) -> int:
    if lo <= index <= hi:
        return index - lo
    raise IndexError(f"array index {index} outside [{lo}..{hi}]")


def _to_string(value: Any) -> str:
    if isinstance(value, bool):
        return "TRUE" if value else "FALSE"
    return str(value)


def load_project(root: Path | str) -> Project:
    """Parse and compile the PLC project at or below ``root``: a folder holding one
    ``.plcproj``, or the ``.plcproj`` itself (raises StCompileError ``file:line: reason``)."""
    return Project(Path(root))
