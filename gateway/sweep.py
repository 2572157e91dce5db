"""``cdpr-gateway sweep``: a detector parameter grid over recordings, on Dask.

This module owns the grid (:func:`parse_grid`: the cartesian product of the
``--param NAME=V1,V2,...`` lists), the Dask task graph (:func:`sweep`), the
local cluster's settings (:func:`local_client`) and the command. Every grid
point is evaluated by :func:`gateway.evaluate.evaluate_recording` and turned
into JSON by :func:`gateway.evaluate.evaluation_json`, the very functions
behind ``cdpr-gateway evaluate``, so a sweep row holds the same numbers as
``evaluate --set`` for that point.

Tasks receive recording PATHS, not arrays: each worker reads the file
itself with :func:`gateway.recordings.read_recording` and its label log
(``REC.log`` beside ``REC.csv``) with :func:`gateway.recordings.read_labels`,
and keeps the last recording it read for the next task on the same file.
By default a task is one grid point (the best balance between workers), the
slowest points (largest ``M``) of each recording submitted first so that the
sweep ends on short tasks. docs/SWEEP.md has the measurements.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

if TYPE_CHECKING:  # the reader pulls in numpy: imported where a task runs, not for --help
    from gateway.detector.params import ParamValue
    from gateway.recordings import Recording

_Labels = list[tuple[float, float]]

__all__ = ["LOCAL_CLUSTER_CONFIG", "MAX_GRID_POINTS", "SweepResult", "evaluate_points",
           "local_client", "parse_grid", "plan_tasks", "slowest_first", "sweep", "sweep_command",
           "sweep_json"]

#: The most grid points one sweep takes: each is at least one evaluation of every
#: recording, so more than this is a typo in an axis, not a study.
MAX_GRID_POINTS = 100_000

#: Dask settings of the local cluster (docs/SWEEP.md, "Cluster settings", has
#: the measurements). Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 in its
#: workers, which also turns off glibc's adaptive mmap threshold: every
#: array above 128 KiB is then mmap'ed and page-faulted afresh, and the
#: detector allocates many: an evaluation took 1.5x the CPU time. The
#: statistical profiler samples the computing thread's stack every 10 ms
#: (10 % of the CPU time here); nothing reads its profiles without a dashboard.
#: Worker saturation 1.0: a worker holds only the task it runs, so the next
#: task goes to whichever worker frees first instead of waiting behind a
#: running one (Dask's 1.1 rounds up to two tasks per 1-thread worker).
#: OMP/MKL/OPENBLAS_NUM_THREADS=1 stay (one BLAS thread per worker).
LOCAL_CLUSTER_CONFIG: dict[str, object] = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,  # None: not set
    "distributed.worker.profile.enabled": False,
    "distributed.scheduler.worker-saturation": 1.0,
}


@dataclass(frozen=True)
class SweepResult:
    """One grid point on one recording.

    ``params`` are all the detector overrides applied (the fixed ``--set``
    values, then the grid point's), so ``evaluate --set`` with each of them
    reproduces the row. ``scores`` is evaluate's JSON entry for the method
    (scoring keys only with a label log, ``refits``, ``wall_s``,
    ``anomaly_intervals``, ``events``). ``fault`` is the detector's fault
    (e.g. unusable calibration), None normally.
    """

    recording: str
    params: Mapping[str, ParamValue]
    scores: Mapping[str, Any]  # evaluate's JSON entry
    fault: str | None = None

    def as_json(self) -> dict:
        row = {"recording": self.recording, "params": dict(self.params), **self.scores}
        if self.fault is not None:
            row["fault"] = self.fault
        return row


def parse_grid(specs: Sequence[str], fixed: Mapping[str, ParamValue] | None = None
               ) -> list[dict[str, ParamValue]]:
    """The grid points of ``--param NAME=V1,V2,...`` specs, in order.

    The grid is the cartesian product of the lists, the last spec varying
    fastest; each point is ``{**fixed, **choice}``. Values are typed and
    checked like ``--set`` (:func:`gateway.detector.parse_assignment`).
    Raises ValueError naming the spec and the reason: no ``=``, an empty
    value, an unknown name (the message lists the known ones), a bad type,
    a name given twice, a name also fixed with ``--set``, or more than
    :data:`MAX_GRID_POINTS` points (checked before the grid is built).
    """
    from gateway.detector import parse_assignment

    fixed = dict(fixed or {})
    axes: dict[str, list[ParamValue]] = {}
    for spec in specs:
        name, sep, raw = spec.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"--param {spec!r}: expected NAME=V1,V2,...")
        texts = [t.strip() for t in raw.split(",")]
        if any(not t for t in texts):
            raise ValueError(f"--param {spec!r}: empty value in the list")
        values = [parse_assignment(f"{name}={t}")[1] for t in texts]
        if name in axes:
            raise ValueError(f"--param {spec!r}: {name} is already a grid axis")
        if name in fixed:
            raise ValueError(f"--param {spec!r}: {name} is also fixed with --set")
        if len(set(values)) != len(values):
            raise ValueError(f"--param {spec!r}: a value is listed twice")
        axes[name] = values
    points = math.prod(len(values) for values in axes.values())
    if points > MAX_GRID_POINTS:
        raise ValueError(f"the grid has {points} points, more than {MAX_GRID_POINTS}: "
                         "split it into several sweeps")
    names = list(axes)
    return [{**fixed, **dict(zip(names, combo, strict=True))}
            for combo in itertools.product(*axes.values())]


def slowest_first(grid: Sequence[Mapping[str, ParamValue]]) -> list[int]:
    """Indices of ``grid``, the points expected to take longest first.

    The expectation is the window length ``M`` (the GMM's dimension is 4 M;
    in the paper study an evaluation at M = 20 took ~15x as long as at M =
    1), grid order among equal ``M``. Submitted in this order, the sweep's
    last tasks are its shortest, so the workers finish close together.
    """
    from gateway.detector import DetectorParams

    default_m = DetectorParams().M
    return sorted(range(len(grid)), key=lambda i: -int(grid[i].get("M", default_m)))


def plan_tasks(order: Sequence[int], points_per_task: int = 1) -> list[list[int]]:
    """The grid-point indices of each task of one recording, in submission order.

    ``order`` is the points' order (:func:`slowest_first`). With ``n`` tasks,
    task ``i`` holds ``order[i], order[i + n], ...``: a stride, so every task
    mixes slow and fast points and the first task is the slowest.
    """
    n_tasks = max(1, math.ceil(len(order) / points_per_task))
    return [list(order[i::n_tasks]) for i in range(n_tasks)]


#: ``(identity of the recording and label files, Recording, labels)`` of the
#: last read in this process: a worker running several tasks of a recording
#: in a row reads it once (a cached read is a SHA-256 of the whole file).
_last_read: tuple[tuple, Recording, _Labels | None] | None = None


def _file_identity(path: Path) -> tuple | None:
    try:
        stat = path.stat()
    except FileNotFoundError:
        return None
    return (str(path), stat.st_ino, stat.st_size, stat.st_mtime_ns)


def _read(path: Path, use_cache: bool) -> tuple[Recording, _Labels | None]:
    """The recording at ``path`` and its label log (None without one)."""
    from gateway.recordings import read_labels, read_recording

    global _last_read
    labels_path = path.with_suffix(".log")
    key = (use_cache, _file_identity(path), _file_identity(labels_path))
    if _last_read is not None and _last_read[0] == key:
        return _last_read[1], _last_read[2]
    _last_read = None  # let the previous recording go before reading the next
    rec = read_recording(path, use_cache=use_cache)
    truth = read_labels(labels_path) if labels_path.is_file() else None
    _last_read = (key, rec, truth)
    return rec, truth


def _forget_last_read() -> None:
    """Free the kept recording (run on every worker when a sweep ends)."""
    global _last_read
    _last_read = None


def evaluate_points(recording: str, method: str, points: Sequence[Mapping[str, ParamValue]],
                    use_cache: bool = True) -> list[SweepResult]:
    """Evaluate ``method`` at each of ``points`` on one recording (a Dask task).

    Runs where the worker runs: reads ``recording`` and the label log beside
    it there (or reuses them if this process's last read was of the same,
    unchanged files). Raises RecordingError / OSError naming the file.
    """
    from gateway.evaluate import evaluate_recording, evaluation_json

    rec, truth = _read(Path(recording), use_cache)
    results = []
    for point in points:
        overrides = dict(point)
        try:
            [result] = evaluate_recording(rec.time_s, rec.torque, rec.calibration_s, truth,
                                          [method], overrides)
        except ValueError as error:
            raise ValueError(f"{recording}: {error}") from None
        calibration_s = float(overrides.get("calibration_s", rec.calibration_s))
        document = evaluation_json(recording, int(rec.torque.shape[0]), float(rec.duration_s),
                                   calibration_s, [result])
        results.append(SweepResult(recording=recording, params=overrides,
                                   scores=document["methods"][method], fault=result.fault))
    return results


def sweep(client, recordings: Sequence[str], grid: Sequence[Mapping[str, ParamValue]],
          method: str, *, points_per_task: int = 1, use_cache: bool = True,
          on_done: Callable[[int], None] | None = None) -> list[SweepResult]:
    """Run every grid point on every recording as Dask tasks on ``client``.

    ``recordings`` are paths as the WORKERS see them. Tasks are submitted
    recording by recording (a worker then reads each recording about once),
    the slowest points of each first. Results come back in order
    (recordings, then grid points), whatever order the tasks finish in;
    ``on_done(n)`` is called with the number of grid points of each
    finished task. A task's exception (unreadable recording) is raised
    here, after the remaining tasks are cancelled.
    """
    from distributed import as_completed

    plan = plan_tasks(slowest_first(grid), points_per_task)
    futures = {}
    for r, recording in enumerate(recordings):
        for indices in plan:
            future = client.submit(evaluate_points, recording, method,
                                   [grid[i] for i in indices], use_cache, pure=False)
            futures[future] = (r, indices)
    table: dict[tuple[int, int], SweepResult] = {}
    try:
        for future in as_completed(futures):
            r, indices = futures[future]
            for i, result in zip(indices, future.result(), strict=True):
                table[r, i] = result
            if on_done is not None:
                on_done(len(indices))
    finally:
        client.cancel([f for f in futures if not f.done()])
    client.run(_forget_last_read)
    return [table[r, i] for r in range(len(recordings)) for i in range(len(grid))]


def sweep_json(results: Sequence[SweepResult], method: str) -> dict:
    """The ``--json`` document (docs/INTERFACES.md section 2), plus the method."""
    return {"method": method, "results": [r.as_json() for r in results]}


@contextmanager
def local_client(workers: int, *,
                 config: Mapping[str, object] = LOCAL_CLUSTER_CONFIG) -> Iterator[object]:
    """A Dask client on a fresh local cluster of ``workers`` processes with one
    thread each, no dashboard, and the Dask ``config`` applied while it starts
    (:data:`LOCAL_CLUSTER_CONFIG`; the benchmark also measures ``{}``, Dask's
    defaults). Processes, not threads: the detector is numpy/sklearn code that
    partly holds the GIL, so threads of one process would not scale."""
    import dask
    from distributed import Client, LocalCluster

    with warnings.catch_warnings(), dask.config.set(dict(config)):
        # its HTTP port taken by another cluster: it takes another
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client:
        yield client


@contextmanager
def _remote_client(address: str) -> Iterator[object]:
    from distributed import Client

    try:
        client = Client(address, timeout="5s")
    except OSError as error:
        raise click.ClickException(f"--scheduler {address}: cannot connect: {error}") from None
    with client:
        yield client


def _table(results: Sequence[SweepResult]) -> str:
    names = list(dict.fromkeys(k for r in results for k in r.params))
    header = ("recording", *names, "TP %", "TN %", "events", "false alarms/h", "refits",
              "wall s")

    def cell(value: object, digits: int = 2) -> str:
        return "-" if value is None else (f"{value:.{digits}f}" if isinstance(value, float)
                                          else str(value))

    rows = [header]
    for r in results:
        s = r.scores
        if r.fault is not None:
            scored = ("FAULT", "-", "-", "-")
        elif "events" in s:
            detected = sum(1 for e in s["events"] if e["detected"])
            scored = (cell(s["tp_pct"]), cell(s["tn_pct"]), f"{detected}/{len(s['events'])}",
                      cell(s["false_alarms_per_hour"]))
        else:
            scored = ("-", "-", "-", "-")
        rows.append((Path(r.recording).name, *(cell(r.params.get(n), 3) for n in names), *scored,
                     str(s["refits"]), cell(s["wall_s"], 3)))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join([row[0].ljust(widths[0])] + [c.rjust(w) for c, w in
                                                     zip(row[1:], widths[1:], strict=True)])
             for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


class _SweepCommand(click.Command):
    """Lists the detector parameters in --help, imported only when shown."""

    def format_epilog(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        from gateway.detector import PARAMETERS

        with formatter.section("Detector parameters (--param / --set, see docs/DETECTOR.md)"):
            formatter.write_dl(list(PARAMETERS.items()))


@click.command("sweep", cls=_SweepCommand)
@click.argument("recordings", nargs=-1, required=True,
                type=click.Path(dir_okay=False, path_type=Path))
@click.option("--param", "grid_specs", multiple=True, required=True, metavar="NAME=V1,V2,...",
              help="A grid axis; repeatable. The grid is the cartesian product of the axes.")
@click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE",
              help="A detector parameter fixed for every grid point; repeatable.")
@click.option("--method", type=click.Choice(["adaptive", "paper", "no-update", "power"]),
              default="adaptive", show_default=True, help="Detector method.")
@click.option("--scheduler", metavar="tcp://HOST:PORT",
              help="Run on this existing Dask cluster (paths must be valid on its workers). "
                   "Default: a local cluster of --workers processes.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker processes of the local cluster. Default: the number of cores.")
@click.option("--points-per-task", type=click.IntRange(min=1), default=1, show_default=True,
              help="Grid points evaluated per task.")
@click.option("--json", "json_out", metavar="PATH|-",
              help="Write the results as JSON ('-': stdout).")
@click.option("--no-cache", is_flag=True,
              help="Workers parse the recording text even if a parsed copy is cached.")
def sweep_command(recordings: tuple[Path, ...], grid_specs: tuple[str, ...],
                  assignments: tuple[str, ...], method: str, scheduler: str | None,
                  workers: int | None, points_per_task: int, json_out: str | None,
                  no_cache: bool) -> None:
    """Evaluate a detector parameter grid over recordings (REC.csv ...) as Dask
    tasks, each scored against the label log beside it (REC.log) when there
    is one. Every row equals `cdpr-gateway evaluate REC --method METHOD
    --set ...` for its parameters."""
    from gateway.detector import params_for, parse_assignment

    try:
        fixed = dict(parse_assignment(a) for a in assignments)
    except ValueError as error:
        raise click.BadParameter(str(error), param_hint="--set") from None
    try:
        grid = parse_grid(grid_specs, fixed)
    except ValueError as error:
        raise click.BadParameter(str(error), param_hint="--param") from None
    try:  # check every point before starting a cluster
        for point in grid:
            params_for(method, **{"calibration_s": 10.0, **point})
    except ValueError as error:
        raise click.BadParameter(f"grid point {point}: {error}", param_hint="--param") from None

    if scheduler is None:  # local workers see our files: check them, pass absolute paths
        missing = [str(p) for p in recordings if not p.is_file()]
        if missing:
            raise click.BadParameter(f"no such file: {', '.join(missing)}",
                                     param_hint="RECORDINGS")
        paths = [str(p.resolve()) for p in recordings]
        connect = local_client(workers or os.cpu_count() or 1)
    else:  # paths as the remote workers see them
        paths = [str(p) for p in recordings]
        connect = _remote_client(scheduler)

    total = len(paths) * len(grid)
    click.echo(f"sweep: {len(grid)} grid points x {len(paths)} recording(s) = {total} "
               f"evaluations, method {method}", err=True)
    with connect as client, click.progressbar(length=total, label="sweep", file=sys.stderr) as bar:
        try:
            results = sweep(client, paths, grid, method, points_per_task=points_per_task,
                            use_cache=not no_cache, on_done=bar.update)
        except (ValueError, OSError) as error:  # RecordingError is a ValueError
            raise click.ClickException(str(error)) from None
    shown = {path: str(given) for path, given in zip(paths, recordings, strict=True)}
    results = [SweepResult(shown[r.recording], r.params, {**r.scores}, r.fault) for r in results]
    faults = [r for r in results if r.fault is not None]
    for r in faults:
        click.echo(f"{r.recording} {r.params}: FAULT: {r.fault}", err=True)

    document = sweep_json(results, method)
    if json_out == "-":
        click.echo(json.dumps(document, indent=1))
        return
    click.echo(_table(results))
    if json_out:
        Path(json_out).write_text(json.dumps(document, indent=1) + "\n")
