"""The wire contract, byte for byte (docs/INTERFACES.md section 3)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from gateway.plc.layout import (
    GATEWAY_STATUS_SIZE,
    GATEWAY_STATUS_STRUCT,
    RING_LENGTH,
    SAMPLE_SIZE,
    TORQUE_BUFFER_SIZE,
    GatewayStatusRecord,
    decode_gateway_status,
    decode_ring,
    encode_gateway_status,
)

# ST_GatewayStatus as docs/INTERFACES.md section 3 declares it (pack_mode 1): nHeartbeat
# UDINT, nEvaluatedSeq UDINT, bAnomaly BOOL, bSafeToProceed BOOL, eState INT,
# fRelDistance REAL. The one statement of the wire format outside gateway.plc.layout:
# every other test and benchmark takes it from the layout, which this file pins.
ST_GATEWAY_STATUS_WIRE = "<IIBBhf"


def test_record_sizes_match_the_pack_mode_1_structs():
    assert SAMPLE_SIZE == 4 + 8 + 4 * 4
    assert TORQUE_BUFFER_SIZE == 512 * 28 == 14336
    assert GATEWAY_STATUS_SIZE == 16


def test_ring_decodes_hand_packed_records():
    # Records packed field by field with struct, as TwinCAT lays them out.
    raw = bytearray(TORQUE_BUFFER_SIZE)
    struct.pack_into("<IQ4f", raw, 0, 1024, 133_000_000_000_000_123, 0.5, -1.25, 2.0, 3.75)
    struct.pack_into("<IQ4f", raw, 28 * 511, 4_000_000_000, 2**63 + 5, 1e-3, 0, 0, -7.5)
    ring = decode_ring(bytes(raw))
    assert ring.shape == (RING_LENGTH,)
    assert ring["seq"][0] == 1024
    assert ring["dc_time"][0] == 133_000_000_000_000_123
    assert ring["torque_nm"][0].tolist() == [0.5, -1.25, 2.0, 3.75]
    assert ring["seq"][511] == 4_000_000_000
    assert ring["dc_time"][511] == 2**63 + 5
    assert ring["torque_nm"][511].tolist() == pytest.approx([1e-3, 0, 0, -7.5])
    assert ring["seq"][1:511].tolist() == [0] * 510


def test_ring_decode_at_an_offset_and_refuses_short_buffers():
    raw = bytes(12) + struct.pack("<IQ4f", 7, 8, 1, 2, 3, 4) + bytes(TORQUE_BUFFER_SIZE - 28)
    assert decode_ring(raw, offset=12)["seq"][0] == 7
    with pytest.raises(ValueError, match="aTorqueBuffer: expected 14336 bytes, got 14335"):
        decode_ring(bytes(TORQUE_BUFFER_SIZE - 1))


def test_gateway_status_encodes_to_exact_bytes():
    record = GatewayStatusRecord(
        heartbeat=0x01020304,
        evaluated_seq=0xA0B0C0D0,
        anomaly=True,
        safe_to_proceed=False,
        state=4,
        relative_distance=1.5,
    )
    data = encode_gateway_status(record)
    assert data == (
        bytes([0x04, 0x03, 0x02, 0x01])  # nHeartbeat UDINT
        + bytes([0xD0, 0xC0, 0xB0, 0xA0])  # nEvaluatedSeq UDINT
        + b"\x01"  # bAnomaly
        + b"\x00"  # bSafeToProceed
        + b"\x04\x00"  # eState INT = FAULT
        + bytes([0x00, 0x00, 0xC0, 0x3F])  # fRelDistance REAL 1.5
    )
    assert decode_gateway_status(data) == record


def test_gateway_status_negative_state_bytes_are_refused_on_decode():
    data = struct.pack(ST_GATEWAY_STATUS_WIRE, 1, 2, 0, 0, -1, 0.0)
    with pytest.raises(ValueError, match="E_DetectorState"):
        decode_gateway_status(data)
    with pytest.raises(ValueError, match="expected 16 bytes, got 15"):
        decode_gateway_status(data[:15])


def test_raw_status_struct_is_the_wire_layout_without_range_checks():
    fields = (0xFFFFFFFF, 7, 255, 2, -1, -0.5)  # out of the contract, still 16 bytes
    assert GATEWAY_STATUS_STRUCT.pack(*fields) == struct.pack(ST_GATEWAY_STATUS_WIRE, *fields)
    assert GATEWAY_STATUS_STRUCT.unpack(struct.pack(ST_GATEWAY_STATUS_WIRE, *fields)) == fields
    assert GATEWAY_STATUS_STRUCT.size == GATEWAY_STATUS_SIZE


def test_nan_distance_travels_as_a_real_nan():
    record = GatewayStatusRecord(1, 0, False, False, 0, math.nan)
    assert math.isnan(decode_gateway_status(encode_gateway_status(record)).relative_distance)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("heartbeat", 2**32, "heartbeat"),
        ("heartbeat", -1, "heartbeat"),
        ("evaluated_seq", 2**32, "evaluated_seq"),
        ("state", 5, "E_DetectorState"),
    ],
)
def test_values_the_plc_types_cannot_hold_are_refused(field, value, message):
    fields = dict(heartbeat=1, evaluated_seq=0, anomaly=False, safe_to_proceed=False,
                  state=0, relative_distance=0.0)
    fields[field] = value
    with pytest.raises(ValueError, match=message):
        GatewayStatusRecord(**fields)


def test_decode_is_a_view_not_a_copy():
    raw = bytearray(TORQUE_BUFFER_SIZE)
    ring = decode_ring(raw)
    struct.pack_into("<I", raw, 28 * 3, 99)
    assert ring["seq"][3] == 99
    assert isinstance(ring, np.ndarray)
