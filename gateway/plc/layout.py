"""The wire contract between the gateway and the TwinCAT program (docs/INTERFACES.md section 3).

The gateway is a separate program from the PLC, so it carries its own copy of
the contract, like a protocol spec: the GVL_CDPR symbol names, the byte layout
of ``ST_TorqueSample`` (28 bytes) and ``ST_GatewayStatus`` (16 bytes), both
``pack_mode 1``, little-endian. Every other module of ``gateway.plc`` takes
symbol names and sizes from here and nowhere else.

Pure code: no I/O. Decoding the 512-entry ring buffer is one ``np.frombuffer``
with a structured dtype; the ring is never copied record by record.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

__all__ = [
    "AT_STOP",
    "GATEWAY_STATUS",
    "GATEWAY_STATUS_SIZE",
    "GATEWAY_STATUS_STRUCT",
    "GatewayStatusRecord",
    "RING_LENGTH",
    "SAMPLE_COUNT",
    "SAMPLE_DTYPE",
    "SAMPLE_SIZE",
    "STOP_ID",
    "SYMBOL_SIZES",
    "TORQUE_BUFFER",
    "TORQUE_BUFFER_SIZE",
    "UDINT_MODULUS",
    "WRITABLE_SYMBOLS",
    "decode_ring",
    "decode_gateway_status",
    "encode_gateway_status",
]

# --- GVL_CDPR symbols -------------------------------------------------------
TORQUE_BUFFER = "GVL_CDPR.aTorqueBuffer"  # ARRAY[0..511] OF ST_TorqueSample
SAMPLE_COUNT = "GVL_CDPR.nSampleCount"  # UDINT, samples written so far
AT_STOP = "GVL_CDPR.bAtStop"  # BOOL
STOP_ID = "GVL_CDPR.nStopId"  # UINT, 0 while moving
GATEWAY_STATUS = "GVL_CDPR.stGateway"  # ST_GatewayStatus, gateway -> PLC

#: The only symbols the gateway may ever write. Everything else is the PLC's.
WRITABLE_SYMBOLS = frozenset({GATEWAY_STATUS})

# --- ST_TorqueSample ring buffer ---------------------------------------------
RING_LENGTH = 512  # sample nSeq lives at index nSeq MOD 512
#: nSeq UDINT, nDcTime ULINT (100 ns since 1601-01-01), afTorque ARRAY[1..4] OF REAL.
SAMPLE_DTYPE = np.dtype([("seq", "<u4"), ("dc_time", "<u8"), ("torque_nm", "<f4", (4,))])
SAMPLE_SIZE = 28
TORQUE_BUFFER_SIZE = RING_LENGTH * SAMPLE_SIZE
UDINT_MODULUS = 2**32  # nSeq and nSampleCount wrap here

# --- ST_GatewayStatus --------------------------------------------------------
# nHeartbeat UDINT, nEvaluatedSeq UDINT, bAnomaly BOOL, bSafeToProceed BOOL,
# eState INT (E_DetectorState), fRelDistance REAL.
#: The raw fields in that order, with no range checks: for code that must write or read
#: bytes outside the contract (tests of the PLC's own input checks). Use
#: :func:`encode_gateway_status` / :func:`decode_gateway_status` otherwise.
GATEWAY_STATUS_STRUCT = struct.Struct("<IIBBhf")
GATEWAY_STATUS_SIZE = 16

#: Byte size of every symbol the gateway touches; checked against the PLC's
#: symbol table at connect, so a changed PLC type is refused, not misread.
SYMBOL_SIZES = {
    SAMPLE_COUNT: 4,
    TORQUE_BUFFER: TORQUE_BUFFER_SIZE,
    AT_STOP: 1,
    STOP_ID: 2,
    GATEWAY_STATUS: GATEWAY_STATUS_SIZE,
}

assert SAMPLE_DTYPE.itemsize == SAMPLE_SIZE
assert GATEWAY_STATUS_STRUCT.size == GATEWAY_STATUS_SIZE

_DETECTOR_STATES = range(0, 5)  # E_DetectorState: OFFLINE .. FAULT


def decode_ring(buffer: bytes | bytearray | memoryview, offset: int = 0) -> np.ndarray:
    """View the 512 ``ST_TorqueSample`` records of ``aTorqueBuffer`` (no copy).

    ``buffer`` holds the raw symbol bytes from ``offset`` on. Returns a
    structured array of length 512 with fields ``seq``, ``dc_time`` and
    ``torque_nm``; index ``i`` is ring slot ``i``.

    Raises ValueError if fewer than 14336 bytes follow ``offset``.
    """
    available = len(memoryview(buffer).cast("B")) - offset
    if available < TORQUE_BUFFER_SIZE:
        raise ValueError(
            f"{TORQUE_BUFFER}: expected {TORQUE_BUFFER_SIZE} bytes, got {available}"
        )
    return np.frombuffer(buffer, dtype=SAMPLE_DTYPE, count=RING_LENGTH, offset=offset)


@dataclass(frozen=True)
class GatewayStatusRecord:
    """The fields of ``ST_GatewayStatus`` exactly as they go over the wire.

    ``state`` is an ``E_DetectorState`` value (``gateway.status.DetectorState``
    fits). ``relative_distance`` may be NaN ("not evaluated"); REAL holds it.
    Raises ValueError for values the PLC types cannot hold.
    """

    heartbeat: int
    evaluated_seq: int
    anomaly: bool
    safe_to_proceed: bool
    state: int
    relative_distance: float

    def __post_init__(self) -> None:
        if not 0 <= self.heartbeat < UDINT_MODULUS:
            raise ValueError(f"heartbeat {self.heartbeat} is not a UDINT")
        if not 0 <= self.evaluated_seq < UDINT_MODULUS:
            raise ValueError(f"evaluated_seq {self.evaluated_seq} is not a UDINT")
        if int(self.state) not in _DETECTOR_STATES:
            raise ValueError(f"state {self.state} is not an E_DetectorState (0..4)")


def encode_gateway_status(record: GatewayStatusRecord) -> bytes:
    """The 16 bytes of ``ST_GatewayStatus`` for one ADS write."""
    return GATEWAY_STATUS_STRUCT.pack(
        record.heartbeat,
        record.evaluated_seq,
        bool(record.anomaly),
        bool(record.safe_to_proceed),
        int(record.state),
        record.relative_distance,
    )


def decode_gateway_status(data: bytes) -> GatewayStatusRecord:
    """Inverse of :func:`encode_gateway_status`, for read-back and diagnostics.

    Raises ValueError on a wrong length or values outside the contract.
    """
    if len(data) != GATEWAY_STATUS_SIZE:
        raise ValueError(
            f"{GATEWAY_STATUS}: expected {GATEWAY_STATUS_SIZE} bytes, got {len(data)}"
        )
    heartbeat, seq, anomaly, safe, state, distance = GATEWAY_STATUS_STRUCT.unpack(data)
    return GatewayStatusRecord(heartbeat, seq, bool(anomaly), bool(safe), state, distance)
