"""GVL memory addressed by symbol name and as raw bytes in the TwinCAT layout.

The globals live as Python values inside one object per GVL (see types.py);
bytes are produced and consumed on demand with one precompiled ``struct.Struct``
per symbol path, so a byte write is seen by the program on its next cycle and a
byte read returns what the last cycle left. All access takes the runtime's lock,
so a 16-byte ``stGateway`` write never interleaves with a cycle.

Paths are case-insensitive, dotted, with ``[i]`` subscripts in declared bounds:
``GVL_CDPR.aTorqueBuffer[7].afTorque[2]``.
"""

from __future__ import annotations

import re
import struct
import threading
from dataclasses import dataclass
from typing import Any

from .errors import SymbolError
from .types import ADST_BIGTYPE, ArrayType, ElementaryType, EnumType, StructType, StType

__all__ = ["SymbolInfo", "Memory", "INDEX_GROUP_MEMORY", "INDEX_GROUP_INPUTS",
           "INDEX_GROUP_OUTPUTS"]

INDEX_GROUP_MEMORY = 0x4040   # TwinCAT PLC %M area (ordinary VAR_GLOBAL)
INDEX_GROUP_INPUTS = 0xF020   # process image of inputs (AT %I*)
INDEX_GROUP_OUTPUTS = 0xF030  # process image of outputs (AT %Q*)


@dataclass(frozen=True)
class SymbolInfo:
    """One addressable symbol, as an ADS server would list it."""

    name: str                  # "GVL_CDPR.stGateway" (declared spelling)
    type_name: str             # "ST_GatewayStatus", "UDINT", "ARRAY [0..511] OF ST_TorqueSample"
    size: int                  # bytes in the TwinCAT layout
    index_group: int
    index_offset: int
    ads_type: int              # pyads ADST_* of a scalar/enum (enum: its base); 65 for STRUCT/ARRAY
    comment: str = ""
    array_bounds: tuple[int, int] | None = None   # (lo, hi) for arrays
    element_type: str | None = None               # element type name for arrays
    fields: tuple[str, ...] = ()                  # member names for structs


@dataclass
class _Access:
    steps: tuple[tuple[bool, Any], ...]   # (is_index, attr-or-list-position)
    stype: StType
    codec: struct.Struct
    info: SymbolInfo


_PATH_PART = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*((?:\[\s*-?\d+\s*\])*)\s*")


class Memory:
    """Symbol table and byte/value access over the GVL objects of one runtime."""

    def __init__(self, gvls: dict[str, tuple[StructType, Any, list[int]]],
                 lock: threading.RLock) -> None:
        """``gvls``: GVL name -> (its layout type, its value object, per-field index groups)."""
        self._gvls = {name.lower(): (name, t, obj, groups)
                      for name, (t, obj, groups) in gvls.items()}
        self._lock = lock
        self._cache: dict[str, _Access] = {}
        self.symbols: dict[str, SymbolInfo] = {}
        self._offsets: dict[tuple[str, str], tuple[int, int]] = {}
        # Read-only values that live outside the GVL objects (the NC axes' NcToPlc data).
        self._computed: dict[str, tuple[SymbolInfo, struct.Struct, Any]] = {}
        next_offset = {INDEX_GROUP_MEMORY: 0, INDEX_GROUP_INPUTS: 0, INDEX_GROUP_OUTPUTS: 0}
        for name, (gtype, _obj, groups) in gvls.items():
            for field, group in zip(gtype.fields, groups, strict=True):
                if field.type.size is None:
                    continue
                align = min(field.type.align, 8)
                offset = -(-next_offset[group] // align) * align
                next_offset[group] = offset + field.type.size
                self._offsets[(name.lower(), field.name.lower())] = (group, offset)
                self._add_symbols(f"{name}.{field.name}", field.type, group, offset, field.comment)
        self._next_offset = next_offset

    def _add_symbols(self, path: str, stype: StType, group: int, offset: int, comment: str) -> None:
        self.symbols[path] = _info(path, stype, group, offset, comment)
        if isinstance(stype, StructType):
            for f in stype.layout_fields:
                self._add_symbols(f"{path}.{f.name}", f.type, group, offset + f.offset, f.comment)

    def add_computed(self, path: str, stype: ElementaryType, getter: Any, comment: str = ""
                     ) -> None:
        """A read-only input whose value ``getter()`` gives, addressed after the GVL inputs
        (by name, handle or address; not listed in ``symbols``, see ``computed_symbols``)."""
        offset = -(-self._next_offset[INDEX_GROUP_INPUTS] // 8) * 8
        self._next_offset[INDEX_GROUP_INPUTS] = offset + stype.size
        info = SymbolInfo(path, stype.name, stype.size, INDEX_GROUP_INPUTS, offset,
                          stype.ads_type, comment)
        self._computed[path.lower().replace(" ", "")] = (info, struct.Struct("<" + stype.fmt),
                                                         getter)

    @property
    def computed_symbols(self) -> list[SymbolInfo]:
        return [info for info, _codec, _getter in self._computed.values()]

    # --- resolution -------------------------------------------------------------------
    def resolve(self, path: str) -> SymbolInfo:
        """SymbolInfo of any path, array elements included; raises SymbolError."""
        computed = self._computed.get(path.lower().replace(" ", ""))
        if computed is not None:
            return computed[0]
        return self._access(path).info

    def _access(self, path: str) -> _Access:
        key = path.lower().replace(" ", "")
        found = self._cache.get(key)
        if found is not None:
            return found
        parts = path.split(".")
        if len(parts) < 2 or parts[0].strip().lower() not in self._gvls:
            raise SymbolError(f"unknown symbol {path!r}: it must start with a GVL name "
                              f"({', '.join(n for n, *_ in self._gvls.values())})")
        gname, gtype, _obj, _groups = self._gvls[parts[0].strip().lower()]
        stype: StType = gtype
        steps: list[tuple[bool, Any]] = []
        shown = gname
        group = offset = 0
        for depth, part in enumerate(parts[1:]):
            m = _PATH_PART.fullmatch(part)
            if m is None or not isinstance(stype, StructType):
                raise SymbolError(f"unknown symbol {path!r}: bad element {part!r}")
            field = stype.by_lower.get(m.group(1).lower())
            if field is None or field.type.size is None:
                raise SymbolError(f"unknown symbol {path!r}: {shown} has no member {m.group(1)!r}")
            if depth == 0:
                group, offset = self._offsets[(gname.lower(), field.name.lower())]
            else:
                offset += field.offset
            steps.append((False, field.attr))
            stype = field.type
            shown += "." + field.name
            for index_text in re.findall(r"-?\d+", m.group(2)):
                index = int(index_text)
                if not isinstance(stype, ArrayType):
                    raise SymbolError(f"unknown symbol {path!r}: {shown} is not an array")
                if not stype.lo <= index <= stype.hi:
                    raise SymbolError(f"symbol {path!r}: index {index} outside "
                                      f"[{stype.lo}..{stype.hi}] of {shown}")
                steps.append((True, index - stype.lo))
                assert stype.elem.size is not None  # an array with a memory image (size checked)
                offset += (index - stype.lo) * stype.elem.size
                stype = stype.elem
                shown += f"[{index}]"
        known = self.symbols.get(shown)
        comment = known.comment if known is not None else ""
        access = _Access(tuple(steps), stype, struct.Struct("<" + stype.flat_fmt),
                         _info(shown, stype, group, offset, comment))
        self._cache[key] = access
        return access

    def _owner(self, path: str, access: _Access) -> Any:
        obj = self._gvls[path.split(".", 1)[0].strip().lower()][2]
        for is_index, key in access.steps[:-1]:
            obj = obj[key] if is_index else getattr(obj, key)
        return obj

    # --- bytes ------------------------------------------------------------------------
    def read_bytes(self, path: str) -> bytes:
        """The symbol's current value in its TwinCAT byte layout."""
        computed = self._computed.get(path.lower().replace(" ", ""))
        if computed is not None:
            with self._lock:
                return computed[1].pack(computed[2]())
        access = self._access(path)
        with self._lock:
            owner = self._owner(path, access)
            is_index, key = access.steps[-1]
            value = owner[key] if is_index else getattr(owner, key)
            stype = access.stype
            if isinstance(stype, (ElementaryType, EnumType)):
                return access.codec.pack(value.encode("latin-1") if isinstance(value, str)
                                         else value)
            flat: list = []
            stype.flatten(value, flat)
        return access.codec.pack(*flat)

    def write_bytes(self, path: str, data: bytes) -> None:
        """Overwrite the symbol from bytes in its layout (exactly ``size`` bytes)."""
        access = self._access(path)
        if len(data) != access.info.size:
            raise SymbolError(f"symbol {access.info.name}: {len(data)} bytes given, "
                              f"its type {access.info.type_name} has {access.info.size}")
        values = access.codec.unpack(data)
        stype = access.stype
        with self._lock:
            owner = self._owner(path, access)
            is_index, key = access.steps[-1]
            if isinstance(stype, (ElementaryType, EnumType)):
                value = stype.from_flat(values[0])
                if is_index:
                    owner[key] = value
                else:
                    setattr(owner, key, value)
            else:
                target = owner[key] if is_index else getattr(owner, key)
                stype.load_into(target, values, 0)

    # --- Python values ----------------------------------------------------------------
    def get(self, path: str) -> Any:
        """The symbol's value: scalars as Python values, arrays as lists, structs as dicts."""
        computed = self._computed.get(path.lower().replace(" ", ""))
        if computed is not None:
            with self._lock:
                return computed[2]()
        access = self._access(path)
        with self._lock:
            owner = self._owner(path, access)
            is_index, key = access.steps[-1]
            value = owner[key] if is_index else getattr(owner, key)
            return access.stype.to_plain(value)

    def set(self, path: str, value: Any) -> None:
        """Assign a Python value (checked against the type; arrays/structs in place)."""
        access = self._access(path)
        stored = access.stype.coerce(value, access.info.name)
        with self._lock:
            owner = self._owner(path, access)
            is_index, key = access.steps[-1]
            if isinstance(access.stype, (StructType, ArrayType)):
                target = owner[key] if is_index else getattr(owner, key)
                if isinstance(access.stype, StructType):
                    for f_name, _item in value.items():
                        f = access.stype.by_lower[str(f_name).lower()]
                        if isinstance(f.type, (StructType, ArrayType)):
                            from .types import assign_value
                            assign_value(f.type, getattr(target, f.attr), getattr(stored, f.attr))
                        else:
                            setattr(target, f.attr, getattr(stored, f.attr))
                else:
                    from .types import assign_value
                    assign_value(access.stype, target, stored)
            elif is_index:
                owner[key] = stored
            else:
                setattr(owner, key, stored)


def _info(path: str, stype: StType, group: int, offset: int, comment: str) -> SymbolInfo:
    assert stype.size is not None  # symbols are only made of what has a memory image
    bounds = (stype.lo, stype.hi) if isinstance(stype, ArrayType) else None
    elem = stype.elem.name if isinstance(stype, ArrayType) else None
    fields = tuple(f.name for f in stype.layout_fields) if isinstance(stype, StructType) else ()
    ads_type = ADST_BIGTYPE if isinstance(stype, StructType) else stype.ads_type
    return SymbolInfo(path, stype.name, stype.size, group, offset, ads_type, comment,
                      bounds, elem, fields)
