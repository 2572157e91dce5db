"""Mock PLC timing: cycle lateness at --speed 1 and the fastest speed reached.

Runs ``cdpr-plc-mock serve`` as a subprocess (the way tests and the demo
run it) on a recording of random torques, with and without the ST program,
and reads the SUMMARY line it prints on exit. While it runs, one pyads
client reads the whole ring buffer every 100 ms, as a gateway would.
Medians of ``RUNS`` runs.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import statistics
import tempfile
import threading
from pathlib import Path

import numpy as np

from plc_mock.process import start_mock

RUNS = 3
REALTIME_CYCLES = 1000  # 10 s at --speed 1
FAST_CYCLES = 5000
FAST_SPEED = 1000.0
IP = "127.0.0.240"
MODES = {  # name -> extra arguments
    "no_program": ["--no-program"],
    "program": [],
    "program_opcua": ["--opcua-endpoint", f"opc.tcp://{IP}:4899"],
}
LABELS = {"no_program": "off (--no-program)", "program": "MAIN",
          "program_opcua": "MAIN + OPC-UA server"}

_FIELDS = re.compile(r"(\w+)=([-\d.]+)")


def _parse_summary(line: str) -> dict[str, float]:
    # "SUMMARY cycles=... wall_s=... speed=9.9x (requested 10x) lateness_ms median=..
    #  p99=.. max=.. overruns=.. work_ms median=.. max=.."
    head, _, rest = line.partition(" lateness_ms ")
    lateness, _, work = rest.partition(" work_ms ")
    values = {key: float(value) for key, value in _FIELDS.findall(head)}
    for prefix, part in (("lateness_", lateness), ("work_", work)):
        for key, value in _FIELDS.findall(part):
            values[prefix + key if key != "overruns" else key] = float(value)
    return values


def _client(mock, stop: threading.Event) -> None:
    import pyads

    plc = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)
    plc.open()
    try:
        while not stop.wait(0.1):
            try:
                plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
                plc.read_by_name("GVL_CDPR.aTorqueBuffer", pyads.PLCTYPE_BYTE * (512 * 28))
            except pyads.ADSError:
                return  # the mock finished
    finally:
        plc.close()


def _run_once(recording: Path, speed: float, cycles: int, mode: str) -> dict[str, float]:
    args = ["--recording", str(recording), "--speed", str(speed), "--cycles", str(cycles),
            "--linger", "0", "--ip", IP, *MODES[mode]]
    mock = start_mock(args, timeout_s=60)
    stop = threading.Event()
    reader = threading.Thread(target=_client, args=(mock, stop), daemon=True)
    reader.start()
    try:
        mock.wait(timeout_s=cycles * 0.01 / min(speed, 50) + 120)
    finally:
        stop.set()
        reader.join(5)
        mock.stop()
    line = next(x for x in mock.stdout_lines if x.startswith("SUMMARY"))
    return _parse_summary(line)


def _median(runs: list[dict[str, float]]) -> dict[str, float]:
    return {key: statistics.median(run[key] for run in runs) for key in runs[0]}


def run() -> dict:
    with tempfile.TemporaryDirectory() as folder:
        from gateway.recordings import write_recording

        rows = FAST_CYCLES
        torque = np.round(np.random.default_rng(0).normal(0.6, 0.02, (rows, 4)), 4)
        recording = Path(folder) / "bench.csv"
        write_recording(recording, np.arange(rows) * 0.01, torque, 1.0,
                        start_datetime=dt.datetime(2025, 3, 14, 8))
        result: dict = {"runs": RUNS, "load_average_1min_before": os.getloadavg()[0]}
        for mode in MODES:
            realtime = [_run_once(recording, 1.0, REALTIME_CYCLES, mode) for _ in range(RUNS)]
            fast = [_run_once(recording, FAST_SPEED, FAST_CYCLES, mode) for _ in range(RUNS)]
            result[mode] = {"speed_1": _median(realtime), "max_speed": _median(fast)}
    return result


def markdown(result: dict) -> str:
    lines = [
        "## Mock PLC (`cdpr-plc-mock serve`)",
        "",
        f"Subprocess, one pyads client reading the whole ring every 100 ms; medians of"
        f" {result['runs']} runs; {result.get('machine', '')}, {result.get('measured_on', '')};"
        f" load average {result.get('load_average_1min_before', float('nan')):.1f} when it"
        " started (the machine is shared: the tails mostly measure the OS scheduler)."
        " Lateness = cycle start minus its absolute deadline; an overrun is a cycle that"
        " started a whole period late. Work = the cycle body (inputs + MAIN) under the lock.",
        "",
        "| mock runs | cycles at --speed 1 | lateness median / p99 / max (ms) | overruns"
        f" | work median / max (ms) | speed reached at --speed {FAST_SPEED:g} |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for mode, label in LABELS.items():
        if mode not in result:
            continue
        slow, fast = result[mode]["speed_1"], result[mode]["max_speed"]
        lines.append(
            f"| {label} | {slow['cycles']:.0f} | {slow['lateness_median']:.3f} /"
            f" {slow['lateness_p99']:.3f} / {slow['lateness_max']:.3f} | {slow['overruns']:.0f}"
            f" | {slow['work_median']:.3f} / {slow['work_max']:.3f} | {fast['speed']:.0f}x |")
    lines += ["", "Reproduce: `.venv/bin/python -m benchmarks plc_mock`."]
    return "\n".join(lines)
