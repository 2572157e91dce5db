"""The mock CX5130's ADS server: TwinCAT-style symbol access over real AMS/TCP.

Owns the wire side of the mock PLC's ADS interface and nothing else. It is
built on ``pyads.testserver`` (``AdsTestServer`` for the listening socket,
``AdvancedHandler`` for the request model) but serves the bytes of the ST
executor's memory, not copies: every read and write goes through a
``PlcMemory`` (``read_bytes(name)`` / ``write_bytes(name, data)``) while
holding the cycle lock, so a request never sees half a PLC cycle and a write
lands whole before the next cycle.

What a client gets (AMS port 851, the TwinCAT 3 PLC runtime):

* read / write by the executor's index group (``0x4040`` PLC memory,
  ``0xF020`` inputs) and byte offset; by handle (``0xF003`` get handle,
  ``0xF005`` value by handle, ``0xF006`` release); by name (``0xF004``);
  symbol info (``0xF009``); symbol version (``0xF008``, always 1); symbol
  upload (``0xF00F`` / ``0xF00B``, so ``Connection.get_all_symbols()``
  works); sum read / write / read-write
  (``0xF080`` / ``0xF081`` / ``0xF082``);
* ReadState (RUN), ReadDeviceInfo ("Plc30 App" 3.1.4024, like TwinCAT 3);
* names are case-insensitive, as in TwinCAT.

Errors are ADS device errors in the response's result field:
``0x710`` (1808) symbol not found, ``0x702`` / ``0x703`` invalid index
group / offset, ``0x705`` (1797) wrong size, ``0x704`` (1796) write refused
(only ``GVL_CDPR.stGateway`` with its members, what a gateway writes, and
``GVL_IO.bReset``, the operator's reset button, accept writes; the mock
itself feeds the other inputs), ``0x701`` (1793) service not supported (device
notifications, write control). Requests for an AMS port other than 851 /
10000 get the AMS error 6 (target port not found), requests for another
AMS Net ID the AMS error 7 (target machine not found).

The stock ``AdsClientConnection`` reads one ``recv(4096)`` per request, which
splits large frames and merges back-to-back ones, and keeps every request in
an unbounded history; ``_FramedConnection`` reads whole AMS/TCP frames and
keeps nothing.
"""

from __future__ import annotations

import bisect
import select
import socket
import struct
import threading
from collections.abc import Iterable, Mapping
from typing import Protocol

from pyads import constants
from pyads.testserver import AdsTestServer, AdvancedHandler
from pyads.testserver.handler import AmsPacket, AmsResponseData, logger
from pyads.testserver.testserver import AdsClientConnection

__all__ = [
    "ADS_TCP_PORT",
    "AMS_PORT_PLC",
    "ERR_INVALID_ACCESS",
    "ERR_INVALID_GROUP",
    "ERR_INVALID_OFFSET",
    "ERR_INVALID_SIZE",
    "ERR_NOT_SUPPORTED",
    "ERR_SYMBOL_NOT_FOUND",
    "WRITABLE_SYMBOLS",
    "MockAdsServer",
    "PlcAdsHandler",
    "PlcMemory",
    "SymbolTable",
    "packed_entry",
]

ADS_TCP_PORT = 48898
AMS_PORT_PLC = 851
AMS_PORT_SYSTEM = 10000

ERR_DEVICE = 0x700
ERR_NOT_SUPPORTED = 0x701
ERR_INVALID_GROUP = 0x702
ERR_INVALID_OFFSET = 0x703
ERR_INVALID_ACCESS = 0x704
ERR_INVALID_SIZE = 0x705
ERR_SYMBOL_NOT_FOUND = 0x710
AMS_ERR_PORT_NOT_FOUND = 0x6
AMS_ERR_MACHINE_NOT_FOUND = 0x7

ADSIGRP_SUMUP_READWRITE = 0xF082
ADSIGRP_SYM_VALBYNAME = 0xF004

SYMBOL_VERSION = 1

# What a client may write: the gateway's status (INTERFACES.md section 3,
# gateway -> PLC) and the operator's reset button (clears latched gate faults;
# tests of fault recovery press it). Everything else is the PLC's own.
WRITABLE_SYMBOLS = ("GVL_CDPR.stGateway", "GVL_IO.bReset")


class SymbolLike(Protocol):
    """What the server reads of a symbol (``plc_mock.st`` ``SymbolInfo``)."""

    name: str
    type_name: str
    size: int
    index_group: int
    index_offset: int
    ads_type: int
    comment: str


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


def packed_entry(symbol: SymbolLike) -> bytes:
    """A symbol as an ADS symbol entry (the SAdsSymbolEntry layout)."""
    name, type_name, comment = (s.encode("utf-8") for s in (symbol.name, symbol.type_name,
                                                             symbol.comment or ""))
    strings = name + b"\0" + type_name + b"\0" + comment + b"\0"
    return struct.pack(
        "<IIIIIIHHH", 30 + len(strings), symbol.index_group, symbol.index_offset, symbol.size,
        symbol.ads_type, 0, len(name), len(type_name), len(comment),
    ) + strings


class SymbolTable:
    """The executor's symbols by name (case-insensitive), handle and address.

    Top-level symbols (``GVL.variable``) are the ones uploaded and the ones
    an (index group, offset) address is resolved against.
    """

    def __init__(self, memory: PlcMemory, writable: Iterable[str] = WRITABLE_SYMBOLS) -> None:
        self.memory = memory
        # The NC axes' NcToPlc values (computed_symbols) have addresses of their own as well.
        self.top_level = sorted([*(s for s in memory.symbols.values() if s.name.count(".") == 1),
                                 *getattr(memory, "computed_symbols", ())],
                                key=lambda s: (s.index_group, s.index_offset))
        self._starts = [(s.index_group, s.index_offset) for s in self.top_level]
        self._writable = tuple(name.lower() for name in writable)
        self._handles: dict[int, SymbolLike] = {}
        self._handle_of: dict[str, int] = {}
        self._handle_lock = threading.Lock()

    def by_name(self, name: str) -> SymbolLike | None:
        try:
            return self.memory.resolve(name.strip("\0").strip())
        except (KeyError, ValueError):
            return None

    def is_writable(self, symbol: SymbolLike) -> bool:
        name = symbol.name.lower()
        return any(name == w or name.startswith((w + ".", w + "[")) for w in self._writable)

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
    ring buffer), never across network I/O.
    """

    def __init__(self, table: SymbolTable, lock: threading.RLock, *, ams_net_id: str,
                 device_name: str = "Plc30 App") -> None:
        super().__init__()
        self.ams_net_id = bytes(int(part) for part in ams_net_id.split("."))
        if len(self.ams_net_id) != 6:
            raise ValueError(f"AMS Net ID must have six parts A.B.C.D.E.F, got {ams_net_id!r}")
        self.table = table
        self.memory = table.memory
        self.lock = lock
        self.device_name = device_name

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

    def handle_request(self, request: AmsPacket) -> AmsResponseData:
        header = request.ams_header
        command = struct.unpack("<H", header.command_id)[0]
        state = struct.pack("<H", struct.unpack("<H", header.state_flags)[0] | 0x0001)
        target_port = struct.unpack("<H", header.target_port)[0]
        if bytes(header.target_net_id) != self.ams_net_id:
            return AmsResponseData(state, struct.pack("<I", AMS_ERR_MACHINE_NOT_FOUND), b"")
        if target_port not in (AMS_PORT_PLC, AMS_PORT_SYSTEM):
            return AmsResponseData(state, struct.pack("<I", AMS_ERR_PORT_NOT_FOUND), b"")
        handler = {
            constants.ADSCOMMAND_READDEVICEINFO: self._device_info,
            constants.ADSCOMMAND_READ: self._command_read,
            constants.ADSCOMMAND_WRITE: self._command_write,
            constants.ADSCOMMAND_READSTATE: self._read_state,
            constants.ADSCOMMAND_READWRITE: self._command_read_write,
        }.get(command)
        if handler is None or (target_port == AMS_PORT_SYSTEM and command not in (
                constants.ADSCOMMAND_READDEVICEINFO, constants.ADSCOMMAND_READSTATE)):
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
        return struct.pack("<IBBH", 0, 3, 1, 4024) + name

    @staticmethod
    def _read_state(_data: bytes) -> bytes:
        return struct.pack("<IHH", 0, constants.ADSSTATE_RUN, 0)

    @staticmethod
    def _with_length(result: bytes | int) -> bytes:
        if isinstance(result, int):
            return struct.pack("<II", result, 0)
        return struct.pack("<II", 0, len(result)) + result

    def _command_read(self, data: bytes) -> bytes:
        group, offset, length = struct.unpack_from("<III", data)
        if group == constants.ADSIGRP_SYM_UPLOADINFO2:
            entries = self._upload()
            info = struct.pack("<II", len(self.table.top_level), len(entries))
            return self._with_length(info + b"\0" * 16)  # TwinCAT adds datatype counts
        if group == constants.ADSIGRP_SYM_UPLOAD:
            return self._with_length(self._upload()[:length])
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

    def _command_read_write(self, data: bytes) -> bytes:
        group, offset, read_length, write_length = struct.unpack_from("<IIII", data)
        written = data[16:16 + write_length]
        if group == constants.ADSIGRP_SYM_HNDBYNAME:
            symbol = self.table.by_name(written.decode("utf-8", "replace"))
            if symbol is None:
                return self._with_length(ERR_SYMBOL_NOT_FOUND)
            return self._with_length(struct.pack("<I", self.table.handle_for(symbol)))
        if group == constants.ADSIGRP_SYM_INFOBYNAMEEX:
            symbol = self.table.by_name(written.decode("utf-8", "replace"))
            if symbol is None:
                return self._with_length(ERR_SYMBOL_NOT_FOUND)
            return self._with_length(packed_entry(symbol))
        if group == ADSIGRP_SYM_VALBYNAME:
            symbol = self.table.by_name(written.decode("utf-8", "replace"))
            if symbol is None:
                return self._with_length(ERR_SYMBOL_NOT_FOUND)
            return self._with_length(self._read(symbol, 0, min(read_length, symbol.size)))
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

    def _upload(self) -> bytes:
        return b"".join(packed_entry(symbol) for symbol in self.table.top_level)


class _FramedConnection(AdsClientConnection):
    """One client connection: whole AMS/TCP frames in, ``sendall`` out."""

    def run(self) -> None:
        pending = bytearray()
        self._run = True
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
                    if frame[:2] != b"\0\0" or frame_length < 38:
                        continue  # AMS/TCP port commands (router only) or garbage
                    request = self.construct_request(frame)
                    response = self.handler.handle_request(request)
                    self.client.sendall(self.construct_response(response, request))
        except OSError as error:
            logger.info("ADS client %s closed: %s", self.client_address, error)
        finally:
            self._run = False
            self.client.close()


class MockAdsServer(AdsTestServer):
    """``AdsTestServer`` bound at ``ip:port`` that serves ``handler`` to many clients.

    Raises ``OSError`` from the constructor when the address cannot be bound
    (in use, not a local address).
    """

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
