"""The ST toolpath stalls at its stop during a gust and moves on after it.

The mock PLC runs the project's ST program with ``--toolpath``: FB_CdprToolpath
travels its stops, each move gated by FB_AnomalyGate, which is fed by
``cdpr-gateway run``. An independent pyads client watches GVL_CDPR.

The gateway starts calibrating stop 1 when its link comes up, somewhere in the
first ~2 s of wall time after the mock is up (its reconnect backoff), which is
up to ~6 s of PLC time at --speed 3; on a busy machine later. So the gust starts
at 26 s: after the latest calibration (10 s) and the calm stretch that confirms
its model before it is saved (2 s), with room to spare. The mock runs a copy of
the ST with GVL_Config.tMinSafeTime raised to 20 s, so that even the earliest
calibration cannot have released the toolpath before the gust: it must wait at
stop 1 until the gust and the platform's sway after it are over and the verdict
has been safe for 20 s.
"""

from __future__ import annotations

import shutil
import time

import pyads
import pytest

from gateway.recordings import write_labels, write_recording
from plc_mock.plc import DEFAULT_PROJECT_DIR
from plc_mock.process import start_mock
from plc_mock.simulator import FanInterval, simulate_schedule
from tools.plc_watcher import read_gateway_status

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SPEED = 3
GUST = FanInterval(start_s=26.0, end_s=37.0, level=3)
DURATION_S = 110.0
MIN_SAFE_TIME = "T#20S"
HEARTBEAT_LOST, STALE_VERDICT = 10, 11


@pytest.fixture(scope="module")
def toolpath_run(tmp_path_factory, gateway_config, start_gateway, addresses):
    next_address, free_port = addresses
    folder = tmp_path_factory.mktemp("toolpath")
    rec = simulate_schedule([GUST], DURATION_S, calibration_s=10.0, seed=3)
    recording = folder / "gust.csv"
    write_recording(recording, rec.time_s, rec.torque_nm, rec.calibration_s,
                    duration_s=rec.duration_s)
    write_labels(folder / "gust.log", rec.labels)
    project = folder / "twincat_st"
    shutil.copytree(DEFAULT_PROJECT_DIR, project)
    gvl = project / "CDPR" / "GVLs" / "GVL_Config.TcGVL"
    default = "tMinSafeTime      : TIME := T#2S;"
    assert default in gvl.read_text(encoding="utf-8")
    gvl.write_text(gvl.read_text(encoding="utf-8").replace(
        default, f"tMinSafeTime      : TIME := {MIN_SAFE_TIME};"), encoding="utf-8")
    ip = next_address()
    config = gateway_config(folder, ip, opcua_port=free_port(ip), metrics_port=free_port(ip))
    gateway = start_gateway("--config", str(config), "--speed", str(SPEED))
    gateway.wait_for_line("event=robot_start", timeout_s=60)
    views = []
    with start_mock(["--recording", str(recording), "--toolpath", "--speed", str(SPEED),
                     "--project", str(project), "--ip", ip, "--linger", "2"]) as mock:
        plc = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)
        plc.open()
        try:
            deadline = time.monotonic() + DURATION_S / SPEED + 30
            latched_since = None
            while time.monotonic() < deadline:
                _, _, anomaly, safe, state, _ = read_gateway_status(plc)
                view = dict(
                    plc_s=plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT) / 100,
                    at_stop=plc.read_by_name("GVL_CDPR.bAtStop", pyads.PLCTYPE_BOOL),
                    stop=plc.read_by_name("GVL_CDPR.nStopId", pyads.PLCTYPE_UINT),
                    reason=plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT),
                    anomaly=bool(anomaly), safe=bool(safe), state=state)
                views.append(view)
                # A starved machine can trip the accelerated (100 ms wall) heartbeat timeout;
                # reset the latched fault like an operator, as the other loop tests do.
                if view["reason"] in (HEARTBEAT_LOST, STALE_VERDICT):
                    latched_since = latched_since or time.monotonic()
                    if time.monotonic() - latched_since > 0.3:
                        plc.write_by_name("GVL_IO.bReset", True, pyads.PLCTYPE_BOOL)
                        plc.write_by_name("GVL_IO.bReset", False, pyads.PLCTYPE_BOOL)
                        latched_since = None
                else:
                    latched_since = None
                if (view["at_stop"] and view["stop"] == 2 and view["state"] == 2
                        and "event=model_saved robot=cdpr1 stop=2" in gateway.log):
                    break  # at stop 2, its own model monitoring and saved (once confirmed)
                time.sleep(0.02)
        finally:
            plc.close()
    gateway.terminate()
    return views, gateway.log


def test_the_toolpath_waits_at_stop_1_through_the_gust_then_moves_on(toolpath_run,
                                                                     describe_changes):
    views, _ = toolpath_run
    seen = describe_changes(views, ("at_stop", "stop", "reason", "state", "safe", "anomaly"))
    monitoring = next((v for v in views if v["stop"] == 1 and v["state"] == 2), None)
    assert monitoring is not None and monitoring["plc_s"] < GUST.start_s, (
        "the gateway was not monitoring stop 1 before the gust (it connected late?):\n" + seen)
    flagged = [v for v in views if v["anomaly"] and v["plc_s"] >= GUST.start_s]
    assert flagged, "the gust was never flagged:\n" + seen
    assert flagged[0]["plc_s"] < GUST.start_s + 2.0, seen
    arrived = next(i for i, v in enumerate(views) if v["at_stop"] and v["stop"] == 1)
    views = views[arrived:]  # from power-up the platform first settles onto stop 1
    left_stop_1 = next((v for v in views if not (v["at_stop"] and v["stop"] == 1)), None)
    assert left_stop_1 is not None, "the toolpath never moved on:\n" + seen
    # It stayed at stop 1 through the whole gust and the last anomaly flag.
    assert left_stop_1["plc_s"] > GUST.end_s, seen
    assert left_stop_1["plc_s"] > flagged[-1]["plc_s"], seen
    assert all(v["at_stop"] and v["stop"] == 1 for v in views if v["plc_s"] < GUST.end_s), seen
    assert any(v["at_stop"] and v["stop"] == 2 for v in views), "never reached stop 2:\n" + seen


def test_stop_2_gets_its_own_model(toolpath_run):
    _, log = toolpath_run
    assert "event=model_saved robot=cdpr1 stop=1" in log
    assert "event=model_saved robot=cdpr1 stop=2" in log
