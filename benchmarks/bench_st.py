"""ST executor: one MAIN task cycle (sampler + gate + toolpath on 4 simulated axes), the
memory accesses the ADS server makes, and loading the project.

Each cycle is timed alone with ``perf_counter_ns``; a scripted gateway writes
ST_GatewayStatus as bytes every 10th cycle (outside the timed region), so the
gate runs its normal path and the toolpath moves between stops.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.plc import start_cell
from plc_mock.st import load_project
from plc_mock.st import project as st_project

ROOT = Path(__file__).resolve().parents[1] / "twincat_st"
RUNS = 5
CYCLES_PER_RUN = 6000          # 60 s of simulated time per run
ACCESSES = 2000


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def _cycle_run(project) -> list[float]:
    plc = project.instantiate(programs=["MAIN"])
    start_cell(plc)
    plc.set("GVL_IO.aiTorqueRaw", [1975, 1372, 1866, 1564])  # 0.72, 0.50, 0.68, 0.57 N·m
    times_us = []
    heartbeat = 0
    for k in range(CYCLES_PER_RUN):
        if k % 10 == 0:
            heartbeat += 1
            seq = max(plc.get("GVL_CDPR.nSampleCount") - 1, 0)
            plc.write_bytes("GVL_CDPR.stGateway",
                            GATEWAY_STATUS_STRUCT.pack(heartbeat, seq, False, True, 2, 0.4))
        started = time.perf_counter_ns()
        plc.cycle()
        times_us.append((time.perf_counter_ns() - started) / 1000)
    moves = plc.program("MAIN").fbToolpath.nMovesStarted
    assert moves >= 3, f"the toolpath only started {moves} moves: not a representative run"
    return times_us


def _access_us(fn) -> float:
    samples = []
    for _ in range(ACCESSES):
        started = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - started) / 1000)
    return statistics.median(samples)


def run() -> dict:
    started = time.perf_counter()
    project = load_project(ROOT)                  # warm: fills the parse cache if needed
    first_load_s = time.perf_counter() - started
    loads = []
    for _ in range(3):
        st_project._PARSED.clear()                # in-process memo off: disk cache + compile
        started = time.perf_counter()
        load_project(ROOT)
        loads.append(time.perf_counter() - started)
    medians, p99s = [], []
    for _ in range(RUNS):
        times = _cycle_run(project)
        medians.append(statistics.median(times))
        p99s.append(_percentile(times, 0.99))
    plc = project.instantiate(programs=["MAIN"])
    plc.run_cycles(600)
    status = GATEWAY_STATUS_STRUCT.pack(1, 0, False, True, 2, 0.4)
    return {
        "cycle_median_us": round(statistics.median(medians), 1),
        "cycle_p99_us": round(statistics.median(p99s), 1),
        "cycle_max_p99_us": round(max(p99s), 1),
        "runs": RUNS,
        "cycles_per_run": CYCLES_PER_RUN,
        "read_ring_buffer_us": round(_access_us(
            lambda: plc.read_bytes("GVL_CDPR.aTorqueBuffer")), 1),
        "write_gateway_status_us": round(_access_us(
            lambda: plc.write_bytes("GVL_CDPR.stGateway", status)), 1),
        "read_sample_count_us": round(_access_us(
            lambda: plc.read_bytes("GVL_CDPR.nSampleCount")), 1),
        "load_cached_s": round(statistics.median(loads), 3),
        "load_first_s": round(first_load_s, 2),
        "instantiate_ms": round(_access_us(lambda: project.instantiate()) / 1000, 2),
    }


def markdown(result: dict) -> str:
    budget = 10_000 / result["cycle_p99_us"]
    return f"""## ST executor (`bench_st`)

One MAIN cycle of the TwinCAT sources in `twincat_st/` (FB_TorqueSampler,
FB_AnomalyGate, FB_CdprToolpath feeding straight-line set points through
MC_ExtSetPointGenFeed to four simulated axes), compiled once from blark's dataclasses to Python.
{result['runs']} runs of {result['cycles_per_run']} cycles (60 s simulated each), the
toolpath moving between stops and a scripted gateway writing `stGateway` every
10th cycle. Machine: {result['machine']}, {result['measured_on']}.

| measure | value |
| --- | ---: |
| MAIN cycle, median (median of runs) | {result['cycle_median_us']} µs |
| MAIN cycle, p99 (median of runs / worst run) | {result['cycle_p99_us']} / \
{result['cycle_max_p99_us']} µs |
| `read_bytes("GVL_CDPR.aTorqueBuffer")` (14 336 B) | {result['read_ring_buffer_us']} µs |
| `write_bytes("GVL_CDPR.stGateway")` (16 B) | {result['write_gateway_status_us']} µs |
| `read_bytes("GVL_CDPR.nSampleCount")` | {result['read_sample_count_us']} µs |
| `load_project` with the parse cache warm (median of 3) | {result['load_cached_s']} s |
| `load_project` in this run (first: parses what the cache lacks) | {result['load_first_s']} s |
| `project.instantiate()` | {result['instantiate_ms']} ms |

At the p99 a 10 ms task leaves room for about {budget:.0f}x real time in one
Python thread. Parsing is blark's Earley parser (several seconds per POU), so
`load_project` caches the parsed dataclasses by file content under
`$CDPR_CACHE_DIR/st-parse` (default `~/.cache/cdpr-gateway`).
Reproduce: `.venv/bin/python -m benchmarks st`.
"""
