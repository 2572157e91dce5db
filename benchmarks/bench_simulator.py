"""Simulator speed: a 12-hour recording (4.32 M samples) generated and written.

Generation is ``plc_mock.simulator.simulate("paper-01", hours=12)``; writing
is ``gateway.recordings.write_recording`` with the Position and Velocity
columns and ``write_labels``, exactly what ``cdpr-plc-mock simulate`` does.
Medians of ``RUNS`` runs; the CPU time is reported too because the machine
is shared.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

RUNS = 3
HOURS = 12.0
SCENARIO = "paper-01"


def run() -> dict:
    import datetime as dt

    from gateway.recordings import write_labels, write_recording
    from plc_mock.simulator import simulate

    generate_s, write_s, cpu_s, size_mb = [], [], [], 0.0
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "bench.csv"
        for seed in range(RUNS):
            started, cpu_started = time.perf_counter(), time.process_time()
            recording = simulate(SCENARIO, seed=seed, hours=HOURS)
            generated = time.perf_counter()
            write_recording(out, recording.time_s, recording.torque_nm, recording.calibration_s,
                            duration_s=recording.duration_s,
                            start_datetime=dt.datetime(2025, 3, 14, 8),
                            position=recording.position_mm, velocity=recording.velocity_mm_s)
            write_labels(out.with_suffix(".log"), recording.labels)
            written = time.perf_counter()
            cpu_s.append(time.process_time() - cpu_started)
            generate_s.append(generated - started)
            write_s.append(written - generated)
            size_mb = out.stat().st_size / 1e6
            samples = len(recording.time_s)
            del recording
    return {
        "scenario": SCENARIO,
        "hours": HOURS,
        "samples": samples,
        "runs": RUNS,
        "generate_s_median": round(statistics.median(generate_s), 2),
        "write_s_median": round(statistics.median(write_s), 2),
        "total_s_median": round(statistics.median(
            g + w for g, w in zip(generate_s, write_s, strict=True)), 2),
        "cpu_s_median": round(statistics.median(cpu_s), 2),
        "load_average_1min": round(os.getloadavg()[0], 1),
        "file_mb": round(size_mb, 1),
    }


def markdown(result: dict) -> str:
    return "\n".join([
        "## Simulator: 12-hour recording",
        "",
        f"`python -m benchmarks simulator` ({result['machine']}, {result['measured_on']}): "
        f"`{result['scenario']}`, {result['hours']:g} h = {result['samples']:,} samples, "
        f"median of {result['runs']} runs.",
        "",
        "| step | median s |",
        "| --- | --- |",
        f"| generate (`simulate`) | {result['generate_s_median']} |",
        f"| write CSV + labels (`write_recording`, `write_labels`) | {result['write_s_median']} |",
        f"| total | {result['total_s_median']} |",
        f"| CPU time of generate + write | {result['cpu_s_median']} |",
        "",
        f"Load average when it finished: {result['load_average_1min']} (2 cores shared); "
        "the wall times grow with the load, the CPU time much less.",
        f"File size {result['file_mb']} MB (with Position and Velocity columns).",
    ])
