"""Verdict writes under an OPC-UA flood: the flag server in its own process, and in the gateway's.

Setup as ``bench_runtime`` (``cdpr-gateway run``, method no-update, and
``cdpr-plc-mock serve`` with its ST program at 1x on loopback, 127.0.0.98),
replaying the robot at rest with a +-0.02 N·m tension shift switched every
2 s after 20 s, so the verdict flips about 20 times a run. From 18 s on, one
read-only OPC-UA client (``tools/opcua_load.py``: 20 subscriptions at a
0.001 ms publishing interval on every detector variable, Browse requests of
20,000 nodes back to back, at normal priority on the same machine) floods
the gateway's OPC-UA endpoint until the recording ends.

Per run, from the gateway's log and an independent pyads client:

- **verdict write latency**: ``written_after_ms`` of every verdict change
  written while the flood ran (the sample that changed the verdict -> its ADS
  write returned; docs/RUNTIME.md), p50 / p99 / max;
- ``event=write_late`` (a write started more than a write period late) and
  ``event=write_slow`` (none finished for the gate's heartbeat timeout) lines;
- gate faults: views of ``GVL_CDPR.eGateReason`` >= 10 (HEARTBEAT_LOST,
  STALE_VERDICT, ...) while the flood ran;
- CPU seconds of the OPC-UA process (``opcua_process``) over the flood.

Two ways, interleaved: ``isolated`` (the gateway as shipped) and
``in_process`` (the same code with :class:`~gateway.opcua.server.FlagServer`
put back into the gateway process, for comparison).

``python -m benchmarks opcua_isolation`` (about 8 minutes: 3 isolated runs, 2
in-process runs).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from tools import REPO
from tools.gateway_log import verdict_change_ms
from tools.gateway_process import (
    GATEWAY_MAIN,
    GatewayProcess,
    opcua_endpoint_of,
    write_gateway_config,
)
from tools.plc_watcher import PlcWatcher
from tools.process_usage import cpu_s
from tools.recordings import switching_recording

IP = "127.0.0.98"
DURATION_S = 70.0
SWITCH_FROM_S = 20.0
SWITCH_PERIOD_S = 4.0
FLOOD_FROM_S = 18.0
FLOOD = {"subscriptions": 20, "publishing_interval_ms": 0.001, "browse_nodes": 20_000,
         "robot": "cdpr1"}
LOAD_SCRIPT = REPO / "tools" / "opcua_load.py"
TARGET_P99_MS = 75.0
MODES = ("isolated", "in_process", "isolated", "in_process", "isolated")

#: The gateway with the flag server back in its own process (comparison only).
IN_PROCESS_MAIN = """
import gateway.runtime.app as app
from gateway.opcua.server import FlagServer

class InProcess(FlagServer):
    def __init__(self, config, names, on_recalibrate=None, *, stale_after_s, on_restart=None):
        super().__init__(config, names, on_recalibrate)
    pid = None

app.FlagServerProcess = InProcess
""" + GATEWAY_MAIN


def _recording(folder: Path) -> Path:
    return switching_recording(folder, DURATION_S, switch_from_s=SWITCH_FROM_S,
                               switch_period_s=SWITCH_PERIOD_S)


_GATEWAY_LINE = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3} level=")


def _log_time(line: str) -> float:
    """Wall-clock seconds (time.time()) of a gateway log line."""
    stamp = line.split(" ", 1)[0]
    return dt.datetime.strptime(stamp, "%Y-%m-%dT%H:%M:%S.%f").timestamp()


def _one_run(folder: Path, recording: Path, mode: str) -> dict:
    from plc_mock.process import start_mock

    config = write_gateway_config(folder, plc_ip=IP, opcua_ip=IP, metrics=False,
                                  calibration_s=None, detector_extra='method = "no-update"')
    endpoint = opcua_endpoint_of(config)
    main_code = GATEWAY_MAIN if mode == "isolated" else IN_PROCESS_MAIN
    flood_out: dict = {}
    with GatewayProcess("--config", str(config), command=(sys.executable, "-c", main_code),
                        log_path=folder / f"gateway-{mode}.log") as gateway:
        gateway.wait_for_line("event=robot_start", timeout_s=90)
        serving = re.search(r"event=opcua_serving .*pid=(\d+)", gateway.log)
        server_pid = int(serving[1]) if serving else gateway.pid
        with start_mock(["--recording", str(recording), "--ip", IP, "--linger", "30"]) as mock, \
                PlcWatcher(mock.ams_net_id, IP) as plc:
            started = time.monotonic()
            time.sleep(FLOOD_FROM_S)
            args = {**FLOOD, "endpoint": endpoint,
                    "hold_s": DURATION_S - (time.monotonic() - started)}
            cpu0, wall0, mono0 = cpu_s(server_pid), time.time(), time.monotonic()

            def flood() -> None:
                done = subprocess.run([sys.executable, str(LOAD_SCRIPT), json.dumps(args)],
                                      capture_output=True, text=True, timeout=600)
                lines = done.stdout.strip().splitlines()
                flood_out.update(json.loads(lines[-1]) if lines else {"error": done.stderr[-500:]})

            flooder = threading.Thread(target=flood)
            flooder.start()
            time.sleep(max(0.0, DURATION_S - (time.monotonic() - started)))
            cpu1, wall1, mono1 = cpu_s(server_pid), time.time(), time.monotonic()
            faults = [v.reason for v in plc.since(mono0) if v.wall_s <= mono1 and v.reason >= 10]
            flooder.join(600)
        gateway.terminate(30)
    window = [line for line in gateway.log.splitlines()
              if _GATEWAY_LINE.match(line) and wall0 <= _log_time(line) <= wall1]
    text = "\n".join(window)
    return {
        "mode": mode,
        "latency_ms": verdict_change_ms(text),
        "write_late_lines": text.count("event=write_late"),
        "write_slow_lines": text.count("event=write_slow"),
        "gate_faults": len(faults),
        "first_gate_fault": faults[0] if faults else None,
        "opcua_cpu_s": cpu1 - cpu0,
        "flood_s": wall1 - wall0,
        "flood": flood_out,
    }


def _summary(runs: list[dict]) -> dict:
    p99 = [float(np.percentile(r["latency_ms"], 99)) for r in runs if r["latency_ms"]]
    p50 = [float(np.percentile(r["latency_ms"], 50)) for r in runs if r["latency_ms"]]
    return {
        "runs": len(runs),
        "verdict_changes": [len(r["latency_ms"]) for r in runs],
        "p50_ms_median": statistics.median(p50) if p50 else None,
        "p99_ms_runs": [round(x, 1) for x in p99],
        "p99_ms_median": statistics.median(p99) if p99 else None,
        "max_ms": max((max(r["latency_ms"]) for r in runs if r["latency_ms"]), default=None),
        "write_late_lines": [r["write_late_lines"] for r in runs],
        "write_slow_lines": [r["write_slow_lines"] for r in runs],
        "gate_fault_views": [r["gate_faults"] for r in runs],
        "opcua_cpu_pct_median": statistics.median(
            100 * r["opcua_cpu_s"] / r["flood_s"] for r in runs),
        "browse_requests": [r["flood"].get("browse_requests") for r in runs],
        "subscriptions_ok": [r["flood"].get("subscriptions_ok") for r in runs],
    }


def run() -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-opcua-isolation-") as tmp:
        folder = Path(tmp)
        recording = _recording(folder)
        runs = [_one_run(folder, recording, mode) for mode in MODES]
    return {
        "isolated": _summary([r for r in runs if r["mode"] == "isolated"]),
        "in_process": _summary([r for r in runs if r["mode"] == "in_process"]),
        "load_average": os.getloadavg()[0],
    }


def markdown(result: dict) -> str:
    iso, inproc = result["isolated"], result["in_process"]

    def cell(value, fmt="{:.1f}") -> str:
        return "-" if value is None else fmt.format(value)

    met = "met" if iso["p99_ms_median"] is not None and \
        iso["p99_ms_median"] <= TARGET_P99_MS else "**not met**"
    table = [
        ("runs", iso["runs"], inproc["runs"]),
        ("verdict changes written per run", iso["verdict_changes"], inproc["verdict_changes"]),
        ("verdict write latency p50 (median of runs)", f"{cell(iso['p50_ms_median'])} ms",
         f"{cell(inproc['p50_ms_median'])} ms"),
        ("verdict write latency p99 (median of runs)",
         f"{cell(iso['p99_ms_median'])} ms (runs {iso['p99_ms_runs']}); "
         f"target <= {TARGET_P99_MS:g} ms: {met}",
         f"{cell(inproc['p99_ms_median'])} ms (runs {inproc['p99_ms_runs']})"),
        ("verdict write latency max", f"{cell(iso['max_ms'])} ms", f"{cell(inproc['max_ms'])} ms"),
        ("`event=write_late` lines per run", iso["write_late_lines"], inproc["write_late_lines"]),
        ("`event=write_slow` lines per run", iso["write_slow_lines"], inproc["write_slow_lines"]),
        ("PLC views with a gate fault (eGateReason >= 10)", iso["gate_fault_views"],
         inproc["gate_fault_views"]),
        ("CPU of the OPC-UA server's process over the flood",
         f"{iso['opcua_cpu_pct_median']:.0f} % of a core",
         f"{inproc['opcua_cpu_pct_median']:.0f} % (the gateway process itself)"),
        ("Browse requests served per run", iso["browse_requests"], inproc["browse_requests"]),
    ]
    rows = "\n".join(f"| {name} | {a} | {b} |" for name, a, b in table)
    return f"""## ADS write-back under an OPC-UA flood (`bench_opcua_isolation`)

`cdpr-gateway run` (method no-update) and `cdpr-plc-mock serve` (ST program, 1x) on
loopback, the verdict flipping every {SWITCH_PERIOD_S / 2:g} s; from {FLOOD_FROM_S:g} s to
{DURATION_S:g} s one read-only OPC-UA client holds {FLOOD['subscriptions']} subscriptions at a
{FLOOD['publishing_interval_ms']:g} ms publishing interval on every detector variable and
sends Browse requests of {FLOOD['browse_nodes']:,} nodes back to back
(`tools/opcua_load.py`, on the same machine). Figures only from the flood window; medians over
runs, the two ways interleaved. Machine: {result['machine']}, {result['measured_on']}; 1-minute
load average at the end {result['load_average']:.1f} (shared machine).

| figure | flag server in its own process (shipped) | in the gateway process (before) |
| --- | --- | --- |
{rows}

The latency is the gateway's own estimate per verdict change (`written_after_ms`,
docs/RUNTIME.md): the age of the sample that changed the verdict when its ADS write
returned, including the wait for the next 50 ms poll.

Reproduce: `.venv/bin/python -m benchmarks opcua_isolation`.
"""
