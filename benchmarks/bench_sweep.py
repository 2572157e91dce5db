"""Throughput of ``cdpr-gateway sweep`` with 1 and 2 Dask workers.

    .venv/bin/python -m benchmarks sweep

Two simulated recordings (``paper-09``, 0.5 h each, seeds 11 and 12), the
``paper`` method, grid M in {3, 5, 8} x gamma in {0.25, 0.5} (12
evaluations). One configuration at a time: its local cluster is started
(:func:`gateway.sweep.local_client`, the command's own), warmed (imports on
every worker, recordings in the parse cache), timed over one
:func:`gateway.sweep.sweep` call (the command's code path) and closed before
the next starts, so no idle cluster takes CPU from the one measured.
Configurations are interleaved run by run (the machine is shared, so a load
change hits all of them alike); medians of ``RUNS`` runs. Besides the
command's defaults: one task per recording (6 points), Dask's own settings
(``local_client(config={})`` instead of ``LOCAL_CLUSTER_CONFIG``), and the
same evaluations serially in this process without Dask (the floor: what the
work costs) and on 2 plain spawned processes without Dask (what 2 processes
get out of the machine at all). Then 1 and 2 workers on a bigger grid (30
evaluations, closer to a real study: the tail of uneven tasks weighs less).
Then the whole command in a fresh process with 1 and with 2 workers
(imports, cluster start and close included). The CPU time the worker
processes and this process (scheduler, nannies, client) got per wall second
shows how much of the shared 2-core machine the sweep really had; the rest
of the machine's busy time (/proc/stat) is other jobs.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUNS = 3
HOURS = 0.5
METHOD = "paper"
GRID_SPECS = ("M=3,5,8", "gamma=0.25,0.5")
#: a bigger grid, closer to a real study, for 1 and 2 workers only (time budget)
BIG_GRID_SPECS = ("M=2,3,5,8,10", "gamma=0.25,0.5,0.75")
BIN = Path(sys.executable).parent
SERIAL = "serial, this process, no Dask"
POOL = "2 plain processes (concurrent.futures), no Dask"

#: name -> (worker processes, points per task, the command's cluster settings?)
CONFIGS = {
    "1 worker": (1, 1, True),
    "2 workers": (2, 1, True),
    "2 workers, 6 points per task (one task per recording)": (2, 6, True),
    "1 worker, Dask's default settings": (1, 1, False),
    "2 workers, Dask's default settings": (2, 1, False),
}
BIG_CONFIGS = {
    "1 worker, bigger grid": (1, 1, True),
    "2 workers, bigger grid": (2, 1, True),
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


def _machine_busy_s() -> float:
    """CPU seconds all processes of the machine have used (Linux /proc/stat)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle, iowait
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _time_config(config: tuple, recordings: list[str], grid: list[dict]) -> dict:
    """Start, warm, time one sweep, close; wall and CPU seconds."""
    from gateway import sweep as sweep_module

    workers, per_task, ours = config
    environ = dict(os.environ)  # Dask's nanny writes its worker settings into ours
    settings = sweep_module.LOCAL_CLUSTER_CONFIG if ours else {}
    try:
        with sweep_module.local_client(workers, config=settings) as client:
            warm = [client.submit(sweep_module.evaluate_points, r, METHOD, [{"M": 1}],
                                  pure=False, workers=[w])
                    for w in client.scheduler_info()["workers"] for r in recordings]
            client.gather(warm)
            client.run(sweep_module._forget_last_read)  # the timed sweep reads as a new one
            worker_cpu_s = sum(client.run(time.process_time).values())
            own_cpu_s = time.process_time()
            busy_s = _machine_busy_s()
            started = time.perf_counter()
            rows = sweep_module.sweep(client, recordings, grid, METHOD, points_per_task=per_task)
            wall_s = time.perf_counter() - started
            busy_s = _machine_busy_s() - busy_s
            own_cpu_s = time.process_time() - own_cpu_s
            worker_cpu_s = sum(client.run(time.process_time).values()) - worker_cpu_s
    finally:
        os.environ.clear()
        os.environ.update(environ)
    assert len(rows) == len(recordings) * len(grid) and not any(r.fault for r in rows)
    return {"wall_s": wall_s, "worker_cpu_s": worker_cpu_s, "own_cpu_s": own_cpu_s,
            "busy_s": busy_s}


def _time_serial(recordings: list[str], grid: list[dict]) -> dict:
    from gateway import sweep as sweep_module

    sweep_module._forget_last_read()
    cpu_s = time.process_time()
    busy_s = _machine_busy_s()
    started = time.perf_counter()
    for recording in recordings:
        for point in grid:
            sweep_module.evaluate_points(recording, METHOD, [point])
    wall_s = time.perf_counter() - started
    busy_s = _machine_busy_s() - busy_s
    cpu_s = time.process_time() - cpu_s
    return {"wall_s": wall_s, "worker_cpu_s": cpu_s, "own_cpu_s": 0.0, "busy_s": busy_s}


def _time_pool(recordings: list[str], grid: list[dict]) -> dict:
    """The same tasks, same order, on 2 spawned processes without Dask: what 2
    processes can get out of this machine at all."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from gateway import sweep as sweep_module

    order = sweep_module.slowest_first(grid)
    environ = dict(os.environ)
    os.environ.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                       "OPENBLAS_NUM_THREADS": "1"})  # as Dask's nanny sets them
    try:
        with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
            list(pool.map(sweep_module.evaluate_points, recordings, [METHOD] * 2,
                          [[{"M": 1}]] * 2))  # imports in both processes
            own_cpu_s = time.process_time()
            busy_s = _machine_busy_s()
            started = time.perf_counter()
            futures = [pool.submit(_evaluate_timed, r, grid[i]) for r in recordings for i in order]
            task_cpu_s = [f.result() for f in futures]
            wall_s = time.perf_counter() - started
            busy_s = _machine_busy_s() - busy_s
            own_cpu_s = time.process_time() - own_cpu_s
    finally:
        os.environ.clear()
        os.environ.update(environ)
    return {"wall_s": wall_s, "worker_cpu_s": sum(task_cpu_s), "own_cpu_s": own_cpu_s,
            "busy_s": busy_s}


def _evaluate_timed(recording: str, point: dict) -> float:
    """One evaluation in a pool process; its CPU seconds."""
    from gateway.sweep import evaluate_points

    cpu_s = time.process_time()
    [row] = evaluate_points(recording, METHOD, [point])
    assert row.fault is None
    return time.process_time() - cpu_s


def _time_command(recordings: list[str], workers: int) -> float:
    started = time.perf_counter()
    subprocess.run([str(BIN / "cdpr-gateway"), "sweep", *recordings, "--method", METHOD,
                    "--workers", str(workers), *[a for s in GRID_SPECS for a in ("--param", s)],
                    "--json", os.devnull], check=True, capture_output=True, timeout=900)
    return time.perf_counter() - started


def _summary(samples: list[dict], evaluations: int) -> dict:
    wall = [s["wall_s"] for s in samples]
    median = statistics.median(wall)
    return {
        "median_s": round(median, 2),
        "runs_s": [round(v, 2) for v in wall],
        "points_per_s": round(evaluations / median, 3),
        "recording_h_per_s": round(evaluations * HOURS / median, 3),
        "worker_cores_used": round(statistics.median(
            s["worker_cpu_s"] / s["wall_s"] for s in samples), 2),
        "scheduler_client_cores_used": round(statistics.median(
            s["own_cpu_s"] / s["wall_s"] for s in samples), 2),
        "worker_cpu_s_per_point": round(statistics.median(
            s["worker_cpu_s"] / evaluations for s in samples), 3),
        # the rest of the machine's CPU use: other people's jobs (and the ticks' rounding)
        "other_processes_cores_used": round(statistics.median(
            max(0.0, s["busy_s"] - s["worker_cpu_s"] - s["own_cpu_s"]) / s["wall_s"]
            for s in samples), 2),
    }


def run() -> dict:
    from gateway.sweep import evaluate_points, parse_grid

    grid = parse_grid(GRID_SPECS)
    big_grid = parse_grid(BIG_GRID_SPECS)
    load_before = os.getloadavg()
    loads = []
    with tempfile.TemporaryDirectory() as tmp:
        recordings = _simulate(Path(tmp))
        evaluations = len(grid) * len(recordings)
        for recording in recordings:  # this process's imports and the parse cache
            evaluate_points(recording, METHOD, [{"M": 1}])
        samples: dict[str, list[dict]] = {
            name: [] for name in (*CONFIGS, SERIAL, POOL, *BIG_CONFIGS)}
        commands: dict[int, list[float]] = {1: [], 2: []}
        for _ in range(RUNS):
            loads.append(os.getloadavg()[0])
            for name, config in CONFIGS.items():
                samples[name].append(_time_config(config, recordings, grid))
            samples[SERIAL].append(_time_serial(recordings, grid))
            samples[POOL].append(_time_pool(recordings, grid))
            for name, config in BIG_CONFIGS.items():
                samples[name].append(_time_config(config, recordings, big_grid))
            for workers in commands:
                commands[workers].append(_time_command(recordings, workers))
    load_after = os.getloadavg()

    big_evaluations = len(big_grid) * len(recordings)
    configs = {name: _summary(values, big_evaluations if name in BIG_CONFIGS else evaluations)
               for name, values in samples.items()}

    def ratio(slow: str, fast: str) -> float:
        return round(configs[slow]["median_s"] / configs[fast]["median_s"], 2)

    command_s = {w: statistics.median(v) for w, v in commands.items()}
    return {
        "grid": list(GRID_SPECS),
        "method": METHOD,
        "recordings": len(recordings),
        "hours_each": HOURS,
        "evaluations": evaluations,
        "big_grid": list(BIG_GRID_SPECS),
        "big_grid_evaluations": big_evaluations,
        "runs": RUNS,
        "configs": configs,
        "speedup_2_vs_1": ratio("1 worker", "2 workers"),
        "speedup_2_vs_1_dask_settings": ratio("1 worker, Dask's default settings",
                                              "2 workers, Dask's default settings"),
        "speedup_2_workers_vs_serial": ratio(SERIAL, "2 workers"),
        "speedup_2_plain_processes_vs_serial": ratio(SERIAL, POOL),
        "speedup_2_vs_1_big_grid": ratio("1 worker, bigger grid", "2 workers, bigger grid"),
        "command_s": {f"{w} worker{'s' if w > 1 else ''}": {
            "median_s": round(command_s[w], 2), "runs_s": [round(v, 2) for v in commands[w]]}
            for w in commands},
        "command_speedup_2_vs_1": round(command_s[1] / command_s[2], 2),
        "load_average_1min_before_after": [round(load_before[0], 1), round(load_after[0], 1)],
        "load_average_1min_per_run": [round(v, 1) for v in loads],
    }


def markdown(result: dict) -> str:
    loads = result["load_average_1min_per_run"]
    lines = [
        "## Sweep (`cdpr-gateway sweep` on Dask)",
        "",
        f"`.venv/bin/python -m benchmarks sweep`: {result['recordings']} simulated `paper-09` "
        f"recordings of {result['hours_each']} h, method `{result['method']}`, grid "
        f"{' x '.join('`' + g + '`' for g in result['grid'])} = {result['evaluations']} "
        f"evaluations per sweep (the \"bigger grid\" rows: "
        f"{' x '.join('`' + g + '`' for g in result['big_grid'])} = "
        f"{result['big_grid_evaluations']} evaluations). One local cluster at a time "
        f"(started, warmed, one `gateway.sweep.sweep` call timed, closed); configurations "
        f"interleaved, median of "
        f"{result['runs']} runs. Machine: {result.get('machine', '?')}; shared with other "
        f"work, 1-min load average {result['load_average_1min_before_after'][0]} before, "
        f"{result['load_average_1min_before_after'][1]} after, "
        f"{', '.join(map(str, loads))} at the start of each run.",
        "",
        "| configuration | sweep s (median) | runs s | grid points/s | recording-h/s "
        "| worker CPU s per wall s | scheduler+client CPU s per wall s "
        "| other processes' CPU s per wall s | worker CPU s per point |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, c in result["configs"].items():
        lines.append(f"| {name} | {c['median_s']} | {', '.join(map(str, c['runs_s']))} | "
                     f"{c['points_per_s']} | {c['recording_h_per_s']} | "
                     f"{c['worker_cores_used']} | {c['scheduler_client_cores_used']} | "
                     f"{c['other_processes_cores_used']} | {c['worker_cpu_s_per_point']} |")
    commands = result["command_s"]
    lines += [
        "",
        f"Speed-up of 2 worker processes over 1 (the command's settings): "
        f"**{result['speedup_2_vs_1']}x** (target: about 2x); with Dask's default worker "
        f"settings {result['speedup_2_vs_1_dask_settings']}x; 2 workers against the same "
        f"evaluations run serially without Dask: {result['speedup_2_workers_vs_serial']}x; "
        f"2 plain processes without Dask against serial: "
        f"{result['speedup_2_plain_processes_vs_serial']}x (what two processes get out of "
        f"this machine at all); on the bigger grid 2 workers against 1: "
        f"**{result['speedup_2_vs_1_big_grid']}x**. "
        f"The whole command in a fresh process (imports, cluster start and close "
        f"included): {commands['1 worker']['median_s']} s with `--workers 1`, "
        f"{commands['2 workers']['median_s']} s with `--workers 2` "
        f"({result['command_speedup_2_vs_1']}x; runs "
        f"{', '.join(map(str, commands['1 worker']['runs_s']))} and "
        f"{', '.join(map(str, commands['2 workers']['runs_s']))} s). \"Worker CPU s per "
        f"wall s\" is the CPU time the worker processes got during the sweep over its wall "
        f"time: the cores the sweep actually obtained on the shared machine (2.0 = both); "
        f"the scheduler, the nannies and the client run in the benchmark's own process.",
    ]
    return "\n".join(lines)
