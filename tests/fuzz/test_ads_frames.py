"""Malformed ADS/AMS frames over raw TCP to the mock PLC (``cdpr-plc-mock serve``).

Truncated headers, lengths that lie (too short, too long, 4 GiB), unknown
command ids, wrong target Net IDs and ports, sum requests whose counts lie,
and random bytes. Afterwards the mock must still answer a well-formed pyads
client (its task still runs: nSampleCount keeps rising), and no frame may
have changed what the PLC's gate acts on: ``stGateway`` still holds zeros
(nobody legitimate wrote) and ``bMayProceed`` stayed FALSE throughout.
Addresses 127.0.0.135..139.
"""

from __future__ import annotations

import socket
import struct

import numpy as np
import pyads
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.recordings import write_recording
from plc_mock.process import start_mock
from tools.waiting import wait_until

pytestmark = pytest.mark.timeout(120)

IP = "127.0.0.135"
NET_ID = bytes([127, 0, 0, 135, 1, 1])
SOURCE = bytes([127, 0, 0, 1, 1, 1])
ADS_PORT = 48898
CMD_READ, CMD_WRITE, CMD_STATE, CMD_READWRITE = 2, 3, 4, 9


def ams_frame(command: int, data: bytes, *, target: bytes = NET_ID, port: int = 851,
              ams_length: int | None = None, tcp_length: int | None = None,
              reserved: bytes = b"\0\0") -> bytes:
    header = (target + struct.pack("<H", port) + SOURCE + struct.pack("<H", 32905)
              + struct.pack("<HHIII", command, 4, len(data) if ams_length is None else ams_length,
                            0, 7))
    body = header + data
    length = len(body) if tcp_length is None else tcp_length
    return reserved + struct.pack("<I", length & 0xFFFFFFFF) + body


def malformed_frames() -> dict[str, bytes]:
    gateway_offset = 14344  # GVL_CDPR.stGateway (only used to aim writes that must fail)
    return {
        "empty AMS/TCP frame": b"\0\0\0\0\0\0",
        "truncated AMS header": b"\0\0\x10\0\0\0" + b"\x01" * 16,
        "frame shorter than it says": ams_frame(CMD_READ, b"\0" * 12, tcp_length=200),
        "AMS length lies (too long)": ams_frame(CMD_READ, struct.pack("<III", 0x4040, 0, 4),
                                                ams_length=10_000),
        "AMS length lies (zero)": ams_frame(CMD_WRITE, struct.pack("<III", 0x4040,
                                                                    gateway_offset, 16),
                                            ams_length=0),
        "read without its fields": ams_frame(CMD_READ, b"\x40"),
        "write cut short": ams_frame(CMD_WRITE, struct.pack("<III", 0x4040, gateway_offset, 16)
                                     + b"\x01" * 5),
        "write to a read-only symbol": ams_frame(CMD_WRITE, struct.pack("<III", 0x4040, 14360, 1)
                                                 + b"\x01"),
        "read of 4 GiB": ams_frame(CMD_READ, struct.pack("<III", 0x4040, 0, 0xFFFFFFFF)),
        "read beyond the memory": ams_frame(CMD_READ, struct.pack("<III", 0x4040, 10**9, 4)),
        "unknown index group": ams_frame(CMD_READ, struct.pack("<III", 0x1234, 0, 4)),
        "unknown command id": ams_frame(0x00AB, b"\0" * 16),
        "command id 0": ams_frame(0, b""),
        "notification command": ams_frame(8, b"\0" * 40),
        "wrong target Net ID": ams_frame(CMD_STATE, b"", target=bytes([1, 2, 3, 4, 1, 1])),
        "wrong AMS port": ams_frame(CMD_STATE, b"", port=12345),
        "sum read claiming a million sub-reads": ams_frame(
            CMD_READWRITE, struct.pack("<IIII", 0xF080, 1_000_000, 16, 12)
            + struct.pack("<III", 0x4040, 0, 4)),
        "sum write with lying lengths": ams_frame(
            CMD_READWRITE, struct.pack("<IIII", 0xF081, 2, 8, 24)
            + struct.pack("<III", 0x4040, gateway_offset, 16) + struct.pack("<III", 0, 0, 0)),
        "handle by name, invalid UTF-8": ams_frame(
            CMD_READWRITE, struct.pack("<IIII", 0xF003, 0, 4, 4) + b"\xff\xfe\xfd\x00"),
        "router port command": b"\x00\x10\x02\0\0\0\0\0",
        "reserved bytes set": ams_frame(CMD_STATE, b"", reserved=b"\xff\xff"),
        "AMS/TCP length of 4 GiB": b"\0\0\xff\xff\xff\xff" + b"\0" * 64,
        "random bytes": bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)),
    }


def send_raw(data: bytes, read_s: float = 0.3) -> bytes:
    with socket.create_connection((IP, ADS_PORT), timeout=2) as sock:
        try:
            sock.sendall(data)
            sock.settimeout(read_s)
            return sock.recv(65536)
        except (TimeoutError, OSError):
            return b""


@pytest.fixture(scope="module")
def mock(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ads-fuzz")
    n = 100 * 120
    rng = np.random.default_rng(2)
    torque = np.array([0.72, 0.50, 0.68, 0.57]) + rng.normal(0, 0.005, (n, 4))
    path = folder / "calm.csv"
    write_recording(path, np.arange(n) / 100, torque, 10.0)
    with start_mock(["--recording", str(path), "--ip", IP]) as process:
        plc = pyads.Connection(process.ams_net_id, process.ams_port, process.ip)
        plc.open()
        try:
            yield process, plc
        finally:
            plc.close()


def assert_untouched_and_alive(plc: pyads.Connection) -> None:
    before = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
    assert bytes(plc.read_by_name("GVL_CDPR.stGateway", pyads.PLCTYPE_BYTE * 16)) == b"\0" * 16
    assert plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL) is False
    wait_until(lambda: plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT) > before,
               2.0, "the mock's task to run on", poll_s=0.02)


def test_hand_made_malformed_frames(mock) -> None:
    process, plc = mock
    for name, frame in malformed_frames().items():
        send_raw(frame)
        assert process.process.poll() is None, f"mock exited after {name!r}:\n{process.output()}"
        assert_untouched_and_alive(plc)


def test_a_half_sent_frame_does_not_block_other_clients(mock) -> None:
    """A client that claims a large frame and goes silent keeps only its own connection."""
    process, plc = mock
    with socket.create_connection((IP, ADS_PORT), timeout=2) as stuck:
        stuck.sendall(b"\0\0" + struct.pack("<I", 1_000_000) + b"\0" * 100)
        assert_untouched_and_alive(plc)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from([0, 1, 2, 4, 5, 6, 7, 9, 0x77, 0xFFFF]),
       data=st.binary(max_size=200), group=st.sampled_from([0x4040, 0xF003, 0xF004, 0xF005,
                                                            0xF009, 0xF080, 0xF082, 0xF00F]),
       lie_ams=st.one_of(st.none(), st.integers(0, 2**32 - 1)),
       right_target=st.booleans())
def test_random_frames(mock, command, data, group, lie_ams, right_target) -> None:
    process, plc = mock
    payload = struct.pack("<I", group) + data
    frame = ams_frame(command, payload, ams_length=lie_ams,
                      target=NET_ID if right_target else bytes([9, 9, 9, 9, 1, 1]))
    send_raw(frame, read_s=0.05)
    assert process.process.poll() is None, process.output()


def test_after_the_random_frames_the_mock_serves_and_nothing_was_written(mock) -> None:
    process, plc = mock
    assert_untouched_and_alive(plc)
    assert "Traceback" not in process.output()
