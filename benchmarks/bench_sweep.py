"""Throughput of ``cdpr-gateway sweep`` with 1 and 2 Dask workers.

    .venv/bin/python -m benchmarks sweep

Two simulated recordings (``paper-09``, 0.5 h each, seeds 11 and 12), the
``paper`` method, grid M in {3, 5, 8} x gamma in {0.25, 0.5} (12
evaluations). Each configuration is a warm local cluster (started, workers
imported and the recordings cached once, before timing); the timed part
is one :func:`gateway.sweep.sweep` call, the command's own code path.
Configurations are interleaved run by run (the machine is shared, so a
load change hits all of them alike); medians of ``RUNS`` runs. Also: 2
worker processes with one grid point per task and with one task per
recording (6 points), 1 process with 2 threads (why the default is
processes), and the wall time of the whole command in a fresh process
(cluster start included). The CPU time the worker processes got per wall
second shows how much of the shared 2-core machine the sweep really had.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

RUNS = 3
HOURS = 0.5
METHOD = "paper"
GRID_SPECS = ("M=3,5,8", "gamma=0.25,0.5")
BIN = Path(sys.executable).parent

#: name -> (worker processes, threads per worker, points per task (None = auto))
CONFIGS = {
    "1 worker": (1, 1, None),
    "2 workers": (2, 1, None),
    "2 workers, 1 point per task": (2, 1, 1),
    "2 workers, 6 points per task": (2, 1, 6),
    "1 process x 2 threads": (1, 2, None),
}


def _simulate(folder: Path) -> list[str]:
    paths = []
    for seed in (11, 12):
        out = folder / f"paper-09-s{seed}.csv"
        subprocess.run([str(BIN / "cdpr-plc-mock"), "simulate", "--scenario", "paper-09",
                        "--hours", str(HOURS), "--seed", str(seed), "--out", str(out)],
                       check=True, capture_output=True, timeout=600)
        paths.append(str(out))
    return paths


def run() -> dict:
    import logging

    from distributed import Client, LocalCluster

    from gateway.sweep import evaluate_points, parse_grid, sweep

    grid = parse_grid(GRID_SPECS)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        recordings = _simulate(Path(tmp))
        evaluations = len(grid) * len(recordings)
        clients = {}
        start_s = {}
        for name, (workers, threads, _) in CONFIGS.items():
            started = time.perf_counter()
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=threads, processes=True,
                dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
            start_s[name] = time.perf_counter() - started
            # warm-up: imports on every worker, recordings into the cache
            warm = [client.submit(evaluate_points, r, METHOD, [{"M": 1}], pure=False,
                                  workers=[w]) for w in client.scheduler_info()["workers"]
                    for r in recordings]
            client.gather(warm)
            clients[name] = client
        times: dict[str, list[float]] = {name: [] for name in CONFIGS}
        cores: dict[str, list[float]] = {name: [] for name in CONFIGS}
        for _ in range(RUNS):
            for name, (_, _, per_task) in CONFIGS.items():
                cpu_before = sum(clients[name].run(time.process_time).values())
                started = time.perf_counter()
                rows = sweep(clients[name], recordings, grid, METHOD, points_per_task=per_task)
                wall_s = time.perf_counter() - started
                cpu_s = sum(clients[name].run(time.process_time).values()) - cpu_before
                times[name].append(wall_s)
                cores[name].append(cpu_s / wall_s)
                assert len(rows) == evaluations and not any(r.fault for r in rows)
        # the whole command, fresh process, its own 2-worker cluster (one run: it is slow)
        started = time.perf_counter()
        subprocess.run([str(BIN / "cdpr-gateway"), "sweep", *recordings, "--method", METHOD,
                        "--workers", "2", *[a for s in GRID_SPECS for a in ("--param", s)],
                        "--json", os.devnull], check=True, capture_output=True, timeout=900)
        command_s = time.perf_counter() - started
    load_after = os.getloadavg()

    configs = {}
    for name, values in times.items():
        median = statistics.median(values)
        configs[name] = {
            "median_s": round(median, 2),
            "runs_s": [round(v, 2) for v in values],
            "points_per_s": round(evaluations / median, 3),
            "recording_h_per_s": round(evaluations * HOURS / median, 3),
            "cluster_start_s": round(start_s[name], 2),
            "worker_cores_used": round(statistics.median(cores[name]), 2),
            "points_per_worker_cpu_s": round(statistics.median(
                evaluations / (t * c) for t, c in zip(values, cores[name], strict=True)), 3),
        }
    one, two = configs["1 worker"]["median_s"], configs["2 workers"]["median_s"]
    return {
        "grid": list(GRID_SPECS),
        "method": METHOD,
        "recordings": len(recordings),
        "hours_each": HOURS,
        "evaluations": evaluations,
        "runs": RUNS,
        "configs": configs,
        "speedup_2_vs_1": round(one / two, 2),
        "command_2_workers_s": round(command_s, 1),
        "load_average_1min_before_after": [round(load_before[0], 1), round(load_after[0], 1)],
    }


def markdown(result: dict) -> str:
    lines = [
        "## Sweep (`cdpr-gateway sweep` on Dask)",
        "",
        f"`.venv/bin/python -m benchmarks sweep`: {result['recordings']} simulated `paper-09` "
        f"recordings of {result['hours_each']} h, method `{result['method']}`, grid "
        f"{' x '.join('`' + g + '`' for g in result['grid'])} = {result['evaluations']} "
        f"evaluations per sweep; warm local clusters, the timed part is one "
        f"`gateway.sweep.sweep` call; configurations interleaved, median of {result['runs']} "
        f"runs. Machine: {result.get('machine', '?')}; shared with other work, 1-min load "
        f"average {result['load_average_1min_before_after'][0]} before and "
        f"{result['load_average_1min_before_after'][1]} after.",
        "",
        "| cluster | sweep s (median) | runs s | grid points/s | recording-h/s "
        "| worker CPU s per wall s | grid points per worker CPU s | cluster start s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, c in result["configs"].items():
        lines.append(f"| {name} | {c['median_s']} | {', '.join(map(str, c['runs_s']))} | "
                     f"{c['points_per_s']} | {c['recording_h_per_s']} | "
                     f"{c['worker_cores_used']} | {c['points_per_worker_cpu_s']} | "
                     f"{c['cluster_start_s']} |")
    lines += [
        "",
        f"Speed-up of 2 worker processes over 1: **{result['speedup_2_vs_1']}x** (target: "
        f"about 2x). The whole command in a fresh process (`--workers 2`, cluster start and "
        f"worker imports included): {result['command_2_workers_s']} s. \"Worker CPU s per "
        f"wall s\" is the CPU time the worker processes got during the sweep over its wall "
        f"time: the cores the sweep actually obtained on the shared machine (2.0 = both).",
    ]
    return "\n".join(lines)
