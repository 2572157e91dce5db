"""An independent ADS client against the mock running the ST program.

The client below knows only docs/INTERFACES.md section 3 (symbol names, the two
struct layouts, the ring rule ``nSeq MOD 512``) and pyads; nothing of
``plc_mock`` but how to start it. It watches a 10 s window at --speed 1: the
100 Hz check runs in real time.
"""

from __future__ import annotations

import struct
import time

import numpy as np
import pyads
import pytest

from gateway.plc.layout import GATEWAY_STATUS_STRUCT

from .conftest import TORQUE_ATOL_NM

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SAMPLE = struct.Struct("<IQ4f")  # ST_TorqueSample: nSeq, nDcTime, afTorque[1..4]
RING = 512
MONITORING = 2
GATE_NONE, GATE_OFFLINE, GATE_ANOMALY, GATE_HEARTBEAT_LOST = 0, 2, 4, 10  # E_GateReason
WINDOW_S = 10.0


def test_independent_client_reads_every_sample_at_100_hz_and_drives_the_gate(
        mock_plc_recording, mock_plc_start, mock_plc_connect, mock_plc_as_reported):
    recording = mock_plc_recording(2500)
    mock = mock_plc_start(["--recording", str(recording.path)])
    plc = mock_plc_connect(mock)
    # The program first powers the axes at stop 1 (a few cycles); until the
    # gateway writes, the gate holds and says it is offline.
    deadline = time.monotonic() + 5
    while plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT) != GATE_OFFLINE:
        assert plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL) is False
        assert time.monotonic() < deadline, "the gate never reported GATEWAY_OFFLINE"
        time.sleep(0.01)
    assert plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL) is False

    samples: dict[int, tuple] = {}
    seen: list[tuple[float, str, bool, int]] = []  # (t, phase, bMayProceed, eGateReason)
    heartbeat = 0
    last_write = -1.0
    counts: list[tuple[float, int]] = []
    # Phases of the gateway's behaviour, in seconds from the first read.
    phases = [(3.5, "healthy"), (5.5, "anomaly"), (8.5, "healthy-again"),
              (WINDOW_S + 0.5, "silent"), (WINDOW_S + 4.0, "reset")]
    start = time.monotonic()
    while (now := time.monotonic() - start) < phases[-1][0]:
        phase = next(name for until, name in phases if now < until)
        count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
        counts.append((time.monotonic() - start, count))
        raw = bytes(plc.read_by_name("GVL_CDPR.aTorqueBuffer", pyads.PLCTYPE_BYTE * (RING * 28)))
        for seq in range(max(0, count - RING), count):
            slot = SAMPLE.unpack_from(raw, 28 * (seq % RING))
            if slot[0] == seq:
                samples[seq] = slot
        if phase != "silent" and now - last_write >= 0.05:  # the gateway writes every 50 ms
            heartbeat += 1
            anomaly = phase == "anomaly"
            status = GATEWAY_STATUS_STRUCT.pack(heartbeat, count - 1, anomaly, not anomaly,
                                                MONITORING, 1.4 if anomaly else 0.3)
            plc.write_by_name("GVL_CDPR.stGateway", status, pyads.PLCTYPE_BYTE * 16)
            last_write = now
            # The operator presses reset (a rising edge) once the gateway is back.
            plc.write_by_name("GVL_IO.bReset", phase == "reset" and heartbeat % 4 == 0,
                              pyads.PLCTYPE_BOOL)
        may_proceed = plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL)
        reason = plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT)
        seen.append((time.monotonic() - start, phase, may_proceed, reason))
        time.sleep(0.01)

    # Every sample, no gaps, each carrying its recording row as the EL7211s report it,
    # scaled to N·m by FB_TorqueSampler.
    newest = max(samples)
    assert sorted(samples) == list(range(newest + 1)), "gaps in the samples read back"
    reported = mock_plc_as_reported(plc, recording.torque)
    for seq, (_, _, *torque) in samples.items():
        np.testing.assert_allclose(np.float32(torque), reported[seq], rtol=0,
                                   atol=TORQUE_ATOL_NM)
    assert plc.read_by_name("GVL_CDPR.bAtStop", pyads.PLCTYPE_BOOL) is True
    assert plc.read_by_name("GVL_CDPR.nStopId", pyads.PLCTYPE_UINT) == 1

    # 100 samples/s within 1 % over a 10 s window of wall time.
    (t0, n0) = counts[0]
    (t1, n1) = next((t, n) for t, n in counts if t - t0 >= WINDOW_S)
    rate = (n1 - n0) / (t1 - t0)
    assert abs(rate - 100.0) <= 1.0, f"{rate:.2f} samples/s over {t1 - t0:.2f} s"

    # bMayProceed follows what the client writes into stGateway.
    def during(phase: str, after_s: float = 0.0) -> list[tuple[float, bool, int]]:
        begin = min(t for t, p, *_ in seen if p == phase)
        return [(t, m, r) for t, p, m, r in seen if p == phase and t >= begin + after_s]

    assert any(m and r == GATE_NONE for _, m, r in during("healthy")), "never allowed to proceed"
    anomaly = during("anomaly", after_s=0.1)
    assert not any(m for _, m, _ in anomaly), "proceeded during an anomaly"
    assert any(r == GATE_ANOMALY for _, _, r in anomaly)
    assert any(m for _, m, _ in during("healthy-again")), "never proceeded after the anomaly"
    silent = during("silent", after_s=0.6)  # heartbeat timeout 300 ms, plus margin
    assert silent and not any(m for _, m, _ in silent), "proceeded without a heartbeat"
    assert silent[-1][2] == GATE_HEARTBEAT_LOST
    # The fault latched; a reset edge with a healthy gateway clears it.
    assert any(m and r == GATE_NONE for _, m, r in during("reset")), "reset did not clear it"
