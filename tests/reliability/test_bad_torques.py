"""Fault: the PLC delivers impossible torques (out of range, Inf), replayed by the mock PLC.

The recording holds 1e6 N·m (out of any range: the motors give ~0.5-0.7 N·m)
in rows 1200-1204 and 1e39 N·m in row 2000, which the mock's REAL (float32)
turns into +Inf, as a broken drive or a bad scaling could. (NaN cannot be
replayed: the recording reader refuses it; tests/reliability/
test_input_faults_in_process.py puts a NaN in the ring directly.) Speed 2.

What reaches the PLC over ADS, read by an independent pyads client: no safe
verdict covering those samples or the moving-average window after them; an
anomaly for the out-of-range values, FAULT for the Inf (the gate holds on a
latched fault); log lines name both.
"""

from __future__ import annotations

import pytest
from rel_harness import (
    FAULT,
    GatewayProcess,
    PlcWatcher,
    calm_recording,
    write_gateway_config,
)

from plc_mock.process import start_mock

pytestmark = pytest.mark.timeout(150)
SPEED = 2
OUT_OF_RANGE_ROW, INF_ROW = 1200, 2000
S_SAMPLES = 100
GATEWAY_FAULT = 12


def test_out_of_range_and_infinite_torques(tmp_path, next_ip) -> None:
    bad_rows = {row: (1e6, 0.5, 0.68, 0.57) for row in range(OUT_OF_RANGE_ROW,
                                                            OUT_OF_RANGE_ROW + 5)}
    bad_rows[INF_ROW] = (0.72, 1e39, 0.68, 0.57)
    recording = calm_recording(tmp_path, 40, seed=5, replace_rows=bad_rows)
    ip = next_ip()
    config = write_gateway_config(tmp_path, plc_ip=ip, ams_net_id=f"{ip}.1.1", opcua_ip=ip)
    with GatewayProcess("--config", str(config), "--speed", str(SPEED)) as gateway:
        gateway.wait_for_line("event=opcua_serving", timeout_s=90)
        with start_mock(["--recording", str(recording), "--speed", str(SPEED), "--ip", ip,
                         "--linger", "3"]) as mock, PlcWatcher(mock.ams_net_id, ip) as plc:
            plc.wait_for(lambda v: v.safe and v.evaluated_seq < OUT_OF_RANGE_ROW, 60,
                         "a safe verdict before the bad torques")
            plc.wait_for(lambda v: v.evaluated_seq >= INF_ROW + 3 * S_SAMPLES, 60,
                         "the gateway to judge past the Inf")
            views = [v for v in plc.views if v.heartbeat != 0]
        log = gateway.log
    for row in (OUT_OF_RANGE_ROW, INF_ROW):
        window = [v for v in views if row <= v.evaluated_seq < row + S_SAMPLES]
        assert window, f"no verdict written for samples {row}..{row + S_SAMPLES}"
        assert not any(v.safe for v in window), [v for v in window if v.safe][:3]
    out_of_range = [v for v in views if OUT_OF_RANGE_ROW <= v.evaluated_seq < INF_ROW]
    assert any(v.anomaly or v.state == FAULT for v in out_of_range)
    after_inf = [v for v in views if v.evaluated_seq >= INF_ROW]
    assert any(v.state == FAULT for v in after_inf)
    # The gate latches a fault (GATEWAY_FAULT, or an earlier latched reason it keeps).
    faulted = [v for v in after_inf if v.state == FAULT]
    # bMayProceed is read just after stGateway: allow the gate its next cycle (10 ms / 2).
    settled = [v for v in after_inf if v.wall_s > faulted[0].wall_s + 0.05]
    assert settled and all(not v.may_proceed for v in settled)
    assert any(v.reason == GATEWAY_FAULT for v in faulted) or all(v.reason >= 10
                                                                   for v in faulted)
    assert "anomaly=1" in log or "event=fault" in log
    assert "non-finite" in log, log[-3000:]
