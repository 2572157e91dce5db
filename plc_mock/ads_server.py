"""The mock CX5130's ADS server: TwinCAT-style symbol access over real AMS/TCP.

Owns the wire side of the mock PLC's ADS interface and nothing else. It is
built on ``pyads.testserver`` (``AdsTestServer`` for the listening socket,
``AdvancedHandler`` for the request model) but serves the bytes of the ST
executor's memory, not copies: every read and write goes through a
``PlcMemory`` (``read_bytes(name)`` / ``write_bytes(name, data)``) while
holding the cycle lock, so a request never sees half a PLC cycle and a write
lands whole before the next cycle.

What a client gets (AMS port 851, the TwinCAT 3 PLC runtime; docs/PLC_MOCK.md
has the table):

* read / write by the executor's index group (``0x4040`` PLC memory,
  ``0xF020`` inputs) and byte offset; by handle (``0xF003`` get handle, with
  TwinCAT 3's extended answer when the read length allows it, ``0xF005``
  value by handle, ``0xF006`` release); by name (``0xF004``);
* symbol info (``0xF009``), symbol version (``0xF008``, always 1), symbol
  upload (``0xF00C`` / ``0xF00F`` info, ``0xF00B`` upload), data type info by
  name (``0xF011``) and data type upload (``0xF00E``) for every type a symbol
  uses and the base types (``plc_mock.ads.datatypes``); sum read / write /
  read-write (``0xF080`` / ``0xF081`` / ``0xF082``);
* device notifications on any of those addresses, the PLC state (``0xF100``)
  and the symbol version (``plc_mock.ads.notifications``);
* ReadState (the real state), WriteControl RUN / STOP / RESET
  (``plc_mock.ads.state``), ReadDeviceInfo ("Plc30 App" 3.1.4024);
* port 10000 (the system service): ReadState, ReadDeviceInfo and the
  extended system state (read ``0xF0``), always RUN;
* names are case-insensitive, as in TwinCAT.

Errors are ADS device errors in the response's result field, the codes
TwinCAT uses: ``0x710`` symbol not found (name, handle, data type),
``0x702`` / ``0x703`` invalid index group / offset, ``0x705`` wrong size,
``0x704`` write refused (only ``GVL_CDPR.stGateway`` with its members, what a
gateway writes, and ``GVL_IO.bReset``, the operator's reset button, accept
writes; the mock itself feeds the other inputs), ``0x70B`` a WriteControl
state the runtime does not take, ``0x713`` transmission mode not supported,
``0x714`` unknown notification handle, ``0x716`` no more notification
handles, ``0x717`` notification too large, ``0x701`` any other service.
Requests for an AMS port other than 851 / 10000 get the AMS error 6 (target
port not found), requests for another AMS Net ID the AMS error 7 (target
machine not found).

The stock ``AdsClientConnection`` reads one ``recv(4096)`` per request, which
splits large frames and merges back-to-back ones, and keeps every request in
an unbounded history; ``_FramedConnection`` reads whole AMS/TCP frames and
keeps nothing.
"""

from __future__ import annotations

import bisect
import functools
import select
import socket
import struct
import threading
from collections.abc import Callable, Iterable, Mapping
from typing import Protocol

from pyads import constants
from pyads.testserver import AdsTestServer, AdvancedHandler
from pyads.testserver.handler import AmsPacket, AmsResponseData, logger
from pyads.testserver.testserver import AdsClientConnection

from plc_mock.ads.datatypes import (
    SYMBOL_FLAG_READ_ONLY,
    DataTypeCatalog,
    SymbolLike,
    symbol_entry,
)
from plc_mock.ads.notifications import DeviceNotifications, Session
from plc_mock.ads.state import PlcRunState

__all__ = [
    "ADS_TCP_PORT",
    "AMS_PORT_PLC",
    "ERR_INVALID_ACCESS",
    "ERR_INVALID_GROUP",
    "ERR_INVALID_OFFSET",
    "ERR_INVALID_SIZE",
    "ERR_NOT_SUPPORTED",
    "ERR_NOTIFY_HANDLE",
    "ERR_SYMBOL_NOT_FOUND",
    "WRITABLE_SYMBOLS",
    "MockAdsServer",
    "PlcAdsHandler",
    "PlcMemory",
    "SymbolTable",
]

ADS_TCP_PORT = 48898
AMS_PORT_PLC = 851
AMS_PORT_SYSTEM = 10000

# ADS return codes (Beckhoff infosys "ADS Return Codes")
ERR_DEVICE = 0x700
ERR_NOT_SUPPORTED = 0x701
ERR_INVALID_GROUP = 0x702
ERR_INVALID_OFFSET = 0x703
ERR_INVALID_ACCESS = 0x704
ERR_INVALID_SIZE = 0x705
ERR_INVALID_PARAMETER = 0x70B
ERR_SYMBOL_NOT_FOUND = 0x710
ERR_TRANSMODE = 0x713
ERR_NOTIFY_HANDLE = 0x714
ERR_NO_MORE_HANDLES = 0x716
ERR_NOTIFY_SIZE = 0x717
AMS_ERR_PORT_NOT_FOUND = 0x6
AMS_ERR_MACHINE_NOT_FOUND = 0x7

ADSCOMMAND_WRITECONTROL = 5
ADSCOMMAND_ADDNOTIFICATION = 6
ADSCOMMAND_DELNOTIFICATION = 7
ADSIGRP_SUMUP_READWRITE = 0xF082
ADSIGRP_SYM_VALBYNAME = 0xF004
ADSIGRP_SYM_UPLOADINFO = 0xF00C
ADSIGRP_SYM_DT_UPLOAD = 0xF00E
ADSIGRP_SYM_DT_INFOBYNAMEEX = 0xF011
ADSIGRP_DEVICE_DATA = 0xF100        # ADS state + device state of the runtime
ADSIGRP_SYSTEM_STATE_EX = 0xF0      # port 10000: extended TwinCAT system state
ADSTRANS_SERVERCYCLE, ADSTRANS_SERVERONCHA = 3, 4
ADSTRANS_SERVERCYCLE2, ADSTRANS_SERVERONCHA2 = 5, 6
ADSSTATE_RESET = 2
READ_ANY_LENGTH = 0xFFFFFFFF        # "as long as the symbol": clients that do not know its size

SYMBOL_VERSION = 1
TC_VERSION = (3, 1, 4024)
CODE_PAGE_UTF8 = 65001
UPLOAD_FLAGS = 0x3                  # 64-bit platform, base types included
MAX_NOTIFICATION_BYTES = 0x10000
PLC_CYCLE_100NS = 100_000           # the 10 ms task, in ADS time units

# What a client may write: the gateway's status (docs/INTERFACES.md section 3,
# gateway -> PLC) and the operator's reset button (clears latched gate faults;
# tests of fault recovery press it). Everything else is the PLC's own.
WRITABLE_SYMBOLS = ("GVL_CDPR.stGateway", "GVL_IO.bReset")


class PlcMemory(Protocol):
    """The ST executor's memory (``plc_mock.st`` ``Memory``) as the server needs it.

    ``symbols`` lists every declared symbol and struct member by path;
    ``resolve`` also finds array elements (``GVL_CDPR.aTorqueBuffer[7]``) and
    raises ``KeyError`` for an unknown path.
    """

    symbols: Mapping[str, SymbolLike]

    def resolve(self, path: str) -> SymbolLike: ...

    def read_bytes(self, path: str) -> bytes: ...

    def write_bytes(self, path: str, data: bytes) -> None: ...


class SymbolTable:
    """The executor's symbols by name (case-insensitive), handle and address,
    with their types (``catalog``, from the GVL layouts when given).

    Top-level symbols (``GVL.variable``) are the ones uploaded and the ones
    an (index group, offset) address is resolved against.
    """

    def __init__(self, memory: PlcMemory, writable: Iterable[str] = WRITABLE_SYMBOLS,
                 catalog: DataTypeCatalog | None = None) -> None:
        self.memory = memory
        self.catalog = catalog or DataTypeCatalog({})
        # The NC axes' NcToPlc values (computed_symbols) have addresses of their own as well.
        self.top_level = sorted([*(s for s in memory.symbols.values() if s.name.count(".") == 1),
                                 *getattr(memory, "computed_symbols", ())],
                                key=lambda s: (s.index_group, s.index_offset))
        self._starts = [(s.index_group, s.index_offset) for s in self.top_level]
        self._writable = tuple(name.lower() for name in writable)
        self._handles: dict[int, SymbolLike] = {}
        self._handle_of: dict[str, int] = {}
        self._handle_lock = threading.Lock()
        self.upload = b"".join(self.entry(symbol) for symbol in self.top_level)

    def by_name(self, name: str) -> SymbolLike | None:
        try:
            return self.memory.resolve(name.strip("\0").strip())
        except (KeyError, ValueError):
            return None

    def is_writable(self, symbol: SymbolLike) -> bool:
        name = symbol.name.lower()
        return any(name == w or name.startswith((w + ".", w + "[")) for w in self._writable)

    def entry(self, symbol: SymbolLike) -> bytes:
        """The symbol's AdsSymbolEntry; read-only flagged where the mock refuses writes."""
        flags = 0 if self.is_writable(symbol) else SYMBOL_FLAG_READ_ONLY
        return symbol_entry(symbol, self.catalog.type_of(symbol.type_name), flags)

    def handle_for(self, symbol: SymbolLike) -> int:
        # One stable handle per symbol: clients that get and release a handle
        # on every read_by_name (pyads does) must not grow a table.
        with self._handle_lock:
            key = symbol.name.lower()
            if key not in self._handle_of:
                handle = 0x10000 + len(self._handle_of)
                self._handle_of[key] = handle
                self._handles[handle] = symbol
            return self._handle_of[key]

    def by_handle(self, handle: int) -> SymbolLike | None:
        return self._handles.get(handle)

    def locate(self, group: int, offset: int, length: int) -> tuple[SymbolLike, int] | int:
        """(top-level symbol, offset inside it) holding an address range, or an error code."""
        position = bisect.bisect_right(self._starts, (group, offset)) - 1
        if position < 0 or self.top_level[position].index_group != group:
            known = any(s.index_group == group for s in self.top_level)
            return ERR_INVALID_OFFSET if known else ERR_INVALID_GROUP
        symbol = self.top_level[position]
        inside = offset - symbol.index_offset
        if inside >= symbol.size:
            return ERR_INVALID_OFFSET
        if inside + length > symbol.size:
            return ERR_INVALID_SIZE
        return symbol, inside


class PlcAdsHandler(AdvancedHandler):
    """Answers ADS requests from a ``SymbolTable`` over the executor's memory.

    ``lock`` is the cycle lock (re-entrant: a sum request holds it around all
    its sub-requests): held for each memory access (a copy of at most the
    ring buffer), never across network I/O. ``run_state`` is the runtime's
    ADS state (WriteControl sets it; the PLC task follows it); ``clock()``
    the PLC clock as FILETIME (notification time stamps). The PLC task
    calls ``notifications.after_cycle()`` after each cycle.
    """

    def __init__(self, table: SymbolTable, lock: threading.RLock, *, ams_net_id: str,
                 device_name: str = "Plc30 App", run_state: PlcRunState | None = None,
                 clock: Callable[[], int] = lambda: 0) -> None:
        super().__init__()
        self.ams_net_id = bytes(int(part) for part in ams_net_id.split("."))
        if len(self.ams_net_id) != 6:
            raise ValueError(f"AMS Net ID must have six parts A.B.C.D.E.F, got {ams_net_id!r}")
        self.table = table
        self.memory = table.memory
        self.lock = lock
        self.device_name = device_name
        self.run_state = run_state or PlcRunState()
        self.notifications = DeviceNotifications(clock, lock)
        self.run_state.on_change(self.notifications.on_event)

    # -- memory access ----------------------------------------------------

    def _read(self, symbol: SymbolLike, start: int, length: int) -> bytes | int:
        """Bytes [start, start + length) of ``symbol``; an error code if out of range."""
        if start + length > symbol.size:
            return ERR_INVALID_SIZE
        bounds = getattr(symbol, "array_bounds", None)
        if bounds is not None and symbol.ads_type == constants.ADST_BIGTYPE:
            # An array of structs (the ring buffer): copy only the elements
            # the range touches, so reading a few new samples stays cheap.
            lo, hi = bounds
            element_size = symbol.size // (hi - lo + 1)
            first, last = start // element_size, (start + length - 1) // element_size
            if 2 * (last - first + 1) < hi - lo + 1:
                with self.lock:
                    data = b"".join(self.memory.read_bytes(f"{symbol.name}[{lo + i}]")
                                    for i in range(first, last + 1))
                begin = start - first * element_size
                return data[begin:begin + length]
        with self.lock:
            data = self.memory.read_bytes(symbol.name)
        return data[start:start + length]

    def _write(self, symbol: SymbolLike, start: int, data: bytes) -> int:
        if not self.table.is_writable(symbol):
            return ERR_INVALID_ACCESS
        if start + len(data) > symbol.size:
            return ERR_INVALID_SIZE
        with self.lock:
            if start == 0 and len(data) == symbol.size:
                self.memory.write_bytes(symbol.name, data)
            else:
                current = bytearray(self.memory.read_bytes(symbol.name))
                current[start:start + len(data)] = data
                self.memory.write_bytes(symbol.name, bytes(current))
        return 0

    def _address(self, group: int, offset: int, length: int) -> tuple[SymbolLike, int] | int:
        """Resolve (index group, index offset) to (symbol, start) or an error code."""
        if group == constants.ADSIGRP_SYM_VALBYHND:
            symbol = self.table.by_handle(offset)
            return (symbol, 0) if symbol is not None else ERR_SYMBOL_NOT_FOUND
        return self.table.locate(group, offset, length)

    def read_address(self, group: int, offset: int, length: int) -> bytes | int:
        if group == constants.ADSIGRP_SYM_VERSION:
            # TwinCAT bumps this byte on an online change; the mock never has one.
            # Served here, so a sum read can carry it as well as a plain read.
            return bytes([SYMBOL_VERSION])[:length]
        if group == ADSIGRP_DEVICE_DATA:
            return struct.pack("<HH", self.run_state.ads_state,
                               self.run_state.device_state)[:length]
        if group == constants.ADSIGRP_SYM_VALBYHND and length == READ_ANY_LENGTH:
            symbol = self.table.by_handle(offset)  # TwinCAT answers the whole symbol
            return ERR_SYMBOL_NOT_FOUND if symbol is None else self._read(symbol, 0, symbol.size)
        resolved = self._address(group, offset, length)
        if isinstance(resolved, int):
            return resolved
        return self._read(*resolved, length)

    def write_address(self, group: int, offset: int, data: bytes) -> int:
        resolved = self._address(group, offset, len(data))
        if isinstance(resolved, int):
            return resolved
        return self._write(*resolved, data)

    # -- ADS commands -----------------------------------------------------

    def handle_request(self, request: AmsPacket,
                       session: Session | None = None) -> AmsResponseData:
        """The answer to one request; ``session`` (the client's connection) is needed
        for device notifications, which are refused (0x701) without one."""
        header = request.ams_header
        command = struct.unpack("<H", header.command_id)[0]
        state = struct.pack("<H", struct.unpack("<H", header.state_flags)[0] | 0x0001)
        target_port = struct.unpack("<H", header.target_port)[0]
        if bytes(header.target_net_id) != self.ams_net_id:
            return AmsResponseData(state, struct.pack("<I", AMS_ERR_MACHINE_NOT_FOUND), b"")
        if target_port not in (AMS_PORT_PLC, AMS_PORT_SYSTEM):
            return AmsResponseData(state, struct.pack("<I", AMS_ERR_PORT_NOT_FOUND), b"")
        if target_port == AMS_PORT_SYSTEM:
            handler = {
                constants.ADSCOMMAND_READDEVICEINFO: self._device_info,
                constants.ADSCOMMAND_READSTATE: self._system_state,
                constants.ADSCOMMAND_READ: self._system_read,
            }.get(command)
        else:
            handler = {
                constants.ADSCOMMAND_READDEVICEINFO: self._device_info,
                constants.ADSCOMMAND_READ: self._command_read,
                constants.ADSCOMMAND_WRITE: self._command_write,
                constants.ADSCOMMAND_READSTATE: self._read_state,
                ADSCOMMAND_WRITECONTROL: self._write_control,
                constants.ADSCOMMAND_READWRITE: self._command_read_write,
            }.get(command)
            if session is not None and command == ADSCOMMAND_ADDNOTIFICATION:
                # The stream goes back to the address the client sent this from.
                handler = functools.partial(
                    self._add_notification, session=session,
                    reply_to=bytes(header.source_net_id) + bytes(header.source_port),
                    source=self.ams_net_id + struct.pack("<H", target_port))
            elif session is not None and command == ADSCOMMAND_DELNOTIFICATION:
                handler = functools.partial(self._delete_notification, session=session)
        if handler is None:
            payload = struct.pack("<I", ERR_NOT_SUPPORTED)
        else:
            try:
                payload = handler(bytes(header.data))
            except struct.error:  # a truncated request
                payload = struct.pack("<I", ERR_INVALID_SIZE)
            except Exception:  # never let one request kill the client's connection
                logger.exception("ADS request failed")
                payload = struct.pack("<I", ERR_DEVICE)
        return AmsResponseData(state, b"\0\0\0\0", payload)

    def _device_info(self, _data: bytes) -> bytes:
        name = self.device_name.encode("ascii")[:15].ljust(16, b"\0")
        return struct.pack("<IBBH", 0, *TC_VERSION) + name

    def _read_state(self, _data: bytes) -> bytes:
        return struct.pack("<IHH", 0, self.run_state.ads_state, self.run_state.device_state)

    @staticmethod
    def _system_state(_data: bytes) -> bytes:
        # The TwinCAT system (port 10000) stays in RUN whatever the PLC runtime does.
        return struct.pack("<IHH", 0, constants.ADSSTATE_RUN, 0)

    def _system_read(self, data: bytes) -> bytes:
        group, _offset, length = struct.unpack_from("<III", data)
        if group != ADSIGRP_SYSTEM_STATE_EX:
            return self._with_length(ERR_INVALID_GROUP)
        # ADS state, device state, restart index, version, revision, build,
        # platform, OS type, flags, reserved (what TwinCAT 3.1 answers).
        extended = struct.pack("<HHHBBHBBH2x", constants.ADSSTATE_RUN, 0, 0, *TC_VERSION, 0, 0, 0)
        return self._with_length(extended[:length])

    def _write_control(self, data: bytes) -> bytes:
        ads_state, device_state, _length = struct.unpack_from("<HHI", data)
        if ads_state == constants.ADSSTATE_RUN:
            new_state = constants.ADSSTATE_RUN
        elif ads_state in (constants.ADSSTATE_STOP, ADSSTATE_RESET):
            new_state = constants.ADSSTATE_STOP  # RESET too ends in STOP until a RUN
        else:
            return struct.pack("<I", ERR_INVALID_PARAMETER)
        # Under the cycle lock: once the answer is out, no further cycle starts
        # (the task checks the state under the same lock).
        with self.lock:
            self.run_state.set(new_state, device_state)
        return struct.pack("<I", 0)

    def _add_notification(self, data: bytes, session: Session, reply_to: bytes,
                          source: bytes) -> bytes:
        group, offset, length, mode, max_delay, cycle_time = struct.unpack_from("<6I", data)
        if mode not in (ADSTRANS_SERVERCYCLE, ADSTRANS_SERVERONCHA,
                        ADSTRANS_SERVERCYCLE2, ADSTRANS_SERVERONCHA2):
            return struct.pack("<II", ERR_TRANSMODE, 0)
        if length == READ_ANY_LENGTH:
            length = self._length_at(group, offset)
            if length < 0:
                return struct.pack("<II", -length, 0)
        if length > MAX_NOTIFICATION_BYTES:
            return struct.pack("<II", ERR_NOTIFY_SIZE, 0)
        first = self.read_address(group, offset, length)
        if isinstance(first, int):
            return struct.pack("<II", first, 0)
        on_events = group in (ADSIGRP_DEVICE_DATA, constants.ADSIGRP_SYM_VERSION)
        registration = self.notifications.add(
            session, reply_to=reply_to, source=source,
            read=lambda: self.read_address(group, offset, length),
            on_change=mode in (ADSTRANS_SERVERONCHA, ADSTRANS_SERVERONCHA2),
            every_cycles=max(1, -(-cycle_time // PLC_CYCLE_100NS)),
            max_delay_s=max_delay / 1e7, on_events=on_events)
        if registration is None:
            return struct.pack("<II", ERR_NO_MORE_HANDLES, 0)
        return struct.pack("<II", 0, registration.handle)

    def _length_at(self, group: int, offset: int) -> int:
        """Bytes from (group, offset) to the end of its symbol; minus an error code."""
        if group == constants.ADSIGRP_SYM_VALBYHND:
            symbol = self.table.by_handle(offset)
            return symbol.size if symbol is not None else -ERR_SYMBOL_NOT_FOUND
        if group == ADSIGRP_DEVICE_DATA:
            return 4
        if group == constants.ADSIGRP_SYM_VERSION:
            return 1
        resolved = self.table.locate(group, offset, 1)
        if isinstance(resolved, int):
            return -resolved
        symbol, inside = resolved
        return symbol.size - inside

    def _delete_notification(self, data: bytes, session: Session) -> bytes:
        (handle,) = struct.unpack_from("<I", data)
        deleted = self.notifications.delete(session, handle)
        return struct.pack("<I", 0 if deleted else ERR_NOTIFY_HANDLE)

    @staticmethod
    def _with_length(result: bytes | int) -> bytes:
        if isinstance(result, int):
            return struct.pack("<II", result, 0)
        return struct.pack("<II", 0, len(result)) + result

    def upload_info(self) -> bytes:
        """Symbol upload info version 3 (64 bytes; shorter reads get its start)."""
        catalog = self.table.catalog
        return struct.pack("<9I28x", len(self.table.top_level), len(self.table.upload),
                           len(catalog.entries), len(catalog.upload), 0, 0, 0,
                           CODE_PAGE_UTF8, UPLOAD_FLAGS)

    def _command_read(self, data: bytes) -> bytes:
        group, offset, length = struct.unpack_from("<III", data)
        if group == ADSIGRP_SYM_UPLOADINFO:  # version 1: symbol count and length only
            return self._with_length(self.upload_info()[:min(length, 8)])
        if group == constants.ADSIGRP_SYM_UPLOADINFO2:
            return self._with_length(self.upload_info()[:length])
        if group == constants.ADSIGRP_SYM_UPLOAD:
            return self._with_length(self.table.upload[:length])
        if group == ADSIGRP_SYM_DT_UPLOAD:
            return self._with_length(self.table.catalog.upload[:length])
        return self._with_length(self.read_address(group, offset, length))

    def _command_write(self, data: bytes) -> bytes:
        group, offset, length = struct.unpack_from("<III", data)
        value = data[12:12 + length]
        if len(value) != length:
            return struct.pack("<I", ERR_INVALID_SIZE)
        if group == constants.ADSIGRP_SYM_RELEASEHND:
            return struct.pack("<I", 0)  # handles are stable; nothing to free
        if group == ADSIGRP_SYM_VALBYNAME:
            return struct.pack("<I", ERR_NOT_SUPPORTED)
        return struct.pack("<I", self.write_address(group, offset, value))

    def _handle_answer(self, symbol: SymbolLike, read_length: int) -> bytes | int:
        """Handle alone (4 bytes), or TwinCAT 3's extended answer when it fits:
        handle, size, type decoration, type name length, type name."""
        handle = self.table.handle_for(symbol)
        type_name = symbol.type_name.encode("utf-8")
        extended = struct.pack("<IIIH", handle, symbol.size, 0, len(type_name)) + type_name + b"\0"
        if read_length >= len(extended):
            return extended
        return struct.pack("<I", handle) if read_length >= 4 else ERR_INVALID_SIZE

    def _command_read_write(self, data: bytes) -> bytes:
        group, offset, read_length, write_length = struct.unpack_from("<IIII", data)
        written = data[16:16 + write_length]
        if group in (constants.ADSIGRP_SYM_HNDBYNAME, constants.ADSIGRP_SYM_INFOBYNAMEEX,
                     ADSIGRP_SYM_VALBYNAME):
            symbol = self.table.by_name(written.decode("utf-8", "replace"))
            if symbol is None:
                return self._with_length(ERR_SYMBOL_NOT_FOUND)
            if group == constants.ADSIGRP_SYM_HNDBYNAME:
                return self._with_length(self._handle_answer(symbol, read_length))
            if group == constants.ADSIGRP_SYM_INFOBYNAMEEX:
                return self._with_length(self.table.entry(symbol)[:read_length])
            return self._with_length(self._read(symbol, 0, min(read_length, symbol.size)))
        if group == ADSIGRP_SYM_DT_INFOBYNAMEEX:
            entry = self.table.catalog.entry(written.decode("utf-8", "replace"))
            return self._with_length(ERR_SYMBOL_NOT_FOUND if entry is None
                                     else entry[:read_length])
        if group == constants.ADSIGRP_SUMUP_READ:
            return self._with_length(self._sum_read(offset, written))
        if group == constants.ADSIGRP_SUMUP_WRITE:
            return self._with_length(self._sum_write(offset, written))
        if group == ADSIGRP_SUMUP_READWRITE:
            return self._with_length(self._sum_read_write(offset, written))
        return self._with_length(ERR_NOT_SUPPORTED)

    def _sum_read(self, count: int, written: bytes) -> bytes:
        # All sub-reads under one lock: a sum read is one consistent snapshot.
        requests = [struct.unpack_from("<III", written, 12 * i) for i in range(count)]
        results, values = [], []
        with self.lock:
            for group, offset, length in requests:
                value = self.read_address(group, offset, length)
                if isinstance(value, int):
                    results.append(value)
                    values.append(b"\0" * length)  # keeps the other results in place
                else:
                    results.append(0)
                    values.append(value)
        return struct.pack(f"<{count}I", *results) + b"".join(values)

    def _sum_write(self, count: int, written: bytes) -> bytes:
        requests = [struct.unpack_from("<III", written, 12 * i) for i in range(count)]
        position = 12 * count
        results = []
        with self.lock:
            for group, offset, length in requests:
                results.append(self.write_address(group, offset,
                                                  written[position:position + length]))
                position += length
        return struct.pack(f"<{count}I", *results)

    def _sum_read_write(self, count: int, written: bytes) -> bytes:
        requests = [struct.unpack_from("<IIII", written, 16 * i) for i in range(count)]
        position = 16 * count
        heads, values = [], []
        for group, offset, read_length, write_length in requests:
            sub = struct.pack("<IIII", group, offset, read_length, write_length)
            reply = self._command_read_write(sub + written[position:position + write_length])
            position += write_length
            result, length = struct.unpack_from("<II", reply)
            heads.append(struct.pack("<II", result, length))
            values.append(reply[8:8 + length])
        return b"".join(heads) + b"".join(values)


AMS_TCP_PORT_CONNECT = 0x1000   # AMS/TCP "register a port" (what a router answers)


class _FramedConnection(AdsClientConnection):
    """One client connection: whole AMS/TCP frames in, ``sendall`` out, and the
    connection's notification stream (its registrations end with it)."""

    def run(self) -> None:
        pending = bytearray()
        self._run = True
        handler: PlcAdsHandler = self.handler
        session = Session(self.client, f"ads-{self.client_address[0]}:{self.client_address[1]}")
        try:
            while self._run:
                ready, _, _ = select.select([self.client], [], [], 0.1)
                if not ready:
                    continue
                chunk = self.client.recv(65536)
                if not chunk:
                    break
                pending += chunk
                while len(pending) >= 6:
                    frame_length = 6 + struct.unpack_from("<I", pending, 2)[0]
                    if len(pending) < frame_length:
                        break
                    frame = bytes(pending[:frame_length])
                    del pending[:frame_length]
                    if frame[:2] == struct.pack("<H", AMS_TCP_PORT_CONNECT):
                        self._register_port(session, frame)
                        continue
                    if frame[:2] != b"\0\0" or frame_length < 38:
                        continue  # other AMS/TCP port commands (router only) or garbage
                    request = self.construct_request(frame)
                    response = handler.handle_request(request, session)
                    session.send(self.construct_response(response, request))
                    handler.notifications.arm(session)
        except OSError as error:
            logger.info("ADS client %s closed: %s", self.client_address, error)
        finally:
            self._run = False
            handler.notifications.drop_session(session)
            session.close()
            self.client.close()

    def _register_port(self, session: Session, frame: bytes) -> None:
        # A client without a router asks the "router" for its address: give it
        # one from its own IP, as a TwinCAT router gives <ip>.1.1 to a remote.
        host = bytes(int(part) for part in self.client_address[0].split("."))
        requested = struct.unpack_from("<H", frame, 6)[0] if len(frame) >= 8 else 0
        answer = host + b"\x01\x01" + struct.pack("<H", requested or 32905)
        session.send(struct.pack("<HI", AMS_TCP_PORT_CONNECT, len(answer)) + answer)


class MockAdsServer(AdsTestServer):
    """``AdsTestServer`` bound at ``ip:port`` that serves ``handler`` to many clients.

    Raises ``OSError`` from the constructor when the address cannot be bound
    (in use, not a local address).
    """

    clients: list[AdsClientConnection]  # AdsTestServer's; pyads ships no type information

    def __init__(self, handler: PlcAdsHandler, ip_address: str, port: int = ADS_TCP_PORT) -> None:
        super().__init__(handler=handler, ip_address=ip_address, port=port, logging=False)
        self.name = f"ads-server-{ip_address}:{port}"
        # Listen now, not in the thread: once the constructor returns, clients
        # can connect (the READY line is printed right after).
        self.server.listen(16)

    def run(self) -> None:
        self._run = True
        while self._run:
            try:
                ready, _, _ = select.select([self.server], [], [], 0.05)
            except (OSError, ValueError):  # the socket was closed by stop()
                break
            if not ready:
                continue
            try:
                client, address = self.server.accept()
            except OSError:
                continue
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            connection = _FramedConnection(handler=self.handler, client=client,
                                           address=address, server=self)
            connection.daemon = True
            connection.start()
            self.clients = [c for c in self.clients if c.is_alive()] + [connection]
