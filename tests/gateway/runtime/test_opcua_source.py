"""``source = "opcua"``: the gateway reads the torques from the PLC's TF6100-style
OPC-UA server and still writes its verdict over ADS.

The mock PLC serves both; ``cdpr-gateway run --speed 3`` reads the ring over
OPC-UA (the asyncio path of RobotRuntime: reader, judge and writer tasks), and an
independent pyads client watches ST_GatewayStatus and the ST gate while a calm
calibration and then a gust replay.
"""

from __future__ import annotations

import time

import pyads
import pytest

from gateway.recordings import write_recording
from plc_mock.process import start_mock
from plc_mock.simulator import FanInterval, simulate_schedule
from tools.plc_watcher import read_gateway_status

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SPEED = 3
GUST = FanInterval(start_s=22.0, end_s=32.0, level=3)
DURATION_S = 36.0
CALIBRATING, MONITORING = 1, 2


@pytest.fixture(scope="module")
def opcua_run(tmp_path_factory, gateway_config, start_gateway, addresses):
    next_address, free_port = addresses
    folder = tmp_path_factory.mktemp("opcua-source")
    rec = simulate_schedule([GUST], DURATION_S, calibration_s=10.0, seed=5)
    recording = folder / "gust.csv"
    write_recording(recording, rec.time_s, rec.torque_nm, rec.calibration_s,
                    duration_s=rec.duration_s)
    ip = next_address()
    plc_endpoint = f"opc.tcp://{ip}:{free_port(ip)}"
    config = gateway_config(folder, ip, opcua_port=free_port(ip), metrics_port=free_port(ip),
                            extra_robot=f'source = "opcua"\nopcua_endpoint = "{plc_endpoint}"')
    gateway = start_gateway("--config", str(config), "--speed", str(SPEED))
    gateway.wait_for_line("event=robot_start", timeout_s=60)
    views = []
    with start_mock(["--recording", str(recording), "--speed", str(SPEED), "--ip", ip,
                     "--opcua-endpoint", plc_endpoint, "--linger", "2"]) as mock:
        plc = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)
        plc.open()
        try:
            deadline = time.monotonic() + DURATION_S / SPEED + 20
            while time.monotonic() < deadline:
                heartbeat, seq, anomaly, safe, state, _ = read_gateway_status(plc)
                count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
                may = plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL)
                views.append(dict(plc_s=count / 100, heartbeat=heartbeat, seq=seq,
                                  anomaly=bool(anomaly), safe=bool(safe), state=state, may=may))
                if count / 100 > GUST.start_s + 4.0:
                    break
                time.sleep(0.03)
        finally:
            plc.close()
    gateway.terminate()
    return views, gateway.log


def test_the_verdicts_judged_on_opcua_samples_reach_the_plc_over_ads(opcua_run,
                                                                      describe_changes):
    views, log = opcua_run
    seen = describe_changes(views, ("state", "safe", "anomaly", "may"))
    assert "source=opcua" in log
    heartbeats = [v["heartbeat"] for v in views if v["heartbeat"]]
    assert len(set(heartbeats)) > 20, seen  # the writer kept writing
    # Calibrating first (not safe, the gate holds), then monitoring and safe before the gust.
    first_safe = next((i for i, v in enumerate(views) if v["safe"]), None)
    assert first_safe is not None, seen
    assert CALIBRATING in {v["state"] for v in views[:first_safe]}, seen
    assert not any(v["may"] for v in views[:first_safe]), seen
    assert views[first_safe]["state"] == MONITORING and views[first_safe]["plc_s"] < GUST.start_s
    # The gust is flagged within 2 s: not safe, and the gate holds a little later.
    flagged = [v for v in views if v["anomaly"] and v["plc_s"] >= GUST.start_s]
    assert flagged and flagged[0]["plc_s"] < GUST.start_s + 2.0, seen
    assert not any(v["safe"] for v in flagged), seen
    settled = [v for v in flagged if v["plc_s"] > flagged[0]["plc_s"] + 0.5]
    assert settled and not any(v["may"] for v in settled), seen
    # nEvaluatedSeq follows the samples: the newest evaluated one, never ahead of the PLC.
    assert all(v["seq"] < v["plc_s"] * 100 + 1 for v in views if v["heartbeat"]), seen
    assert "event=gap" not in log
