"""An OPC-UA flood against the real pair cannot delay the ADS write-back: the PLC gate never trips.

``cdpr-plc-mock serve`` (ST program, 1x) and ``cdpr-gateway run``, two real
processes on loopback (127.0.0.90..99). Once the gate lets the toolpath go,
one read-only OPC-UA client (``tools/opcua_load.py``, anonymous on the
None endpoint) opens 20 subscriptions at a 0.001 ms publishing interval on
every detector variable and browses 20,000 nodes per request, back to back,
for 15 s. With the flag server in the gateway process (as before) this test
failed: FB_AnomalyGate latched HEARTBEAT_LOST under the flood, and SIGTERM
went unanswered (the event loop was busy browsing). With the flag server in
its own process (gateway/opcua/process.py) the gate, read by an independent
pyads client, must latch no fault, and the gateway must shut down cleanly.
The flood client runs on the same 2-core
machine at normal priority, so it competes for the CPU too. Write latencies
under the flood are a benchmark (``python -m benchmarks opcua_isolation``),
not pass/fail material.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from gateway.config import OpcUaConfig
from plc_mock.process import start_mock
from tools import REPO, addresses
from tools.gateway_process import GatewayProcess, opcua_endpoint_of, write_gateway_config
from tools.plc_watcher import PlcWatcher, proceed_after_reset
from tools.process_usage import cpu_s

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

LOAD_SCRIPT = REPO / "tools" / "opcua_load.py"
FAULTS_FROM = 10  # E_GateReason: HEARTBEAT_LOST 10, STALE_VERDICT 11, GATEWAY_FAULT 12, MAX_HOLD 13
FLOOD = {"subscriptions": 20, "publishing_interval_ms": 0.001, "browse_nodes": 20_000,
         "hold_s": 15.0, "robot": "cdpr1"}
_ADDRESSES = addresses.cycle(90, 99)


def test_an_opcua_flood_does_not_trip_the_plc_gate(calm, tmp_path) -> None:
    ip = next(_ADDRESSES)
    config = write_gateway_config(tmp_path, plc_ip=ip, ams_net_id=f"{ip}.1.1", opcua_ip=ip)
    with GatewayProcess("--config", str(config)) as gateway:
        serving = gateway.wait_for_line("event=opcua_serving", timeout_s=90)
        server_pid = int(serving.rsplit("pid=", 1)[1].split()[0])
        with start_mock(["--recording", str(calm), "--ip", ip, "--loop"]) as mock, \
                PlcWatcher(mock.ams_net_id, ip) as plc:
            proceed_after_reset(plc, 90)
            mark = len(gateway.lines)
            server_cpu_before = cpu_s(server_pid)
            flood_started_s = time.monotonic()
            flood = subprocess.run(
                [sys.executable, str(LOAD_SCRIPT),
                 json.dumps({**FLOOD, "endpoint": opcua_endpoint_of(config)})],
                capture_output=True, text=True, timeout=400)
            flood_ended_s = time.monotonic()
            server_cpu = cpu_s(server_pid) - server_cpu_before
            time.sleep(1.0)  # the gate's timeout after the flood ended
            views = plc.since(flood_started_s)
        assert flood.returncode == 0, flood.stderr[-3000:]
        result = json.loads(flood.stdout.strip().splitlines()[-1])
        code = gateway.terminate()
    summary = (f"flood {flood_ended_s - flood_started_s:.1f} s: {result}; OPC-UA process CPU "
               f"{server_cpu:.1f} s; {len(views)} PLC views")
    print("\n" + summary)

    # The flood was served: the server had the work the attack is about.
    assert result["subscriptions_ok"] >= 1 and result["monitored_items"] >= 1, summary
    # It asked for more subscriptions than one session may hold: the cap granted, the rest refused.
    cap = OpcUaConfig.model_fields["max_subscriptions_per_session"].default
    assert result["subscriptions_ok"] == min(cap, FLOOD["subscriptions"]), summary
    assert set(result["subscription_errors"]) <= {"BadTooManySubscriptions"}, summary
    assert result["browse_sent"] >= 1, summary
    assert views, "the independent client saw nothing"
    # The gate never latched a fault while the flood ran (nor in the timeout after it).
    faults = [v for v in views if v.reason >= FAULTS_FROM]
    assert not faults, f"gate fault under the flood: {faults[0]}\n{summary}"
    heartbeats = [v.heartbeat for v in views]
    assert heartbeats[-1] > heartbeats[0], views[-1]
    # The OPC-UA process survived, and the gateway ended cleanly (final not-safe write).
    log = "\n".join(gateway.lines[mark:])
    assert "event=opcua_server_failed" not in log, log[-3000:]
    assert code == 0 and "event=final_write" in gateway.log
