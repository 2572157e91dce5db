"""The whole gateway against the mock PLC: verdict-change latency, CPU share, lost samples.

Setup: ``cdpr-plc-mock serve --recording R --speed 1`` (ST program) and
``cdpr-gateway run`` (default poll 50 ms, write 100 ms; method ``no-update``
so that the verdict follows the torques, not model updates), two real
processes on loopback. R is the simulated robot at rest (``calm``) with,
after 50 s, a tension shift of +-0.02 N·m between opposite cables switched on
and off every 2 s: every switch flips the verdict (anomaly <-> safe), about 40
times per run.

- **Latency of a verdict change**: the gateway logs, for every verdict change
  it writes, ``written_after_ms``: the age of the sample that changed the
  verdict when the ADS write of ST_GatewayStatus returned. The age is
  estimated from the sample's nSeq against the newest nSeq of its poll and
  that poll's return time (docs/RUNTIME.md): it includes the wait for the
  next poll, the judging and the write, and is low by at most one PLC cycle
  (10 ms), the unknown age of the newest sample at the read.
- **CPU share**: utime + stime of the gateway process and its children, the
  fit worker and the OPC-UA process (``/proc``) over a 30 s window of
  monitoring at 100 samples/s, divided by the window: share of one core.
- **Lost samples**: ``cdpr_samples_lost_total`` scraped from the metrics
  endpoint at the end, and the number of ``event=gap`` log lines.
- The CPU share again with the default method (``adaptive``: calm test,
  onset test, quick look), in short runs that end after the CPU window.

``python -m benchmarks runtime`` (about 2.5 minutes per run, 2 runs, then 2
runs of 50 s).
"""

from __future__ import annotations

import os
import re
import statistics
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from gateway.detector import DEFAULT_METHOD
from tools.addresses import free_port
from tools.gateway_log import verdict_change_ms
from tools.gateway_process import GatewayProcess, write_gateway_config
from tools.process_usage import cpu_s
from tools.recordings import TENSION_SHIFT_NM, switching_recording

IP = "127.0.0.129"
RUNS = 2
DURATION_S = 130.0
SWITCH_FROM_S = 50.0
SWITCH_PERIOD_S = 4.0
SHIFT_NM = TENSION_SHIFT_NM
CPU_WINDOW_S = (15.0, 45.0)  # PLC seconds after the start: calm monitoring
TARGET_P99_MS = 75.0
TARGET_CPU_PCT = 5.0


def _recording(folder: Path) -> Path:
    return switching_recording(folder, DURATION_S, switch_from_s=SWITCH_FROM_S,
                               switch_period_s=SWITCH_PERIOD_S, shift_nm=SHIFT_NM)


def _config(folder: Path, metrics_port: int, method: str) -> Path:
    return write_gateway_config(folder, plc_ip=IP, opcua_ip=IP, metrics_port=metrics_port,
                                calibration_s=None, detector_extra=f'method = "{method}"')


def _one_run(folder: Path, recording: Path, method: str = "no-update",
             duration_s: float = DURATION_S) -> dict:
    from plc_mock.process import start_mock

    metrics_port = free_port(IP)
    config = _config(folder, metrics_port, method)
    with GatewayProcess("--config", str(config), log_path=folder / "gateway.log") as gateway:
        gateway.wait_for_line("event=robot_start", timeout_s=90)
        with start_mock(["--recording", str(recording), "--ip", IP, "--linger", "30"]):
            started = time.monotonic()
            time.sleep(CPU_WINDOW_S[0])
            cpu0, wall0 = cpu_s(gateway.pid, with_children=True), time.monotonic()
            time.sleep(CPU_WINDOW_S[1] - CPU_WINDOW_S[0])
            cpu1, wall1 = cpu_s(gateway.pid, with_children=True), time.monotonic()
            time.sleep(max(0.0, duration_s - (time.monotonic() - started) - 1.0))
            with urllib.request.urlopen(f"http://{IP}:{metrics_port}/metrics", timeout=5) as r:
                scrape = r.read().decode()
            gateway.terminate(30)
    text = gateway.log
    # every verdict change the gateway wrote with a known cause sample
    switching = verdict_change_ms(text)
    lost = float(re.search(r'cdpr_samples_lost_total\{robot="cdpr1"\} ([0-9.e+]+)',
                           scrape)[1])
    processed = float(re.search(r'cdpr_samples_processed_total\{robot="cdpr1"\} ([0-9.e+]+)',
                                scrape)[1])
    return {
        "verdict_changes": len(switching),
        "latency_ms": switching,
        "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        "samples_lost": lost,
        "samples_processed": processed,
        "gap_lines": text.count("event=gap"),
        "write_late_lines": text.count("event=write_late"),
    }


def run() -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-runtime-") as tmp:
        folder = Path(tmp)
        recording = _recording(folder)
        runs = [_one_run(folder, recording) for _ in range(RUNS)]
        # the default method, for the CPU figure only (its models follow the shifts)
        default_cpu = [_one_run(folder, recording, DEFAULT_METHOD, CPU_WINDOW_S[1] + 3.0)["cpu_pct"]
                       for _ in range(RUNS)]
    latencies = np.array([x for r in runs for x in r["latency_ms"]])
    return {
        "runs": RUNS,
        "verdict_changes": int(latencies.size),
        "latency_p50_ms": float(np.percentile(latencies, 50)) if latencies.size else None,
        "latency_p99_ms": float(np.percentile(latencies, 99)) if latencies.size else None,
        "latency_max_ms": float(latencies.max()) if latencies.size else None,
        "cpu_pct_median": statistics.median(r["cpu_pct"] for r in runs),
        "cpu_pct_runs": [round(r["cpu_pct"], 2) for r in runs],
        "default_method_cpu_pct_median": statistics.median(default_cpu),
        "default_method_cpu_pct_runs": [round(c, 2) for c in default_cpu],
        "samples_lost": sum(r["samples_lost"] for r in runs),
        "samples_processed": sum(r["samples_processed"] for r in runs),
        "gap_lines": sum(r["gap_lines"] for r in runs),
        "write_late_lines": sum(r["write_late_lines"] for r in runs),
        "load_average": os.getloadavg()[0],
    }


def markdown(result: dict) -> str:
    def ok(flag: bool) -> str:
        return "met" if flag else "**not met**"

    p99 = result["latency_p99_ms"]
    cpu = result["cpu_pct_median"]
    cpu_row = (f"| CPU of one robot at 100 Hz (gateway + fit worker + OPC-UA process, 30 s "
               f"window) | {cpu:.1f} % "
               f"of one core (runs: {result['cpu_pct_runs']}) | <= {TARGET_CPU_PCT:g} %: "
               f"{ok(cpu <= TARGET_CPU_PCT)} |")
    default = result["default_method_cpu_pct_median"]
    default_row = (f"| the same with the default method `{DEFAULT_METHOD}` | {default:.1f} % "
                   f"(runs: {result['default_method_cpu_pct_runs']}) | <= {TARGET_CPU_PCT:g} %: "
                   f"{ok(default <= TARGET_CPU_PCT)} |")
    lost_row = (f"| samples lost while the PLC ran | {result['samples_lost']:.0f} of "
                f"{result['samples_processed']:.0f} judged ({result['gap_lines']} gap log lines)"
                f" | 0: {ok(result['samples_lost'] == 0)} |")
    return f"""## Gateway runtime against the mock PLC (`bench_runtime`)

`cdpr-gateway run` (poll 50 ms, write 100 ms, method no-update) and
`cdpr-plc-mock serve` (ST program, speed 1), two processes on loopback, replaying
the simulated robot at rest with a +-{SHIFT_NM[0]:g} N·m tension shift switched every
{SWITCH_PERIOD_S / 2:g} s after {SWITCH_FROM_S:g} s, so that the verdict flips
{result['verdict_changes']} times in {result['runs']} run(s).
Machine: {result['machine']}, {result['measured_on']}; 1-minute load average at the end
{result['load_average']:.1f} (the machine is shared: latency tails measure the scheduler too).

| figure | measured | target |
| --- | --- | --- |
| verdict change: sample -> ADS write returned, p50 | {result['latency_p50_ms']:.1f} ms | |
| verdict change, p99 | {p99:.1f} ms | <= {TARGET_P99_MS:g} ms: {ok(p99 <= TARGET_P99_MS)} |
| verdict change, max | {result['latency_max_ms']:.1f} ms | |
{cpu_row}
{default_row}
{lost_row}

The latency is the gateway's own estimate per change (`written_after_ms` in its
log, the `cdpr_verdict_change_latency_seconds` histogram): the sample's age from
its nSeq relative to the newest nSeq of its poll and that poll's return time, up to
the moment the ADS write returned. It includes waiting for the next poll (up to
50 ms), and is low by at most one PLC cycle (10 ms). Writes late by more than a
write period: {result['write_late_lines']} log lines.

Reproduce: `.venv/bin/python -m benchmarks runtime`.
"""
