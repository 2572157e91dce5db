"""A fleet: N mock PLCs (``cdpr-plc-mock serve``) and ONE ``cdpr-gateway run`` over all.

:class:`Fleet` starts and stops them (a context manager); :func:`scrape` reads the
gateway's Prometheus endpoint into :class:`Metrics`. Shared by
``tests/gateway/test_fleet.py`` and ``benchmarks/bench_fleet.py``.
"""

from __future__ import annotations

import os
import statistics
import threading
import time
import urllib.request
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from tools import REPO
from tools.addresses import free_port
from tools.gateway_log import verdict_change_ms
from tools.gateway_process import GatewayProcess
from tools.plc_watcher import MONITORING, read_gateway_status
from tools.process_usage import child_pids, cpu_s

__all__ = ["Fleet", "FleetStartError", "Metrics", "Watcher", "bucket_quantile", "fleet_config",
           "histogram_delta", "measure", "robot_name", "scrape", "verdict_changes_text"]


class FleetStartError(RuntimeError):
    """A mock or the gateway did not come up; the message holds what it said."""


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
    #: the command that runs the gateway (default: :class:`GatewayProcess`'s)
    gateway_argv: tuple[str, ...] = ()
    mocks: list = field(default_factory=list)
    gateway: GatewayProcess | None = None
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
        command = {"command": self.gateway_argv} if self.gateway_argv else {}
        self.gateway = GatewayProcess("--config", str(config), "--speed", str(self.speed),
                                      log_path=self.log_path, **command)

    def log(self) -> str:
        return self.gateway.log if self.gateway is not None else ""

    def scrape(self) -> Metrics:
        return scrape(self.metrics_url)

    def wait_until(self, condition: Callable[[Metrics], bool], timeout_s: float,
                   what: str) -> Metrics:
        """Scrape every 0.5 s until ``condition(metrics)``; FleetStartError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        last: Metrics | None = None
        while time.monotonic() < deadline:
            if self.gateway is not None and self.gateway.process.poll() is not None:
                raise FleetStartError(f"gateway exited ({self.gateway.process.returncode}):\n"
                                      f"{self.log()}")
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
        return self.gateway.terminate(30) if self.gateway is not None else None


#: Where measured fleets keep their files (models are kept between runs: later runs reload them).
WORK_DIR = REPO / "build" / "bench-fleet"
GATEWAY_IP = "127.0.0.200"
MOCK_IPS = tuple(f"127.0.0.{x}" for x in range(201, 231))
SAMPLE_PERIOD_S = 0.01


# ----------------------------------------------------------------------------- /proc

def loop_thread_schedstat_s(pid: int) -> tuple[float, float]:
    """(seconds on a CPU, seconds runnable but waiting for one) of the main thread of
    ``pid`` (the asyncio loop's), from ``/proc/<pid>/task/<pid>/schedstat``."""
    on_cpu_ns, waiting_ns, _ = Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()
    return int(on_cpu_ns) / 1e9, int(waiting_ns) / 1e9


# --------------------------------------------------------------------------- metrics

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
                    heartbeat, evaluated_seq = read_gateway_status(plc)[:2]
                    count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
                    if heartbeat and heartbeat != last.get(ip):
                        if ip in last:  # the first one seen may have been written long ago
                            self.lags_samples.append((count - 1 - evaluated_seq) % 2**32)
                        last[ip] = heartbeat
                        self.heartbeats_seen[ip] = self.heartbeats_seen.get(ip, 0) + 1
        finally:
            for _, plc in plcs:
                plc.close()


# ------------------------------------------------------------------------- measuring

def _count_warnings(log: str, since_line: int) -> dict[str, int]:
    lines = log.splitlines()[since_line:]
    return {event: sum(f"event={event} " in line for line in lines)
            for event in ("write_late", "slow_step", "stale_verdict", "gap", "link_down")}


def measure(n_robots: int, *, window_s: float = 20.0, speed: float = 1.0,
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
        cpu0 = cpu_s(fleet.gateway.pid)
        sched0 = loop_thread_schedstat_s(fleet.gateway.pid)
        fit0 = sum(cpu_s(p) for p in pids)
        mocks0 = sum(cpu_s(p) for p in mock_pids)
        with Watcher(targets) as watcher:
            time.sleep(window_s)
        after = fleet.scrape()
        wall_s = time.monotonic() - t0
        gateway_cpu_s = cpu_s(fleet.gateway.pid) - cpu0
        sched1 = loop_thread_schedstat_s(fleet.gateway.pid)
        fit_s = sum(cpu_s(p) for p in pids) - fit0
        mocks_s = sum(cpu_s(p) for p in mock_pids) - mocks0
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
        "gateway_core_share": gateway_cpu_s / wall_s,
        "per_robot_core_share": gateway_cpu_s / wall_s / n_robots / speed,
        "fit_worker_core_share": fit_s / wall_s,
        "loop_on_cpu_share": (sched1[0] - sched0[0]) / wall_s,
        "loop_runqueue_wait_share": (sched1[1] - sched0[1]) / wall_s,
        "mocks_core_share": mocks_s / wall_s,
        "processed_min_share": min(processed.values()) / expected,
        "processed_total": sum(processed.values()),
        "lost_total": sum(lost.values()),
        "model_updates": sum(after.counter("cdpr_model_updates", r)
                             - before.counter("cdpr_model_updates", r) for r in fleet.robots),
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


def verdict_changes_text(row: dict) -> str:
    """Verdict changes: count and p50 / p99 / max of written_after_ms (pooled over runs)."""
    values = sorted(row.get("verdict_change_ms") or [])
    if not values:
        return "0"
    p99 = values[min(len(values) - 1, int(0.99 * len(values)))]
    return f"{len(values)}: {statistics.median(values):.0f} / {p99:.0f} / {values[-1]:.0f}"
