"""A fleet: N mock PLCs (``cdpr-plc-mock serve``) and ONE ``cdpr-gateway run`` over all.

:class:`Fleet` starts and stops them (a context manager); :func:`scrape` reads the
gateway's Prometheus endpoint into :class:`Metrics`. Shared by
``tests/gateway/test_fleet.py`` and ``benchmarks/bench_fleet.py``.
"""

from __future__ import annotations

import time
import urllib.request
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from tools.addresses import free_port
from tools.gateway_process import GatewayProcess
from tools.plc_watcher import MONITORING
from tools.process_usage import child_pids

__all__ = ["Fleet", "FleetStartError", "Metrics", "fleet_config", "robot_name", "scrape"]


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
