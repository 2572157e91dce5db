"""Fault: the drives deliver impossible torques (saturated), replayed by the mock PLC.

The recording holds 1e6 N·m (out of any range: the motors give ~0.5-0.7 N·m)
in rows 1200-1204 and 1e39 N·m in row 2000. The mock sends them as the EL7211
does, an INT in 1/1000 of the rated current, which saturates at 32767 counts
(11.9 N·m): a drive cannot report more, nor a non-number. (Non-finite torques
in the ring, as a bad scaling in the PLC could produce, are covered by
tests/reliability/test_input_faults_in_process.py, which puts a NaN there
directly.) Speed 2.

What reaches the PLC over ADS, read by an independent pyads client: the
saturated value in the ring, no safe verdict covering those samples or the
moving-average window after them, an anomaly (or a fault) for each, and the
gate holding; the log names the anomaly.
"""

from __future__ import annotations

import pytest

from plc_mock.process import start_mock
from tools.gateway_process import GatewayProcess, write_gateway_config
from tools.plc_watcher import FAULT, PlcWatcher
from tools.recordings import calm_recording

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]
SPEED = 2
OUT_OF_RANGE_ROW, HUGE_ROW = 1200, 2000
S_SAMPLES = 100


def test_saturated_drive_torques(tmp_path, next_ip) -> None:
    bad_rows = {row: (1e6, 0.5, 0.68, 0.57) for row in range(OUT_OF_RANGE_ROW,
                                                            OUT_OF_RANGE_ROW + 5)}
    bad_rows[HUGE_ROW] = (0.72, 1e39, 0.68, 0.57)
    recording = calm_recording(tmp_path, 40, seed=5, replace_rows=bad_rows)
    ip = next_ip()
    config = write_gateway_config(tmp_path, plc_ip=ip, ams_net_id=f"{ip}.1.1", opcua_ip=ip)
    with GatewayProcess("--config", str(config), "--speed", str(SPEED)) as gateway:
        gateway.wait_for_line("event=opcua_serving", timeout_s=90)
        with start_mock(["--recording", str(recording), "--speed", str(SPEED), "--ip", ip,
                         "--linger", "3"]) as mock, PlcWatcher(mock.ams_net_id, ip) as plc:
            plc.wait_for(lambda v: v.safe and v.evaluated_seq < OUT_OF_RANGE_ROW, 60,
                         "a safe verdict before the bad torques")
            plc.wait_for(lambda v: v.evaluated_seq >= HUGE_ROW + 3 * S_SAMPLES, 60,
                         "the gateway to judge past the second saturated row")
            views = [v for v in plc.views if v.heartbeat != 0]
        log = gateway.log
    for row in (OUT_OF_RANGE_ROW, HUGE_ROW):
        window = [v for v in views if row <= v.evaluated_seq < row + S_SAMPLES]
        assert window, f"no verdict written for samples {row}..{row + S_SAMPLES}"
        assert not any(v.safe for v in window), [v for v in window if v.safe][:3]
        assert any(v.anomaly or v.state == FAULT for v in window)
        # bMayProceed is read just after stGateway: allow the gate its next cycle (10 ms / 2).
        settled = [v for v in window if v.wall_s > window[0].wall_s + 0.05]
        assert settled and all(not v.may_proceed for v in settled)
    assert "anomaly=1" in log or "event=fault" in log, log[-3000:]
