"""Malformed OPC-UA binary requests (raw bytes over TCP) do not crash the flag server.

Hand-made bad HEL/OPN/MSG chunks, a chunk far larger than the negotiated
buffer, a header claiming gigabytes, and random bytes behind a valid-looking
header. After each, the server must still serve a trusted operator and take
publishes. The test would fail if any of these killed the server's listener
or its event loop.
"""

from __future__ import annotations

import asyncio
import struct

import pytest
from asyncua import ua
from asyncua.ua import ua_binary
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.status import DetectorState, RobotStatus
from tools.opcua_pki import VIEWER_PASSWORD, Production, connected, detector_node, namespace

pytestmark = [pytest.mark.slow, pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(120)]


def chunk(message_type: bytes, body: bytes, *, chunk_type: bytes = b"F",
          length: int | None = None) -> bytes:
    size = 8 + len(body) if length is None else length
    return message_type + chunk_type + struct.pack("<I", size & 0xFFFFFFFF) + body


def hello(endpoint: str, buffer_size: int = 65535) -> bytes:
    message = ua.Hello()
    message.EndpointUrl = endpoint
    message.ReceiveBufferSize = message.SendBufferSize = buffer_size
    return chunk(b"HEL", ua_binary.struct_to_binary(message))


def malformed_requests(endpoint: str) -> dict[str, bytes]:
    good_hello = hello(endpoint)
    return {
        "garbage": bytes(range(256)) * 4,
        "empty HEL": chunk(b"HEL", b""),
        "HEL body truncated": good_hello[:20],
        "HEL with a negative-looking size": chunk(b"HEL", good_hello[8:], length=0xFFFFFFFF),
        "header size below 8": chunk(b"HEL", b"", length=3),
        "HEL claiming 2 GiB": chunk(b"HEL", b"\0" * 1024, length=2**31),
        "unknown message type": chunk(b"XYZ", b"\0" * 32),
        "OPN before HEL": chunk(b"OPN", b"\0" * 64),
        "OPN with junk after HEL": good_hello + chunk(b"OPN", b"\xff" * 200),
        "OPN with a bogus policy URI": good_hello + chunk(
            b"OPN", struct.pack("<I", 0) + ua_binary.Primitives.String.pack(
                "http://opcfoundation.org/UA/SecurityPolicy#Bogus") + b"\0" * 40),
        "MSG on an unknown channel": good_hello + chunk(b"MSG", struct.pack("<IIIII", 77, 1, 1,
                                                                            1, 0) + b"\0" * 40),
        "CLO on an unknown channel": good_hello + chunk(b"CLO", struct.pack("<II", 77, 1)),
        "bad chunk type": good_hello + chunk(b"MSG", b"\0" * 40, chunk_type=b"Z"),
        "chunk 4x the negotiated buffer": hello(endpoint, 8192) + chunk(b"MSG", b"\0" * 32768),
        "zero-length HEL body, final chunk": b"HELF\x08\x00\x00\x00",
    }


async def send_raw(production: Production, data: bytes, read_s: float = 0.5) -> bytes:
    """Send ``data`` on a fresh connection; return what came back before it closed."""
    reader, writer = await asyncio.open_connection(production.ip, production.port)
    try:
        writer.write(data)
        await writer.drain()
        try:
            return await asyncio.wait_for(reader.read(65536), read_s)
        except TimeoutError:
            return b""
    except (ConnectionError, OSError):
        return b""
    finally:
        writer.close()
        try:
            await writer.wait_closed()
        except (ConnectionError, OSError):
            pass


async def still_serves(production: Production, heartbeat: int) -> None:
    await production.server.publish("cdpr1", RobotStatus(state=DetectorState.CALIBRATING,
                                                         heartbeat=heartbeat))
    async with connected(production.endpoint, identity=production.trusted, user="hmi",
                         password=VIEWER_PASSWORD) as client:
        idx = await namespace(client)
        assert await detector_node(client, idx, "Heartbeat").read_value() == heartbeat


async def test_hand_made_malformed_chunks(production: Production) -> None:
    answers = {}
    for name, data in malformed_requests(production.endpoint).items():
        answers[name] = await send_raw(production, data)
    # None of them got a secure channel: no OPN response, at most ACK or ERR.
    for name, answer in answers.items():
        assert answer[:3] in (b"", b"ACK", b"ERR"), (name, answer[:16])
        assert b"OPNF" not in answer, name
    await still_serves(production, 1001)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(prefix=st.sampled_from([b"HEL", b"OPN", b"MSG", b"CLO", b"ACK", b"ERR", b"RHE"]),
       chunk_type=st.sampled_from([b"F", b"C", b"A", b"?"]),
       body=st.binary(max_size=600), lie=st.one_of(st.none(), st.integers(0, 2**32 - 1)),
       after_hello=st.booleans())
async def test_random_chunks_do_not_crash_the_server(production: Production, prefix, chunk_type,
                                                     body, lie, after_hello) -> None:
    data = chunk(prefix, body, chunk_type=chunk_type, length=lie)
    if after_hello:
        data = hello(production.endpoint) + data
    answer = await send_raw(production, data, read_s=0.1)
    assert b"OPNF" not in answer


async def test_server_still_serves_after_the_random_chunks(production: Production) -> None:
    await still_serves(production, 2002)
