"""ADS symbol and data type entries, built from the ST executor's types.

TwinCAT 3 describes every symbol with an ``AdsSymbolEntry`` (symbol upload
0xF00B, symbol info by name 0xF009) and every type with an
``AdsDatatypeEntry`` (data type upload 0xF00E, data type info by name
0xF011). Clients that decode by name (ads-client, TwinCAT's own ADS .NET)
walk the entries: a struct lists its members as sub-items (name, type name,
offset, size), an array names its element type and bounds, an enum its base
type and values, and a base type ends the walk (no type name, flag
``DataType``).

Nothing here holds a second copy of a layout: the entries are computed from
the ``StType`` objects of the executor's GVL layouts (``plc_mock.st.types``),
the same objects that produce the bytes a read returns.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping
from typing import Protocol

from plc_mock.st.types import (
    ELEMENTARY,
    ArrayType,
    EnumType,
    StructType,
    StType,
)

__all__ = [
    "DataTypeCatalog",
    "SYMBOL_FLAG_READ_ONLY",
    "normalised_type_name",
    "symbol_entry",
]

class SymbolLike(Protocol):
    """What an entry needs of a symbol (``plc_mock.st`` ``SymbolInfo``)."""

    name: str
    type_name: str
    size: int
    index_group: int
    index_offset: int
    ads_type: int
    comment: str


# AdsDatatypeEntry flags (ADSDATATYPEFLAG_*)
DATATYPE_FLAG_DATATYPE = 0x0001
DATATYPE_FLAG_DATAITEM = 0x0002
DATATYPE_FLAG_ENUMINFOS = 0x2000
# AdsSymbolEntry flags (ADSSYMBOLFLAG_*)
SYMBOL_FLAG_READ_ONLY = 0x0020
DATATYPE_ENTRY_VERSION = 1

_SYMBOL_HEAD = struct.Struct("<IIIIIHHHHH")       # length, group, offset, size, ADST, flags,
#                                                   array dims, name/type/comment lengths
_DATATYPE_HEAD = struct.Struct("<IIIIIIIIHHHHH")  # length, version, hash, type hash, size,
#                                                   offset, ADST, flags, name/type/comment
#                                                   lengths, array dims, sub-items


def normalised_type_name(name: str) -> str:
    """Lookup key of a type name: ``ARRAY[1..4] OF REAL`` == ``array [1..4] of real``."""
    return "".join(name.split()).lower()


def _strings(*texts: str) -> bytes:
    return b"".join(text.encode("utf-8") + b"\0" for text in texts)


def _array_infos(stype: StType) -> tuple[int, bytes]:
    if not isinstance(stype, ArrayType):
        return 0, b""
    return 1, struct.pack("<iI", stype.lo, stype.length)


def symbol_entry(symbol: SymbolLike, stype: StType | None, flags: int = 0) -> bytes:
    """One ``AdsSymbolEntry``: address, size, ADS type, flags, names, array bounds.

    ``stype`` is the symbol's type (for its array bounds); None gives none.
    """
    dims, infos = _array_infos(stype) if stype is not None else (0, b"")
    encoded = [text.encode("utf-8") for text in (symbol.name, symbol.type_name,
                                                 symbol.comment or "")]
    tail = b"".join(text + b"\0" for text in encoded) + infos
    return _SYMBOL_HEAD.pack(_SYMBOL_HEAD.size + len(tail), symbol.index_group,
                             symbol.index_offset, symbol.size, symbol.ads_type, flags, dims,
                             *(len(text) for text in encoded)) + tail


def _ads_type(stype: StType) -> int:
    return 65 if isinstance(stype, StructType) else stype.ads_type  # 65: ADST_BIGTYPE


def _base_type_name(stype: StType) -> str:
    """The ``type`` field: what the entry refers on to ("" ends the walk)."""
    if isinstance(stype, ArrayType):
        return stype.elem.name
    if isinstance(stype, EnumType):
        return stype.base.name
    return ""


def _entry(name: str, type_name: str, stype: StType, *, offset: int, flags: int,
           comment: str, sub_items: Iterable[bytes] = (), enum_infos: bytes = b"") -> bytes:
    sub_items = list(sub_items)
    dims, infos = _array_infos(stype)
    tail = _strings(name, type_name, comment) + infos + b"".join(sub_items) + enum_infos
    head = _DATATYPE_HEAD.pack(
        _DATATYPE_HEAD.size + len(tail), DATATYPE_ENTRY_VERSION, 0, 0, stype.size, offset,
        _ads_type(stype), flags, len(name.encode("utf-8")), len(type_name.encode("utf-8")),
        len(comment.encode("utf-8")), dims, len(sub_items))
    return head + tail


def datatype_entry(stype: StType) -> bytes:
    """The ``AdsDatatypeEntry`` of a type, as data type info by name answers it."""
    flags = DATATYPE_FLAG_DATATYPE
    sub_items: list[bytes] = []
    enum_infos = b""
    if isinstance(stype, StructType):
        # A member names its own type; the client looks that type up in turn.
        sub_items = [_entry(f.name, f.type.name, f.type, offset=f.offset,
                            flags=DATATYPE_FLAG_DATAITEM, comment=f.comment)
                     for f in stype.layout_fields]
    elif isinstance(stype, EnumType):
        flags |= DATATYPE_FLAG_ENUMINFOS
        value = struct.Struct("<" + stype.base.fmt)
        enum_infos = struct.pack("<H", len(stype.members)) + b"".join(
            struct.pack("<B", len(member.encode("utf-8"))) + _strings(member)
            + value.pack(number) for member, number in stype.members.items())
    return _entry(stype.name, _base_type_name(stype), stype, offset=0, flags=flags,
                  comment="", sub_items=sub_items, enum_infos=enum_infos)


class DataTypeCatalog:
    """Every type a symbol uses (DUTs, enums, arrays, strings) and the base types.

    Built by walking the GVL layouts: each variable's type, and recursively
    its members' and elements' types. Types without a memory image (function
    blocks) have no entry, as they have no symbol.
    """

    def __init__(self, gvl_layouts: Mapping[str, StructType]) -> None:
        self.types: dict[str, StType] = {}
        for base in ELEMENTARY.values():
            self._add(base)
        for layout in gvl_layouts.values():
            for field in layout.fields:
                self._add(field.type)
        self.entries = {key: datatype_entry(stype) for key, stype in self.types.items()}
        self.upload = b"".join(self.entries.values())

    def _add(self, stype: StType) -> None:
        key = normalised_type_name(stype.name)
        if stype.size is None or key in self.types:
            return
        self.types[key] = stype
        if isinstance(stype, ArrayType):
            self._add(stype.elem)
        elif isinstance(stype, EnumType):
            self._add(stype.base)
        elif isinstance(stype, StructType):
            for field in stype.layout_fields:
                self._add(field.type)

    def entry(self, name: str) -> bytes | None:
        """The entry of the type called ``name`` (case and spaces ignored), or None."""
        return self.entries.get(normalised_type_name(name.strip("\0")))

    def type_of(self, name: str) -> StType | None:
        return self.types.get(normalised_type_name(name))
