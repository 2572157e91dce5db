"""Models survive a restart: saved per stop, reloaded, checked on fresh data, then trusted.

Mock PLC (ST program, calm recording looped at 3x) and two gateway runs one
after the other on the same models directory; an independent pyads client
reads what reaches the PLC.
"""

from __future__ import annotations

import time

import pyads
import pytest

from plc_mock.process import start_mock
from tools.plc_watcher import read_gateway_status
from tools.waiting import wait_until

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SPEED = 3
MONITORING, OFFLINE = 2, 0
LATCHED = 10  # E_GateReason 10.. (HEARTBEAT_LOST, STALE_VERDICT, ...): needs a reset


def test_a_restarted_gateway_reloads_the_stop_model_checks_it_and_trusts_it(
        calm_torques, tmp_path, gateway_config, start_gateway, addresses):
    next_address, free_port = addresses
    ip = next_address()
    models = tmp_path / "models"
    config = gateway_config(tmp_path, ip, models=models, opcua_port=free_port(ip),
                            metrics_port=free_port(ip))
    first = start_gateway("--config", str(config), "--speed", str(SPEED))
    first.wait_for_line("event=robot_start", timeout_s=60)
    with start_mock(["--recording", str(calm_torques.path), "--speed", str(SPEED), "--ip", ip,
                     "--loop"]) as mock:
        plc = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)
        plc.open()
        try:
            first.wait_for_line("event=model_saved robot=cdpr1 stop=1", timeout_s=60)
            assert (models / "cdpr1" / "stop-1.npz").is_file()
            wait_until(lambda: read_gateway_status(plc)[3], 30, "a safe verdict from the first run")
            assert first.terminate() == 0
            final = read_gateway_status(plc)
            assert final[3] == 0 and final[4] == OFFLINE  # the last verdict: not safe

            second = start_gateway("--config", str(config), "--speed", str(SPEED))
            second.wait_for_line(r"event=robot_start .* models_loaded=\[1\]", timeout_s=60)
            # the second run's heartbeat starts again at 1
            checking = wait_until(lambda: (s := read_gateway_status(plc))[0] != final[0] and s, 30,
                                  "the second run's first write")
            assert not checking[3]  # not safe while the loaded model is checked
            second.wait_for_line("event=model_trusted robot=cdpr1 stop=1", timeout_s=60)
            safe = wait_until(lambda: (s := read_gateway_status(plc))[3] and s, 30,
                              "a safe verdict from the reloaded model")
            assert safe[4] == MONITORING
            assert "event=calibration_fit" not in second.log  # no new calibration
            # The PLC latched HEARTBEAT_LOST while no gateway ran: an operator reset with a
            # healthy gateway clears it and the gate releases again. On a starved machine
            # the accelerated heartbeat (100 ms of wall time) can latch it again after the
            # reset; the operator then presses again, as the other loop tests do.
            assert plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT) >= LATCHED
            assert not plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL)

            def released_after_reset() -> bool:
                if plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT) >= LATCHED:
                    plc.write_by_name("GVL_IO.bReset", True, pyads.PLCTYPE_BOOL)  # the button
                    time.sleep(0.05)
                    plc.write_by_name("GVL_IO.bReset", False, pyads.PLCTYPE_BOOL)
                return plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL)

            wait_until(released_after_reset, 30, "the gate to release after the reset",
                       poll_s=0.1)
            assert second.terminate() == 0
        finally:
            plc.close()
