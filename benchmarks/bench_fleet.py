"""Fleet scale: ONE ``cdpr-gateway run`` process serving N mock PLCs at 100 Hz.

    .venv/bin/python -m benchmarks fleet

Each robot is a ``cdpr-plc-mock serve --scenario gust-cycles --hours 0.04
--loop --no-program`` process (its own seed; 144 s of simulated torques with
a gust at about 33-55 s and another from about 88 s, replayed in a loop at
1x, i.e. 100 samples/s) on its own loopback address, 127.0.0.201 and up; the
gateway (OPC-UA None read-only, metrics endpoint) binds 127.0.0.200. The
gateway's models live in ``build/bench-fleet/models`` and are kept between
runs, so later runs reload them (probation) instead of calibrating.

One measurement at N robots (:func:`measure`): start the mocks, start the
gateway, wait until every robot is MONITORING, then for ``window_s``:

- CPU seconds of the gateway process (``/proc/<pid>/stat`` utime + stime),
  of its fit worker process, and of all mocks together, over wall seconds;
- from the gateway's Prometheus endpoint (difference of two scrapes):
  samples processed and lost per robot, the ``cdpr_sample_to_write_seconds``
  and ``cdpr_verdict_change_latency_seconds`` histograms (quantiles are
  given as the upper bound of the bucket that holds them: honest, coarse);
- an independent check (:class:`Watcher`, plain pyads, nothing of
  ``gateway.plc``): a thread reads ``stGateway`` then ``nSampleCount`` of a
  few robots every ~2 ms; at each new heartbeat, the written verdict's
  age is ``(nSampleCount - 1 - nEvaluatedSeq) x 10 ms``: how far the newest
  sample the PLC has is ahead of the newest the verdict covers. It is
  quantised to 10 ms and includes the watcher's own delay, so it is an upper
  bound of sample-to-write latency (and the one the PLC's stale check sees);
- the gateway's warnings about its own lateness (``write_late``,
  ``slow_step``) in its log, and the 1-minute load average.

Figures (issue 8): at most 5 % of one core per robot, 16 robots with
nothing lost, a verdict change written within 75 ms p99. The breaking
point: N is raised (``BREAK_NS``) until a robot loses samples, falls behind
(processed < 97 % of what its PLC produced) or the latencies' p99 passes
75 ms. Past 30 loopback addresses, each mock runs at ``--speed 2`` with
the gateway at ``--speed 2`` (every poll, write and sample twice as often:
a robot at 2x loads the gateway like two at 1x).

The module also is the fleet harness of ``tests/gateway/test_fleet.py``
(:class:`Fleet`, :func:`scrape`).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from gateway.plc.layout import GATEWAY_STATUS_STRUCT

__all__ = ["Fleet", "FleetStartError", "Metrics", "Watcher", "fleet_config", "measure",
           "proc_cpu_s", "scrape"]

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
WORK_DIR = REPO / "build" / "bench-fleet"
GATEWAY_IP = "127.0.0.200"
MOCK_IPS = tuple(f"127.0.0.{x}" for x in range(201, 231))
SAMPLE_PERIOD_S = 0.01
CLOCK_TICKS_S = os.sysconf("SC_CLK_TCK")
MONITORING = 2

CPU_NS = (1, 8, 16)
RUNS = 3
WINDOW_S = 20.0
BREAK_NS = (20, 24, 30)
SWITCHING_ROBOTS = 16
LATENCY_TARGET_S = 0.075
CORE_SHARE_TARGET = 0.05


class FleetStartError(RuntimeError):
    """A mock or the gateway did not come up; the message holds what it said."""


# ----------------------------------------------------------------------------- /proc

def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (its own threads, not its children)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS_S  # utime, stime


def loop_thread_schedstat_s(pid: int) -> tuple[float, float]:
    """(seconds on a CPU, seconds runnable but waiting for one) of the main thread of
    ``pid`` (the asyncio loop's), from ``/proc/<pid>/task/<pid>/schedstat``."""
    on_cpu_ns, waiting_ns, _ = Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()
    return int(on_cpu_ns) / 1e9, int(waiting_ns) / 1e9


def child_pids(pid: int) -> list[int]:
    pids: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with_children = (task / "children").read_text().split()
        pids.extend(int(p) for p in with_children)
    return pids


# --------------------------------------------------------------------------- metrics

@dataclass(frozen=True)
class Metrics:
    """One scrape of the gateway's /metrics: counters and histograms per robot."""

    counters: dict[str, dict[str, float]]  # metric -> robot -> value
    gauges: dict[str, dict[str, float]]
    buckets: dict[str, dict[str, list[tuple[float, float]]]]  # hist -> robot -> [(le, count)]

    def counter(self, name: str, robot: str) -> float:
        return self.counters.get(name, {}).get(robot, 0.0)

    def gauge(self, name: str, robot: str) -> float | None:
        return self.gauges.get(name, {}).get(robot)


def scrape(url: str, timeout_s: float = 5.0) -> Metrics:
    """Fetch and parse ``url`` (the gateway's Prometheus text)."""
    with urllib.request.urlopen(url, timeout=timeout_s) as response:
        text = response.read().decode("utf-8")
    counters: dict[str, dict[str, float]] = {}
    gauges: dict[str, dict[str, float]] = {}
    buckets: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            robot = sample.labels.get("robot")
            if robot is None:
                continue
            if family.type == "counter" and sample.name.endswith("_total"):
                counters.setdefault(family.name, {})[robot] = sample.value
            elif family.type == "gauge":
                gauges.setdefault(family.name, {})[robot] = sample.value
            elif family.type == "histogram" and sample.name.endswith("_bucket"):
                buckets.setdefault(family.name, {}).setdefault(robot, []).append(
                    (float(sample.labels["le"]), sample.value))
    return Metrics(counters, gauges, buckets)


def histogram_delta(before: Metrics, after: Metrics, name: str) -> list[tuple[float, float]]:
    """Cumulative (le, count) of ``name`` between two scrapes, summed over robots."""
    total: dict[float, float] = {}
    for robot, rows in after.buckets.get(name, {}).items():
        old = dict(before.buckets.get(name, {}).get(robot, []))
        for le, count in rows:
            total[le] = total.get(le, 0.0) + count - old.get(le, 0.0)
    return sorted(total.items())


def bucket_quantile(cumulative: list[tuple[float, float]], q: float) -> float | None:
    """Upper bound of the bucket holding quantile ``q`` (inf past the last bound)."""
    if not cumulative or cumulative[-1][1] <= 0:
        return None
    rank = q * cumulative[-1][1]
    return next(le for le, count in cumulative if count >= rank)


# --------------------------------------------------------------------------- watcher

class Watcher:
    """Independent pyads client: age of each newly written verdict, in PLC samples.

    Reads ``GVL_CDPR.stGateway`` then ``GVL_CDPR.nSampleCount`` of each robot in
    turn, every ``period_s``; at a new heartbeat records
    ``nSampleCount - 1 - nEvaluatedSeq`` (see the module docstring).
    """

    def __init__(self, targets: Sequence[tuple[str, str]], period_s: float = 0.002) -> None:
        self.targets = list(targets)  # (ams_net_id, ip)
        self.period_s = period_s
        self.lags_samples: list[int] = []
        self.heartbeats_seen: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fleet-watcher", daemon=True)

    def __enter__(self) -> Watcher:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        import pyads

        plcs = []
        for ams_net_id, ip in self.targets:
            plc = pyads.Connection(ams_net_id, 851, ip)
            plc.open()
            plcs.append((ip, plc))
        last: dict[str, int] = {}
        try:
            while not self._stop.wait(self.period_s):
                for ip, plc in plcs:
                    raw = bytes(plc.read_by_name("GVL_CDPR.stGateway", pyads.PLCTYPE_BYTE * 16))
                    count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
                    heartbeat, evaluated_seq = GATEWAY_STATUS_STRUCT.unpack(raw)[:2]
                    if heartbeat and heartbeat != last.get(ip):
                        if ip in last:  # the first one seen may have been written long ago
                            self.lags_samples.append((count - 1 - evaluated_seq) % 2**32)
                        last[ip] = heartbeat
                        self.heartbeats_seen[ip] = self.heartbeats_seen.get(ip, 0) + 1
        finally:
            for _, plc in plcs:
                plc.close()


# ----------------------------------------------------------------------------- fleet

def free_port(ip: str) -> int:
    with socket.socket() as probe:
        probe.bind((ip, 0))
        return probe.getsockname()[1]


def robot_name(index: int) -> str:
    return f"robot{index + 1:02d}"


def fleet_config(path: Path, mock_ips: Sequence[str], *, gateway_ip: str, opcua_port: int,
                 metrics_port: int, models_dir: Path, calibration_s: float = 10.0,
                 detector_extra: str = "") -> Path:
    """Write a gateway config with one ``[[robots]]`` per mock address
    (``detector_extra``: more TOML lines of ``[detector]``)."""
    robots = "".join(
        f'\n[[robots]]\nname = "{robot_name(i)}"\nip = "{ip}"\nams_net_id = "{ip}.1.1"\n'
        for i, ip in enumerate(mock_ips))
    path.write_text(f"""# cdpr-gateway fleet: {len(mock_ips)} robots in one process (docs/FLEET.md)
[opcua]
endpoint = "opc.tcp://{gateway_ip}:{opcua_port}/cdpr-gateway"
allow_insecure_read = true
security_policies = []

[detector]
calibration_s = {calibration_s}
{detector_extra}

[metrics]
host = "{gateway_ip}"
port = {metrics_port}

[models]
directory = "{models_dir}"
{robots}""", encoding="utf-8")
    return path


@dataclass
class Fleet:
    """N mock PLCs and one ``cdpr-gateway run`` over all of them (a context manager).

    ``mock_ips`` gives N; ``folder`` holds the config and the gateway's log.
    """

    mock_ips: Sequence[str]
    folder: Path
    gateway_ip: str
    models_dir: Path
    speed: float = 1.0
    scenario: str = "gust-cycles"
    hours: float = 0.04
    no_program: bool = True
    calibration_s: float = 10.0
    detector_extra: str = ""
    #: replay this recording (looped) on every mock instead of ``scenario``
    recording: Path | None = None
    #: the command that runs the gateway (default: this venv's ``cdpr-gateway``)
    gateway_argv: tuple[str, ...] = ()
    mocks: list = field(default_factory=list)
    gateway: subprocess.Popen | None = None
    metrics_url: str = ""
    log_path: Path | None = None

    @property
    def robots(self) -> list[str]:
        return [robot_name(i) for i in range(len(self.mock_ips))]

    def __enter__(self) -> Fleet:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        from plc_mock.process import MockStartError, start_mock

        self.folder.mkdir(parents=True, exist_ok=True)
        metrics_port = free_port(self.gateway_ip)
        config = fleet_config(self.folder / "fleet.toml", self.mock_ips,
                              gateway_ip=self.gateway_ip, opcua_port=free_port(self.gateway_ip),
                              metrics_port=metrics_port, models_dir=self.models_dir,
                              calibration_s=self.calibration_s,
                              detector_extra=self.detector_extra)
        self.metrics_url = f"http://{self.gateway_ip}:{metrics_port}/metrics"

        def one(index_ip: tuple[int, str]):
            index, ip = index_ip
            source = (["--recording", str(self.recording)] if self.recording is not None else
                      ["--scenario", self.scenario, "--hours", str(self.hours),
                       "--seed", str(index + 1)])
            args = [*source, "--loop", "--ip", ip, "--speed", str(self.speed)]
            return start_mock([*args, "--no-program"] if self.no_program else args,
                              timeout_s=120)

        # Started a few at a time: 16 interpreters importing numpy at once on 2 cores
        # take longer than one after the other in small groups.
        with ThreadPoolExecutor(max_workers=4) as pool:
            futures = [pool.submit(one, item) for item in enumerate(self.mock_ips)]
            errors = []
            for future in futures:
                try:
                    self.mocks.append(future.result())
                except MockStartError as error:
                    errors.append(str(error))
        if errors:
            raise FleetStartError("\n".join(errors))
        self.log_path = self.folder / "gateway.log"
        with self.log_path.open("w") as log:
            self.gateway = subprocess.Popen(
                [*(self.gateway_argv or (str(BIN / "cdpr-gateway"),)), "run", "--config",
                 str(config),
                 "--speed", str(self.speed)],
                stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path and self.log_path.exists() else ""

    def scrape(self) -> Metrics:
        return scrape(self.metrics_url)

    def wait_until(self, condition: Callable[[Metrics], bool], timeout_s: float,
                   what: str) -> Metrics:
        """Scrape every 0.5 s until ``condition(metrics)``; FleetStartError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        last: Metrics | None = None
        while time.monotonic() < deadline:
            if self.gateway is not None and self.gateway.poll() is not None:
                raise FleetStartError(f"gateway exited ({self.gateway.returncode}):\n{self.log()}")
            try:
                last = self.scrape()
            except OSError:
                last = None  # not serving yet
            if last is not None and condition(last):
                return last
            time.sleep(0.5)
        states = {r: last.gauge("cdpr_detector_state", r) for r in self.robots} if last else {}
        raise FleetStartError(f"timed out after {timeout_s} s waiting for {what}; "
                              f"states {states}\n{self.log()[-4000:]}")

    def all_monitoring(self, metrics: Metrics) -> bool:
        return all(metrics.gauge("cdpr_detector_state", r) == MONITORING for r in self.robots)

    def fit_worker_pids(self) -> list[int]:
        return child_pids(self.gateway.pid) if self.gateway is not None else []

    def stop(self) -> int | None:
        """Stop the gateway, then the mocks; returns the gateway's exit code."""
        code = self.stop_gateway()
        with ThreadPoolExecutor(max_workers=8) as pool:
            list(pool.map(lambda mock: mock.stop(), self.mocks))
        self.mocks.clear()
        return code

    def stop_gateway(self) -> int | None:
        """SIGTERM the gateway (it writes a last not-safe verdict); its exit code."""
        code = None
        if self.gateway is not None:
            if self.gateway.poll() is None:
                self.gateway.send_signal(signal.SIGTERM)
            try:
                code = self.gateway.wait(30)
            except subprocess.TimeoutExpired:
                self.gateway.kill()
                code = self.gateway.wait(5)
        return code


# ------------------------------------------------------------------------- measuring

def _count_warnings(log: str, since_line: int) -> dict[str, int]:
    lines = log.splitlines()[since_line:]
    return {event: sum(f"event={event} " in line for line in lines)
            for event in ("write_late", "slow_step", "stale_verdict", "gap", "link_down")}


_WRITTEN_AFTER = re.compile(r"event=verdict .*written_after_ms=([0-9.]+)")


def verdict_change_ms(log: str, from_line: int = 0) -> list[float]:
    """Every verdict change the gateway logged from ``from_line`` on: ``written_after_ms``,
    the age of the sample that changed the verdict when its ADS write returned
    (the gateway's own estimate, docs/RUNTIME.md; the method of ``bench_runtime``)."""
    return [float(m[1]) for line in log.splitlines()[from_line:]
            if (m := _WRITTEN_AFTER.search(line))]


def measure(n_robots: int, *, window_s: float = WINDOW_S, speed: float = 1.0,
            watch: int = 2, run_label: str = "", detector_extra: str = "",
            models_dir: Path | None = None, gateway_argv: tuple[str, ...] = (),
            recording: Path | None = None) -> dict:
    """One fleet of ``n_robots`` measured over ``window_s`` (see the module docstring)."""
    ips = MOCK_IPS[:n_robots]
    folder = WORK_DIR / f"n{n_robots}{run_label}"
    fleet = Fleet(ips, folder, GATEWAY_IP, models_dir or WORK_DIR / "models", speed=speed,
                  detector_extra=detector_extra, gateway_argv=gateway_argv,
                  recording=recording)
    started_s = time.monotonic()
    with fleet:
        fleet.wait_until(fleet.all_monitoring, timeout_s=60 + 10 * n_robots,
                         what="every robot MONITORING")
        ready_s = time.monotonic() - started_s
        pids = fleet.fit_worker_pids()
        mock_pids = [m.process.pid for m in fleet.mocks]
        log_lines = len(fleet.log().splitlines())
        targets = [(f"{ip}.1.1", ip) for ip in ips[:: max(1, n_robots // watch)][:watch]]
        load_before = os.getloadavg()[0]
        before = fleet.scrape()
        t0 = time.monotonic()
        cpu0 = proc_cpu_s(fleet.gateway.pid)
        sched0 = loop_thread_schedstat_s(fleet.gateway.pid)
        fit0 = sum(proc_cpu_s(p) for p in pids)
        mocks0 = sum(proc_cpu_s(p) for p in mock_pids)
        with Watcher(targets) as watcher:
            time.sleep(window_s)
        after = fleet.scrape()
        wall_s = time.monotonic() - t0
        cpu_s = proc_cpu_s(fleet.gateway.pid) - cpu0
        sched1 = loop_thread_schedstat_s(fleet.gateway.pid)
        fit_s = sum(proc_cpu_s(p) for p in pids) - fit0
        mocks_s = sum(proc_cpu_s(p) for p in mock_pids) - mocks0
        load_after = os.getloadavg()[0]
        warnings = _count_warnings(fleet.log(), log_lines)
        changes_ms = verdict_change_ms(fleet.log(), log_lines)
    processed = {r: after.counter("cdpr_samples_processed", r)
                 - before.counter("cdpr_samples_processed", r) for r in fleet.robots}
    lost = {r: after.counter("cdpr_samples_lost", r) - before.counter("cdpr_samples_lost", r)
            for r in fleet.robots}
    expected = wall_s * speed / SAMPLE_PERIOD_S
    s2w = histogram_delta(before, after, "cdpr_sample_to_write_seconds")
    change = histogram_delta(before, after, "cdpr_verdict_change_latency_seconds")
    lags_ms = sorted(1000 * SAMPLE_PERIOD_S * lag for lag in watcher.lags_samples)

    def pct(values: list[float], q: float) -> float | None:
        return values[min(len(values) - 1, int(q * len(values)))] if values else None

    return {
        "robots": n_robots, "speed": speed, "window_s": round(wall_s, 2),
        "ready_s": round(ready_s, 1),
        "load_average_1min": [round(load_before, 2), round(load_after, 2)],
        "gateway_core_share": cpu_s / wall_s,
        "per_robot_core_share": cpu_s / wall_s / n_robots / speed,
        "fit_worker_core_share": fit_s / wall_s,
        "loop_on_cpu_share": (sched1[0] - sched0[0]) / wall_s,
        "loop_runqueue_wait_share": (sched1[1] - sched0[1]) / wall_s,
        "mocks_core_share": mocks_s / wall_s,
        "processed_min_share": min(processed.values()) / expected,
        "processed_total": sum(processed.values()),
        "lost_total": sum(lost.values()),
        "model_fits": sum(after.counter("cdpr_model_fits", r) - before.counter("cdpr_model_fits", r)
                          for r in fleet.robots),
        "log_path": str(fleet.log_path), "log_window_from_line": log_lines,
        "sample_to_write_s": {q: bucket_quantile(s2w, v) for q, v in
                              (("p50", 0.5), ("p99", 0.99), ("p999", 0.999), ("max", 1.0))},
        "sample_to_write_count": s2w[-1][1] if s2w else 0,
        "verdict_change_s": {q: bucket_quantile(change, v) for q, v in
                             (("p50", 0.5), ("p99", 0.99), ("max", 1.0))},
        "verdict_changes": change[-1][1] if change else 0,
        "verdict_change_ms": changes_ms,
        "watcher_robots": len(targets),
        "watcher_writes": len(lags_ms),
        "watcher_age_ms": {"p50": pct(lags_ms, 0.5), "p99": pct(lags_ms, 0.99),
                           "p999": pct(lags_ms, 0.999), "max": lags_ms[-1] if lags_ms else None},
        "warnings": warnings,
    }


def switching_latency(n_robots: int = SWITCHING_ROBOTS, window_s: float = 40.0) -> dict:
    """N robots whose verdict flips every second: the torques of ``bench_runtime`` (calm,
    then a +-0.06 N·m tension shift switched every 1 s from 50 s on), method
    ``no-update`` (so the verdict follows the torques), looped on every mock."""
    from benchmarks.bench_runtime import _recording

    folder = WORK_DIR / "switching"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "switching.csv"
    if not path.exists():
        path = _recording(folder)
    return measure(n_robots, window_s=window_s, run_label="-switching",
                   detector_extra='method = "no-update"', recording=path,
                   models_dir=WORK_DIR / "models-no-update")


def _keeps_up(row: dict) -> bool:
    p99 = row["sample_to_write_s"]["p99"]
    return (row["lost_total"] == 0 and row["processed_min_share"] >= 0.97
            and p99 is not None and p99 <= LATENCY_TARGET_S)


def _median_row(rows: list[dict]) -> dict:
    """Per-field medians of several runs of the same N (latencies: median of each quantile)."""
    def med(values):
        values = [v for v in values if v is not None]
        return statistics.median(values) if values else None

    out = dict(rows[0])
    for key in ("gateway_core_share", "per_robot_core_share", "fit_worker_core_share",
                "mocks_core_share", "processed_min_share", "window_s", "ready_s"):
        out[key] = med([r[key] for r in rows])
    out["lost_total"] = sum(r["lost_total"] for r in rows)
    out["verdict_changes"] = sum(r["verdict_changes"] for r in rows)
    out["verdict_change_ms"] = [ms for r in rows for ms in r.get("verdict_change_ms", [])]
    for key in ("sample_to_write_s", "verdict_change_s", "watcher_age_ms"):
        out[key] = {q: med([r[key][q] for r in rows]) for q in rows[0][key]}
    out["warnings"] = {k: sum(r["warnings"][k] for r in rows) for k in rows[0]["warnings"]}
    out["load_average_1min"] = [r["load_average_1min"] for r in rows]
    out["runs"] = len(rows)
    return out


def run() -> dict:
    env_runs = int(os.environ.get("CDPR_BENCH_FLEET_RUNS", RUNS))
    window_s = float(os.environ.get("CDPR_BENCH_FLEET_WINDOW_S", WINDOW_S))
    WORK_DIR.mkdir(parents=True, exist_ok=True)
    measure(1, window_s=2.0, run_label="-warm")  # calibrates robot01 once (models kept)
    raw: dict[str, list[dict]] = {}
    for run_index in range(env_runs):  # interleaved: a load change hits every N alike
        for n in CPU_NS:
            row = measure(n, window_s=window_s, run_label=f"-r{run_index}")
            raw.setdefault(str(n), []).append(row)
            print(f"fleet N={n} run {run_index}: {_brief(row)}", flush=True)
    scaling = [_median_row(raw[str(n)]) for n in CPU_NS]
    breaking = []
    for n in BREAK_NS:
        row = measure(n, window_s=window_s, run_label="-break")
        print(f"fleet N={n}: {_brief(row)}", flush=True)
        breaking.append(row)
        if not _keeps_up(row):
            break
    else:
        for n in (20, 30):  # every robot at 2x: twice the polls, writes and samples
            row = measure(n, window_s=window_s, speed=2.0, run_label="-break2x")
            print(f"fleet N={n} at 2x: {_brief(row)}", flush=True)
            breaking.append(row)
            if not _keeps_up(row):
                break
    switching = [switching_latency() for _ in range(2)]
    for row in switching:
        print(f"fleet switching N={SWITCHING_ROBOTS}: {_brief(row)}", flush=True)
    return {"scaling": scaling, "breaking": breaking, "raw": raw, "switching": switching[0],
            "switching_more": switching[1:],
            "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()}


def _brief(row: dict) -> str:
    s2w, age = row["sample_to_write_s"], row["watcher_age_ms"]
    return (f"gateway {100 * row['gateway_core_share']:.1f} % of a core "
            f"({100 * row['per_robot_core_share']:.2f} %/robot), "
            f"fit worker {100 * row['fit_worker_core_share']:.1f} %, "
            f"loop thread on CPU {100 * row.get('loop_on_cpu_share', 0):.1f} % / waiting for "
            f"a CPU {100 * row.get('loop_runqueue_wait_share', 0):.1f} %, "
            f"mocks {100 * row['mocks_core_share']:.0f} %, "
            f"processed min {100 * row['processed_min_share']:.1f} %, "
            f"lost {row['lost_total']:.0f}, "
            f"s2w p50/p99/max <= {_ms(s2w['p50'])}/{_ms(s2w['p99'])}/{_ms(s2w['max'])} ms, "
            f"watcher age p50/p99/max {age['p50']}/{age['p99']}/{age['max']} ms, "
            f"changes {_changes(row)}, "
            f"warnings {row['warnings']}, load {row['load_average_1min']}")


def _ms(value_s: float | None) -> str:
    if value_s is None:
        return "-"
    return "inf" if value_s == float("inf") else f"{1000 * value_s:.0f}"


def _pct(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.1f} %"


def markdown(result: dict) -> str:
    def row_md(r: dict) -> str:
        s2w, age = r["sample_to_write_s"], r["watcher_age_ms"]
        loads = r["load_average_1min"]
        load = (", ".join(f"{a:.1f}" for a, _ in loads) if isinstance(loads[0], list)
                else f"{loads[0]:.1f}")
        speed = "" if r["speed"] == 1.0 else f" at {r['speed']:g}x"
        return (f"| {r['robots']}{speed} | {_pct(r['gateway_core_share'])} | "
                f"{100 * r['per_robot_core_share']:.2f} % | {_pct(r['fit_worker_core_share'])} | "
                f"{_pct(r['mocks_core_share'])} | {100 * r['processed_min_share']:.1f} % | "
                f"{r['lost_total']:.0f} | {_ms(s2w['p50'])} / {_ms(s2w['p99'])} / "
                f"{_ms(s2w['p999'])} / {_ms(s2w['max'])} | "
                f"{_fmt(age['p50'])} / {_fmt(age['p99'])} / {_fmt(age['p999'])} / "
                f"{_fmt(age['max'])} | {_changes(r)} | "
                f"{sum(r['warnings'][k] for k in ('write_late', 'slow_step'))} | {load} |"
                + (f" {_pct(r.get('loop_on_cpu_share'))} / "
                   f"{_pct(r.get('loop_runqueue_wait_share'))} |" if with_sched else ""))

    rows = [*result["scaling"], *result["breaking"]]
    with_sched = any("loop_runqueue_wait_share" in r for r in rows)
    header = ("| robots | gateway CPU (one core) | per robot | fit worker | all mocks | "
              "processed (worst robot) | lost | sample-to-write p50 / p99 / p99.9 / max, "
              "histogram bucket bound (ms) | verdict age at the PLC p50 / p99 / p99.9 / max, "
              "watcher (ms) | verdict changes, count: p50 / p99 / max of written_after_ms (ms) | "
              "late-write warnings | "
              "load average |" + (" loop thread: on a CPU / waiting for one |" if with_sched
                                   else "")
              + "\n| ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | --- | ---: "
              "| --- |"
              + (" --- |" if with_sched else ""))
    scaling = "\n".join(row_md(r) for r in result["scaling"])
    breaking = "\n".join(row_md(r) for r in result["breaking"])
    runs = result["scaling"][0].get("runs", 1)
    by_n = {r["robots"]: r for r in result["scaling"]}
    sixteen = by_n.get(16)
    verdict = ""
    if sixteen is not None:
        verdict = (f"At 16 robots: {100 * sixteen['per_robot_core_share']:.2f} % of one core per "
                   f"robot (target at most 5 %), {sixteen['lost_total']:.0f} samples lost over "
                   f"{runs} runs; verdict changes (count: p50 / p99 / max ms) "
                   f"{_changes(sixteen)} (target p99 <= 75 ms).")
    return f"""## Fleet: one gateway process, N robots at 100 Hz (`bench_fleet`)

One `cdpr-gateway run` with N `[[robots]]`, each a `cdpr-plc-mock serve --scenario
gust-cycles --hours 0.04 --loop --no-program` on its own loopback address, at 1x
(100 samples/s each). Measured over {result['scaling'][0]['window_s']:.0f} s once
every robot is MONITORING; medians of {runs} runs interleaved across N (load
averages listed per run). CPU is `/proc/<pid>/stat` utime + stime over wall time.
Latency: the gateway's own histograms (the upper bound of the bucket holding the
quantile) and an independent pyads watcher on {result['scaling'][-1]['watcher_robots']}
robots (1 at N = 1): at each new heartbeat, `(nSampleCount - 1 - nEvaluatedSeq) x 10 ms` (an upper
bound, quantised to 10 ms). Method: docs/FLEET.md and the module docstring.
Machine: {result.get('machine', '?')}, {result.get('measured_on', '?')}; `uptime` at the end:
`{result.get('uptime', '?')}`.

{header}
{scaling}

{verdict}

{_switching_md(result.get("switching"), result.get("switching_more", []))}

Breaking point search (one run each; past 30 loopback addresses every mock and the
gateway run at 2x, so one robot loads the gateway like two):

{header}
{breaking}

Reproduce: `.venv/bin/python -m benchmarks fleet` (`CDPR_BENCH_FLEET_RUNS`,
`CDPR_BENCH_FLEET_WINDOW_S` to change {RUNS} runs of {WINDOW_S:.0f} s).
"""


def _switching_md(row: dict | None, more: list[dict]) -> str:
    """The switching-verdict runs (``switching_latency``), one sentence each."""
    if row is None:
        return "Verdict changes under load: not measured."
    runs = "; ".join(
        f"{_changes(r)} ms, gateway {_pct(r['gateway_core_share'])} of one core, "
        f"{r['lost_total']:.0f} lost, load average {r['load_average_1min'][0]:.0f}-"
        f"{r['load_average_1min'][1]:.0f}" for r in (row, *more))
    return (f"**Verdict changes at {row['robots']} robots, every robot's verdict flipping "
            f"every second** (the torques of `bench_runtime`, method `no-update`, looped; "
            f"{row['window_s']:.0f} s runs), count: p50 / p99 / max of `written_after_ms` "
            f"(target p99 <= 75 ms): {runs}.")


def _changes(row: dict) -> str:
    """Verdict changes: count and p50 / p99 / max of written_after_ms (pooled over runs)."""
    values = sorted(row.get("verdict_change_ms") or [])
    if not values:
        return "0"
    p99 = values[min(len(values) - 1, int(0.99 * len(values)))]
    return f"{len(values)}: {statistics.median(values):.0f} / {p99:.0f} / {values[-1]:.0f}"


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


if __name__ == "__main__":
    import json

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 4
    print(json.dumps(measure(n, window_s=float(sys.argv[2]) if len(sys.argv) > 2 else 15.0),
                     indent=1))
