"""The mock's TwinCAT 3 ADS services beyond read/write, over real AMS/TCP.

A bare AMS/TCP client written here from the ADS specification (requests,
answers and the notification stream, byte by byte) and pyads (Beckhoff's
AdsLib) talk to `cdpr-plc-mock serve` subprocesses; one test runs the server
in-process to see its registrations end with the connection. Expected
layouts come from docs/INTERFACES.md, expected values from the replayed
recording. Addresses 127.0.0.170..184.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

import pyads
import pytest

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.plc import DEFAULT_PROJECT_DIR, load_runtime
from plc_mock.replay import DC_TICKS_PER_CYCLE
from plc_mock.task import dc_time_100ns
from tools import addresses
from tools.waiting import wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]

_ADDRESSES = addresses.cycle(170, 184)
CMD_READ, CMD_STATE, CMD_CONTROL, CMD_ADD, CMD_DELETE, CMD_READWRITE = 2, 4, 5, 6, 7, 9
CMD_NOTIFICATION = 8
ON_CHANGE, CYCLIC = 4, 3
MS = 10_000  # ADS times are in 100 ns


class RawAms:
    """A bare AMS/TCP client; notification frames are kept apart from answers."""

    def __init__(self, ip: str, net_id: str) -> None:
        self.sock = socket.create_connection((ip, 48898), timeout=10)
        self.target = bytes(int(part) for part in net_id.split("."))
        self.source = bytes([10, 1, 2, 3, 1, 1]) + struct.pack("<H", 32800)
        self.invoke = 0
        self.buffer = b""
        self.notifications: list[tuple[bytes, bytes]] = []  # (AMS header, data)

    def _frame(self) -> tuple[int, bytes]:
        while True:
            if len(self.buffer) >= 6:
                command, length = struct.unpack_from("<HI", self.buffer)
                if len(self.buffer) >= 6 + length:
                    body, self.buffer = self.buffer[6:6 + length], self.buffer[6 + length:]
                    return command, body
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the mock closed the connection")
            self.buffer += chunk

    def request(self, command: int, data: bytes, port: int = 851) -> bytes:
        """Send one ADS request; the data of its answer (notifications are kept)."""
        self.invoke += 1
        header = (self.target + struct.pack("<H", port) + self.source
                  + struct.pack("<HHIII", command, 4, len(data), 0, self.invoke))
        self.sock.sendall(struct.pack("<HI", 0, len(header) + len(data)) + header + data)
        while True:
            _tcp_command, body = self._frame()
            command_id, _flags, _length, error, invoke = struct.unpack_from("<HHIII", body, 16)
            if command_id == CMD_NOTIFICATION:
                self.notifications.append((body[:32], body[32:]))
                continue
            assert (command_id, invoke, error) == (command, self.invoke, 0)
            return body[32:]

    def read(self, group: int, offset: int, length: int, port: int = 851) -> tuple[int, bytes]:
        answer = self.request(CMD_READ, struct.pack("<III", group, offset, length), port)
        result, size = struct.unpack_from("<II", answer)
        return result, answer[8:8 + size]

    def read_write(self, group: int, offset: int, read_length: int,
                   data: bytes) -> tuple[int, bytes]:
        answer = self.request(CMD_READWRITE, struct.pack("<IIII", group, offset, read_length,
                                                         len(data)) + data)
        result, size = struct.unpack_from("<II", answer)
        return result, answer[8:8 + size]

    def add(self, group: int, offset: int, length: int, mode: int = ON_CHANGE,
            max_delay: int = 0, cycle_time: int = 0) -> tuple[int, int]:
        answer = self.request(CMD_ADD, struct.pack("<6I16x", group, offset, length, mode,
                                                   max_delay, cycle_time))
        return struct.unpack("<II", answer)  # result, handle

    def delete(self, handle: int) -> int:
        return struct.unpack("<I", self.request(CMD_DELETE, struct.pack("<I", handle)))[0]

    def collect(self, seconds: float) -> None:
        """Keep the notification frames that arrive within ``seconds``."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                _command, body = self._frame()
            except TimeoutError:
                break
            self.notifications.append((body[:32], body[32:]))
        self.sock.settimeout(10)

    def close(self) -> None:
        self.sock.close()


def name(text: str) -> bytes:
    return text.encode() + b"\0"


def parse_stream(data: bytes) -> list[tuple[int, int, bytes]]:
    """(FILETIME, handle, value) of every sample of one notification stream."""
    length, stamps = struct.unpack_from("<II", data)
    assert length == len(data) - 4
    samples, position = [], 8
    for _ in range(stamps):
        stamp, count = struct.unpack_from("<QI", data, position)
        position += 12
        for _ in range(count):
            handle, size = struct.unpack_from("<II", data, position)
            samples.append((stamp, handle, data[position + 8:position + 8 + size]))
            position += 8 + size
    assert position == len(data)
    return samples


def symbol_entries(data: bytes) -> list[dict]:
    """AdsSymbolEntry list (symbol upload or one symbol info)."""
    entries, position = [], 0
    while position < len(data):
        length, group, offset, size, ads_type, flags, dims, n, t, c = struct.unpack_from(
            "<IIIIIHHHHH", data, position)
        text = data[position + 30:]
        entry = {"group": group, "offset": offset, "size": size, "ads_type": ads_type,
                 "flags": flags, "name": text[:n].decode(), "type": text[n + 1:n + 1 + t].decode(),
                 "comment": text[n + t + 2:n + t + 2 + c].decode()}
        entry["bounds"] = [struct.unpack_from("<iI", text, n + t + c + 3 + 8 * i)
                           for i in range(dims)]
        entries.append(entry)
        position += length
    return entries


def datatype_entry(data: bytes) -> dict:
    """One AdsDatatypeEntry (with its length) and its sub-items."""
    (length, _version, _hash, _type_hash, size, offset, ads_type, flags, n, t, c, dims,
     items) = struct.unpack_from("<IIIIIIIIHHHHH", data)
    text = data[42:]
    position = 42 + n + t + c + 3 + 8 * dims
    sub_items = []
    for _ in range(items):
        sub_items.append(datatype_entry(data[position:]))
        position += sub_items[-1]["length"]
    return {"length": length, "size": size, "offset": offset, "ads_type": ads_type,
            "flags": flags, "name": text[:n].decode(), "type": text[n + 1:n + 1 + t].decode(),
            "bounds": [struct.unpack_from("<iI", text, n + t + c + 3 + 8 * i)
                       for i in range(dims)], "items": sub_items, "tail": data[position:length]}


@pytest.fixture
def mock(mock_plc_recording, mock_plc_start):
    recording = mock_plc_recording(30_000)
    return recording, mock_plc_start(["--recording", str(recording.path)], ip=next(_ADDRESSES))


@pytest.fixture
def raw(mock):
    _recording, running = mock
    client = RawAms(running.ip, running.ams_net_id)
    yield client
    client.close()


def test_notification_stream_on_change_with_max_delay(mock, raw):
    recording, _running = mock
    result, info = raw.read_write(0xF009, 0, 0xFFFFFFFF, name("GVL_CDPR.nSampleCount"))
    assert result == 0
    count = symbol_entries(info)[0]
    result, handle = raw.add(count["group"], count["offset"], 4, ON_CHANGE,
                             max_delay=500 * MS, cycle_time=0)
    assert result == 0
    raw.collect(2.5)
    assert raw.delete(handle) == 0
    assert raw.delete(handle) == 0x714  # gone

    samples = []
    for header, data in raw.notifications:
        # to our AMS address, from the PLC's, an ADS request (flags 4) with invoke id 0
        assert header[:8] == raw.source and header[8:14] == raw.target
        port, command, flags = struct.unpack_from("<HHH", header, 14)
        assert (port, command, flags) == (851, CMD_NOTIFICATION, 4)
        assert struct.unpack_from("<I", header, 28)[0] == 0
        samples += parse_stream(data)
    values = [struct.unpack("<I", value)[0] for _stamp, _handle, value in samples]
    assert {h for _s, h, _v in samples} == {handle}
    assert values == list(range(values[0], values[0] + len(values)))  # every cycle, once
    # max delay 500 ms: samples leave in batches, several stamps per frame
    assert max(len(parse_stream(data)) for _header, data in raw.notifications) > 1
    # each cycle's stamp is its FILETIME: the nDcTime of the sample that cycle wrote
    start = dc_time_100ns(recording.start)
    for stamp, _handle, value in samples[1:]:
        assert stamp == start + (struct.unpack("<I", value)[0] - 1) * DC_TICKS_PER_CYCLE


def test_errors_are_twincat_return_codes(raw):
    count = symbol_entries(raw.read_write(0xF009, 0, 0xFFFFFFFF,
                                          name("GVL_CDPR.nSampleCount"))[1])[0]
    assert raw.delete(123_456) == 0x714
    assert raw.add(count["group"], count["offset"], 4, mode=1)[0] == 0x713  # client cycle
    assert raw.add(0x1234, 0, 4)[0] == 0x702
    assert raw.add(0xF005, 0xDEAD, 4)[0] == 0x710          # no such handle
    assert raw.add(count["group"], count["offset"], 0x20000)[0] == 0x717
    assert raw.read_write(0xF011, 0, 0xFFFFFFFF, name("ST_NoSuchType"))[0] == 0x710
    assert raw.read_write(0xF003, 0, 2, name("GVL_CDPR.nSampleCount"))[0] == 0x705
    assert raw.read_write(0xF003, 0, 4, name("GVL_CDPR.nNoSuch"))[0] == 0x710
    config_state = struct.pack("<HHI", 15, 0, 0)                # CONFIG: not a PLC state
    assert struct.unpack("<I", raw.request(CMD_CONTROL, config_state))[0] == 0x70B
    assert struct.unpack("<IHH", raw.request(CMD_STATE, b"")) == (0, pyads.ADSSTATE_RUN, 0)
    assert struct.unpack("<I", raw.request(99, b"")[:4])[0] == 0x701
    # truncated requests: a size error, and the connection stays usable
    assert struct.unpack("<I", raw.request(CMD_ADD, b"\x00" * 10)[:4])[0] == 0x705
    assert struct.unpack("<I", raw.request(CMD_CONTROL, b"\x06\x00")[:4])[0] == 0x705
    assert struct.unpack("<I", raw.request(CMD_DELETE, b"\x01")[:4])[0] == 0x705
    assert struct.unpack("<IHH", raw.request(CMD_STATE, b"")) == (0, pyads.ADSSTATE_RUN, 0)


def test_handle_by_name_gives_twincat3s_extended_answer(mock, raw, mock_plc_connect):
    _recording, running = mock
    result, answer = raw.read_write(0xF003, 0, 0xFFFFFFFF, name("GVL_CDPR.stGateway"))
    assert result == 0
    handle, size, decoration, type_length = struct.unpack_from("<IIIH", answer)
    assert (size, decoration) == (16, 0)
    assert answer[14:14 + type_length + 1] == name("ST_GatewayStatus")
    # a 4-byte read length (pyads) gets the handle alone
    assert raw.read_write(0xF003, 0, 4, name("GVL_CDPR.stGateway")) == (0, answer[:4])
    # a read by handle of "any length" answers the whole symbol
    result, value = raw.read(0xF005, handle, 0xFFFFFFFF)
    plc = mock_plc_connect(running)
    assert (result, value) == (0, bytes(plc.read_by_name("GVL_CDPR.stGateway",
                                                         pyads.PLCTYPE_BYTE * 16)))


def test_symbols_and_data_types_by_name_and_upload(raw):
    result, info = raw.read(0xF00F, 0, 64)
    assert result == 0 and len(info) == 64
    symbol_count, symbol_length, type_count, type_length = struct.unpack_from("<4I", info)
    assert struct.unpack_from("<I", info, 28)[0] == 65001          # UTF-8 names and comments
    assert raw.read(0xF00C, 0, 64) == (0, info[:8])  # version 1: 8 bytes

    result, upload = raw.read(0xF00B, 0, symbol_length)
    symbols = {entry["name"]: entry for entry in symbol_entries(upload)}
    assert result == 0 and len(upload) == symbol_length and len(symbols) == symbol_count
    result, types_upload = raw.read(0xF00E, 0, type_length)
    assert result == 0 and len(types_upload) == type_length
    uploaded_types, position = {}, 0
    while position < len(types_upload):
        entry = datatype_entry(types_upload[position:])
        uploaded_types[entry["name"].lower()] = entry
        position += entry["length"]
    assert len(uploaded_types) == type_count

    # every symbol's type is served by name, with the symbol's size
    for symbol in symbols.values():
        result, answer = raw.read_write(0xF011, 0, 0xFFFFFFFF, name(symbol["type"]))
        assert result == 0, symbol["type"]
        by_name = datatype_entry(answer)
        assert (by_name["name"], by_name["size"]) == (symbol["type"], symbol["size"])
        assert by_name == uploaded_types[symbol["type"].lower()]

    # docs/INTERFACES.md: ST_TorqueSample (28 bytes) = nSeq UDINT @0, nDcTime ULINT @4,
    # afTorque ARRAY[1..4] OF REAL @12; the ring buffer is ARRAY[0..511] of it
    ring = symbols["GVL_CDPR.aTorqueBuffer"]
    assert (ring["type"], ring["size"], ring["bounds"]) == (
        "ARRAY [0..511] OF ST_TorqueSample", 512 * 28, [(0, 512)])
    array_type = uploaded_types[ring["type"].lower()]
    assert (array_type["type"], array_type["bounds"]) == ("ST_TorqueSample", [(0, 512)])
    sample = uploaded_types["st_torquesample"]
    assert [(i["name"], i["type"], i["offset"], i["size"]) for i in sample["items"]] == [
        ("nSeq", "UDINT", 0, 4), ("nDcTime", "ULINT", 4, 8),
        ("afTorque", "ARRAY [1..4] OF REAL", 12, 16)]
    assert uploaded_types["array [1..4] of real"]["bounds"] == [(1, 4)]
    real = uploaded_types["real"]
    assert (real["type"], real["size"], real["ads_type"], real["flags"] & 1) == ("", 4, 4, 1)
    # enums carry their base type and members (flag EnumInfos)
    reason = uploaded_types[symbols["GVL_CDPR.eGateReason"]["type"].lower()]
    assert reason["type"] == "INT" and reason["flags"] & 0x2000
    # read-only flag where the mock refuses writes
    assert symbols["GVL_CDPR.nSampleCount"]["flags"] & 0x20
    assert not symbols["GVL_CDPR.stGateway"]["flags"] & 0x20


def test_cyclic_notifications_follow_the_cycle_time(mock, mock_plc_connect):
    _recording, running = mock
    plc = mock_plc_connect(running)
    values: list[int] = []

    @plc.notification(pyads.PLCTYPE_UDINT)
    def on_sample(_handle, _name, _timestamp, value):
        values.append(value)

    attributes = pyads.NotificationAttrib(4, trans_mode=pyads.ADSTRANS_SERVERCYCLE,
                                          max_delay=0, cycle_time=100)  # ms: every 10 cycles
    handles = plc.add_device_notification("GVL_CDPR.nSampleCount", attributes, on_sample)
    deadline = time.monotonic() + 30
    while len(values) < 8 and time.monotonic() < deadline:
        time.sleep(0.1)
    plc.del_device_notification(*handles)
    assert len(values) >= 8
    steps = {b - a for a, b in zip(values[1:], values[2:], strict=False)}
    assert steps == {10}


def test_write_control_stop_reset_run_and_the_state_notification(mock, mock_plc_connect):
    _recording, running = mock
    plc = mock_plc_connect(running)
    states: list[tuple[int, int]] = []
    lock = threading.Lock()

    def on_state(notification, _name):
        _handle, _timestamp, value = plc.parse_notification(notification, pyads.PLCTYPE_UINT * 2)
        with lock:
            states.append(tuple(value))

    attributes = pyads.NotificationAttrib(4, trans_mode=pyads.ADSTRANS_SERVERONCHA)
    handles = plc.add_device_notification((0xF100, 0), attributes, on_state)

    def wait_for(count: int) -> list[tuple[int, int]]:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with lock:
                if len(states) >= count:
                    return list(states)
            time.sleep(0.05)
        return list(states)

    # The current state comes first, right behind the add answer; AdsLib (pyads) files the
    # handle only once the answer is in and may drop that one value (the ads-client tests
    # check it). The changes that follow must all arrive.
    initial = wait_for(1)[:1]
    assert initial in ([], [(pyads.ADSSTATE_RUN, 0)])
    plc.write_control(pyads.ADSSTATE_STOP, 0, 0, pyads.PLCTYPE_BYTE)
    assert plc.read_state() == (pyads.ADSSTATE_STOP, 0)
    stopped_at = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
    time.sleep(0.3)
    assert plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT) == stopped_at
    plc.write_control(pyads.ADSSTATE_RESET, 0, 0, pyads.PLCTYPE_BYTE)  # ends in STOP
    assert plc.read_state() == (pyads.ADSSTATE_STOP, 0)
    # the TwinCAT system (port 10000) stays in RUN: only the PLC runtime stopped
    system = pyads.Connection(running.ams_net_id, 10000, running.ip)
    system.open()
    try:
        assert system.read_state() == (pyads.ADSSTATE_RUN, 0)
    finally:
        system.close()
    plc.write_control(pyads.ADSSTATE_RUN, 0, 0, pyads.PLCTYPE_BYTE)
    assert plc.read_state() == (pyads.ADSSTATE_RUN, 0)
    assert wait_for(len(initial) + 2) == [*initial, (pyads.ADSSTATE_STOP, 0),
                                          (pyads.ADSSTATE_RUN, 0)]
    wait_until(lambda: plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
               != stopped_at, 20, "the task to run again after RUN", poll_s=0.05)
    plc.del_device_notification(*handles)


def test_system_service_extended_state_and_port_registration(raw):
    result, state = raw.read(0xF0, 0, 16, port=10000)
    assert result == 0
    ads_state, device_state, _restart, version, revision, build = struct.unpack_from(
        "<HHHBBH", state)
    assert (ads_state, device_state, version, revision, build) == (5, 0, 3, 1, 4024)
    # a client without a router asks for an AMS port (AMS/TCP command 0x1000)
    raw.sock.sendall(struct.pack("<HIH", 0x1000, 2, 0))
    command, body = raw._frame()
    assert command == 0x1000 and len(body) == 8 and body[:4] == bytes([127, 0, 0, 1])


def test_registrations_end_with_the_connection():
    """In-process server on a real socket: a closed connection leaves no registration,
    and a connection cannot delete another's notification."""
    from plc_mock.ads.datatypes import DataTypeCatalog
    from plc_mock.ads_server import MockAdsServer, PlcAdsHandler, SymbolTable

    runtime = load_runtime(DEFAULT_PROJECT_DIR, True, 0)
    catalog = DataTypeCatalog({gvl: layout for gvl, (layout, _groups)
                               in runtime.project.gvl_layouts.items()})
    ip = next(_ADDRESSES)
    handler = PlcAdsHandler(SymbolTable(runtime, catalog=catalog), runtime.lock,
                            ams_net_id=f"{ip}.1.1")
    server = MockAdsServer(handler, ip)
    server.start()
    try:
        first, second = RawAms(ip, f"{ip}.1.1"), RawAms(ip, f"{ip}.1.1")
        handles = [first.add(0xF100, 0, 4)[1], first.add(0xF008, 0, 1)[1],
                   first.add(0xF100, 0, 4, mode=CYCLIC, cycle_time=100 * MS)[1]]
        assert handler.notifications.count() == 3
        assert second.delete(handles[0]) == 0x714
        first.close()
        wait_until(lambda: handler.notifications.count() == 0, 20,
                   "the closed connection's registrations to go", poll_s=0.05)
        assert second.delete(handles[0]) == 0x714
        second.close()
    finally:
        server.close()


def test_on_change_notification_by_handle_sends_only_changes(raw):
    result, answer = raw.read_write(0xF003, 0, 4, name("GVL_CDPR.stGateway"))
    assert result == 0
    handle = struct.unpack("<I", answer)[0]
    result, notification = raw.add(0xF005, handle, 0xFFFFFFFF, ON_CHANGE)  # the whole symbol
    assert result == 0
    raw.collect(1.0)  # 100 cycles: the status does not change by itself
    status = GATEWAY_STATUS_STRUCT.pack(9, 77, 1, 0, 2, 0.5)
    write = struct.pack("<III", 0xF005, handle, len(status)) + status
    assert raw.request(3, write) == bytes(4)
    raw.collect(1.0)
    assert raw.delete(notification) == 0
    values = [value for _header, data in raw.notifications
              for _stamp, _handle, value in parse_stream(data)]
    assert values == [bytes(16), status]  # the first value, then the one change
