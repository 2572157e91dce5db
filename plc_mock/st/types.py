"""ST data types: their Python value, their TwinCAT memory layout and byte codec.

Every value the executor holds is a plain Python object:

    BOOL -> bool (an int when ADS wrote a byte other than 0/1: it is kept as it is);
    integers, enums -> int; REAL/LREAL -> float (REAL rounded to float32 after every
    operation and on every store); TIME -> int milliseconds, LTIME -> int nanoseconds;
    STRING -> str; ARRAY -> list (index 0 holds the lower bound); STRUCT -> an
    instance of a generated slotted class; FB instance -> generated class.

Layout follows TwinCAT 3 on x64: little-endian, natural alignment capped by the
struct's ``{attribute 'pack_mode' := 'N'}`` (8 when absent). Types without a
memory image (function blocks, AXIS_REF) have ``size = None`` and never appear in
the symbol table.
"""

from __future__ import annotations

import keyword
import struct
from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain
from typing import Any

__all__ = [
    "StType",
    "ElementaryType",
    "EnumType",
    "ArrayType",
    "StructType",
    "OpaqueType",
    "Field",
    "ELEMENTARY",
    "py_name",
    "f32",
]

ADST_INT8, ADST_UINT8, ADST_INT16, ADST_UINT16 = 16, 17, 2, 18
ADST_INT32, ADST_UINT32, ADST_INT64, ADST_UINT64 = 3, 19, 20, 21
ADST_REAL32, ADST_REAL64, ADST_STRING, ADST_BIT, ADST_BIGTYPE = 4, 5, 30, 33, 65

_F32 = struct.Struct("<f")


def f32(value: float) -> float:
    """Round a Python float to the nearest float32, as a REAL store does."""
    return _F32.unpack(_F32.pack(value))[0]


def py_name(st_name: str) -> str:
    """The Python attribute that holds ST variable ``st_name`` (keywords get a ``_``)."""
    return st_name + "_" if keyword.iskeyword(st_name) else st_name


class StType:
    """Base of all types. ``size`` is None for types without a memory image."""

    name: str
    size: int | None
    align: int
    ads_type: int

    @property
    def has_layout(self) -> bool:
        return self.size is not None

    def default(self) -> Any:
        raise NotImplementedError

    # Flat codec: the value as a sequence of struct-module items in layout order.
    @property
    def flat_fmt(self) -> str:
        raise NotImplementedError

    def flatten(self, value: Any, out: list) -> None:
        raise NotImplementedError

    def load_into(self, target: Any, values: tuple, pos: int) -> int:
        """Write ``values[pos:]`` into the existing composite ``target``; returns new pos."""
        raise NotImplementedError

    def coerce(self, value: Any, where: str) -> Any:
        """Check a Python value given through the memory API and return the stored form."""
        raise NotImplementedError

    def to_plain(self, value: Any) -> Any:
        return value

    # Byte image (MEMCPY): the value in its TwinCAT layout, and back.
    def _codec(self) -> struct.Struct:
        codec = self.__dict__.get("_image_codec")
        if codec is None:
            codec = self.__dict__["_image_codec"] = struct.Struct("<" + self.flat_fmt)
        return codec

    def image(self, value: Any) -> bytes:
        flat: list = []
        self.flatten(value, flat)
        return self._codec().pack(*flat)

    def from_image(self, value: Any, data: bytes) -> Any:
        """``value`` overwritten by ``data`` (composites in place); returns the new value."""
        values = self._codec().unpack(data)
        if isinstance(self, (ElementaryType, EnumType)):
            return self.from_flat(values[0])
        self.load_into(value, values, 0)
        return value

    def memcpy(self, dst: Any, src_type: StType, src: Any, n: int) -> Any:
        """MEMCPY(ADR(dst), ADR(src), n): the first ``n`` bytes of ``src``'s image over
        ``dst``'s; returns ``dst``'s new value."""
        data = src_type.image(src)[:n] + self.image(dst)[n:]
        return self.from_image(dst, data)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


@dataclass(eq=False, repr=False)
class ElementaryType(StType):
    name: str
    fmt: str          # struct-module code
    size: int
    kind: str         # "bool" | "int" | "real" | "time" | "string"
    ads_type: int
    signed: bool = False
    time_unit_ns: int = 0   # TIME: 1_000_000 (ms); LTIME: 1 (ns)

    def __post_init__(self) -> None:
        self.align = 1 if self.kind == "string" else min(self.size, 8)
        self.bits = self.size * 8
        self.mask = (1 << self.bits) - 1
        self.min = -(1 << (self.bits - 1)) if self.signed else 0
        self.max = (1 << (self.bits - 1)) - 1 if self.signed else self.mask

    @property
    def is_integer(self) -> bool:
        return self.kind in ("int", "time")

    def wrap(self, value: int) -> int:
        """Two's-complement wrap-around of an integer into this type's range."""
        value &= self.mask
        if self.signed and value > self.max:
            value -= 1 << self.bits
        return value

    def default(self) -> Any:
        return {"bool": False, "int": 0, "time": 0, "real": 0.0, "string": ""}[self.kind]

    @property
    def flat_fmt(self) -> str:
        return self.fmt

    def flatten(self, value: Any, out: list) -> None:
        out.append(value.encode("latin-1") if self.kind == "string" else value)

    def from_flat(self, item: Any) -> Any:
        if self.kind == "string":
            return item.split(b"\0", 1)[0].decode("latin-1")
        if self.kind == "bool":
            # TwinCAT defines only 0 and 1 for a BOOL; any other byte written over ADS is kept
            # as it is (an int), so ST that copies the byte out (MEMCPY) sees what was sent.
            return item == 1 if item <= 1 else item
        return item

    def coerce(self, value: Any, where: str) -> Any:
        from .errors import SymbolError

        if self.kind == "bool":
            if isinstance(value, bool) or value in (0, 1):
                return bool(value)
        elif self.kind in ("int", "time"):
            if isinstance(value, int) and not isinstance(value, bool):
                if self.min <= value <= self.max:
                    return value
                raise SymbolError(f"{where}: {value} is out of range for {self.name}")
        elif self.kind == "real":
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                return f32(float(value)) if self.size == 4 else float(value)
        elif self.kind == "string":
            if isinstance(value, str) and len(value.encode("latin-1")) < self.size:
                return value
        raise SymbolError(f"{where}: {value!r} is not a valid {self.name}")


def _int(name: str, fmt: str, size: int, signed: bool, ads: int) -> ElementaryType:
    return ElementaryType(name, fmt, size, "int", ads, signed)


ELEMENTARY: dict[str, ElementaryType] = {
    t.name: t
    for t in (
        ElementaryType("BOOL", "B", 1, "bool", ADST_BIT),   # the byte, not coerced to 0/1
        _int("BYTE", "B", 1, False, ADST_UINT8),
        _int("WORD", "H", 2, False, ADST_UINT16),
        _int("DWORD", "I", 4, False, ADST_UINT32),
        _int("LWORD", "Q", 8, False, ADST_UINT64),
        _int("SINT", "b", 1, True, ADST_INT8),
        _int("USINT", "B", 1, False, ADST_UINT8),
        _int("INT", "h", 2, True, ADST_INT16),
        _int("UINT", "H", 2, False, ADST_UINT16),
        _int("DINT", "i", 4, True, ADST_INT32),
        _int("UDINT", "I", 4, False, ADST_UINT32),
        _int("LINT", "q", 8, True, ADST_INT64),
        _int("ULINT", "Q", 8, False, ADST_UINT64),
        ElementaryType("REAL", "f", 4, "real", ADST_REAL32, True),
        ElementaryType("LREAL", "d", 8, "real", ADST_REAL64, True),
        ElementaryType("TIME", "I", 4, "time", ADST_UINT32, False, 1_000_000),
        ElementaryType("LTIME", "Q", 8, "time", ADST_UINT64, False, 1),
    )
}


def string_type(length: int = 80) -> ElementaryType:
    return ElementaryType(f"STRING({length})", f"{length + 1}s", length + 1, "string", ADST_STRING)


ELEMENTARY["STRING"] = string_type(80)


@dataclass(eq=False, repr=False)
class EnumType(StType):
    name: str
    base: ElementaryType
    members: dict[str, int]          # declared spelling -> value

    def __post_init__(self) -> None:
        self.size = self.base.size
        self.align = self.base.align
        self.ads_type = self.base.ads_type
        self.by_lower = {k.lower(): (k, v) for k, v in self.members.items()}
        self.default_value = next(iter(self.members.values()), 0)

    def default(self) -> int:
        return self.default_value

    @property
    def flat_fmt(self) -> str:
        return self.base.fmt

    def flatten(self, value: Any, out: list) -> None:
        out.append(value)

    def from_flat(self, item: Any) -> Any:
        return item

    def coerce(self, value: Any, where: str) -> int:
        from .errors import SymbolError

        if isinstance(value, str):
            found = self.by_lower.get(value.rsplit(".", 1)[-1].lower())
            if found is None:
                raise SymbolError(f"{where}: {value!r} is not a member of {self.name}")
            return found[1]
        return self.base.coerce(value, where)


@dataclass(eq=False, repr=False)
class ArrayType(StType):
    elem: StType
    lo: int
    hi: int

    def __post_init__(self) -> None:
        self.length = self.hi - self.lo + 1
        if self.length <= 0:
            raise ValueError(f"empty array range [{self.lo}..{self.hi}]")
        self.name = f"ARRAY [{self.lo}..{self.hi}] OF {self.elem.name}"
        self.size = None if self.elem.size is None else self.elem.size * self.length
        self.align = self.elem.align if self.size is not None else 1
        self.ads_type = self.elem.ads_type if self.size is not None else ADST_BIGTYPE
        self._scalar_elem = isinstance(self.elem, (ElementaryType, EnumType)) and not (
            isinstance(self.elem, ElementaryType) and self.elem.kind == "string"
        )

    def default(self) -> list:
        make = self.elem.default
        return [make() for _ in range(self.length)]

    @property
    def flat_fmt(self) -> str:
        return self.elem.flat_fmt * self.length

    def flatten(self, value: list, out: list) -> None:
        if self._scalar_elem:
            out.extend(value)
        elif isinstance(self.elem, StructType) and self.elem._fast_flatten is not None:
            out.extend(chain.from_iterable(map(self.elem._fast_flatten, value)))
        else:
            flatten = self.elem.flatten
            for item in value:
                flatten(item, out)

    def load_into(self, target: list, values: tuple, pos: int) -> int:
        elem = self.elem
        if self._scalar_elem and not (isinstance(elem, ElementaryType) and elem.kind == "bool"):
            target[:] = values[pos:pos + self.length]
            return pos + self.length
        if isinstance(elem, ElementaryType):  # strings and BOOL bytes
            for i in range(self.length):
                target[i] = elem.from_flat(values[pos])
                pos += 1
            return pos
        for item in target:
            pos = elem.load_into(item, values, pos)
        return pos

    def coerce(self, value: Any, where: str) -> list:
        from .errors import SymbolError

        if not isinstance(value, (list, tuple)) or len(value) != self.length:
            raise SymbolError(f"{where}: expected {self.length} items for {self.name}")
        return [self.elem.coerce(v, f"{where}[{self.lo + i}]") for i, v in enumerate(value)]

    def to_plain(self, value: list) -> list:
        return [self.elem.to_plain(v) for v in value]


@dataclass(eq=False, repr=False)
class Field:
    name: str                     # declared spelling
    type: StType
    offset: int                   # byte offset inside the struct (-1 without layout)
    default: Callable[[], Any]    # fresh initial value (declared initialiser or type default)
    comment: str = ""

    @property
    def attr(self) -> str:
        return py_name(self.name)


class StructType(StType):
    """A STRUCT DUT (also used for the variable list of a GVL)."""

    def __init__(self, name: str, pack_mode: int = 8) -> None:
        self.name = name
        self.pack_mode = pack_mode
        self.fields: list[Field] = []
        self.by_lower: dict[str, Field] = {}
        self.size: int | None = 0
        self.align = 1
        self.ads_type = ADST_BIGTYPE
        self.cls: type | None = None

    def add_field(self, name: str, ftype: StType, default: Callable[[], Any] | None = None,
                  comment: str = "") -> Field:
        if name.lower() in self.by_lower:
            raise ValueError(f"{self.name}: {name} declared twice")
        offset = -1
        if ftype.size is not None and self.size is not None:
            align = min(ftype.align, self.pack_mode)
            offset = -(-self.size // align) * align
            self.size = offset + ftype.size
            self.align = max(self.align, align)
        field = Field(name, ftype, offset, default or ftype.default, comment)
        self.fields.append(field)
        self.by_lower[name.lower()] = field
        return field

    def finish(self, require_layout: bool = True) -> None:
        """Pad the size to the struct's alignment and build the Python class."""
        if any(f.type.size is None for f in self.fields):
            if require_layout:
                bad = next(f for f in self.fields if f.type.size is None)
                raise ValueError(f"{self.name}.{bad.name}: {bad.type.name} has no memory layout")
        if self.size is not None:
            self.size = -(-self.size // self.align) * self.align
        self.layout_fields = [f for f in self.fields if f.type.size is not None]
        self.cls = _make_struct_class(self)
        self._fmt = self._build_fmt()
        self._fast_flatten = _make_fast_flatten(self)

    def _build_fmt(self) -> str:
        parts, pos = [], 0
        for f in self.layout_fields:
            if f.offset > pos:
                parts.append(f"{f.offset - pos}x")
            parts.append(f.type.flat_fmt)
            assert f.type.size is not None  # layout_fields are the fields with a memory image
            pos = f.offset + f.type.size
        if self.size is not None and self.size > pos:
            parts.append(f"{self.size - pos}x")
        return "".join(parts)

    def default(self) -> Any:
        assert self.cls is not None  # built when the struct's fields are complete
        return self.cls()

    @property
    def flat_fmt(self) -> str:
        return self._fmt

    def flatten(self, value: Any, out: list) -> None:
        if self._fast_flatten is not None:
            out.extend(self._fast_flatten(value))
            return
        for f in self.layout_fields:
            t = f.type
            if isinstance(t, (ElementaryType, EnumType)) and getattr(t, "kind", "") != "string":
                out.append(getattr(value, f.attr))
            else:
                t.flatten(getattr(value, f.attr), out)

    def load_into(self, target: Any, values: tuple, pos: int) -> int:
        for f in self.layout_fields:
            t = f.type
            if isinstance(t, (ElementaryType, EnumType)):
                setattr(target, f.attr, t.from_flat(values[pos]))
                pos += 1
            else:
                pos = t.load_into(getattr(target, f.attr), values, pos)
        return pos

    def coerce(self, value: Any, where: str) -> Any:
        from .errors import SymbolError

        if not isinstance(value, dict):
            raise SymbolError(f"{where}: expected a dict of fields for {self.name}")
        assert self.cls is not None  # built when the struct's fields are complete
        obj = self.cls()
        for key, item in value.items():
            f = self.by_lower.get(str(key).lower())
            if f is None:
                raise SymbolError(f"{where}: {self.name} has no field {key!r}")
            setattr(obj, f.attr, f.type.coerce(item, f"{where}.{f.name}"))
        return obj

    def to_plain(self, value: Any) -> dict:
        return {f.name: f.type.to_plain(getattr(value, f.attr)) for f in self.fields}


class OpaqueType(StType):
    """A type without memory image whose value a factory makes (FB classes, AXIS_REF)."""

    def __init__(self, name: str, factory: Callable[[], Any]) -> None:
        self.name = name
        self.size = None
        self.align = 1
        self.ads_type = ADST_BIGTYPE
        self.factory = factory

    def default(self) -> Any:
        return self.factory()


def assign_value(stype: StType, target: Any, source: Any) -> None:
    """Copy ``source`` into the existing composite ``target`` (ST := on a struct/array)."""
    if isinstance(stype, StructType):
        for f in stype.fields:
            t = f.type
            if isinstance(t, (StructType, ArrayType)):
                assign_value(t, getattr(target, f.attr), getattr(source, f.attr))
            else:
                setattr(target, f.attr, getattr(source, f.attr))
    elif isinstance(stype, ArrayType):
        if isinstance(stype.elem, (StructType, ArrayType)):
            for dst, src in zip(target, source, strict=True):
                assign_value(stype.elem, dst, src)
        else:
            target[:] = source
    else:
        raise TypeError(f"cannot assign a {stype.name} by value")


def _is_plain_scalar(t: StType) -> bool:
    return isinstance(t, EnumType) or (isinstance(t, ElementaryType) and t.kind != "string")


def _make_fast_flatten(stype: StructType) -> Callable[[Any], tuple] | None:
    """A generated ``value -> tuple`` for structs of scalars and scalar arrays (the ring
    buffer's ST_TorqueSample): one tuple display instead of a loop over fields."""
    parts = []
    for f in stype.layout_fields:
        if _is_plain_scalar(f.type):
            parts.append(f"v.{f.attr}")
        elif isinstance(f.type, ArrayType) and _is_plain_scalar(f.type.elem):
            parts.append(f"*v.{f.attr}")
        else:
            return None
    if not parts:
        return None
    namespace: dict[str, Any] = {}
    exec(f"def flatten(v):\n    return ({', '.join(parts)},)\n", namespace)  # noqa: S102
    return namespace["flatten"]


def _make_struct_class(stype: StructType) -> type:
    attrs = tuple(f.attr for f in stype.fields)
    inits = tuple((f.attr, f.default) for f in stype.fields)

    def __init__(self) -> None:
        for attr, make in inits:
            setattr(self, attr, make())

    def __repr__(self) -> str:
        inner = ", ".join(f"{a}={getattr(self, a)!r}" for a in attrs)
        return f"{stype.name}({inner})"

    def _assign(self, other: Any) -> None:
        assign_value(stype, self, other)

    return type(stype.name, (), {
        "__slots__": attrs, "__init__": __init__, "__repr__": __repr__, "_assign": _assign,
        "_st_type": stype,
    })
