"""``cdpr-gateway run`` in a subprocess, and the configs the tests and benchmarks give it.

- :class:`GatewayProcess`: the one way a test or benchmark starts the gateway; its log
  (stderr and stdout, line by line) is collected in memory;
- :func:`write_gateway_config`: one robot ``cdpr1`` on loopback;
- :func:`opcua_endpoint_of`, :func:`metrics_url_of`: read back from such a config.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from tools.addresses import free_port

__all__ = ["GATEWAY_MAIN", "GatewayProcess", "metrics_url_of", "opcua_endpoint_of",
           "write_gateway_config"]

#: The Python that runs the gateway's CLI in this interpreter's environment.
GATEWAY_MAIN = "from gateway.cli import main; main()"


class GatewayProcess:
    """``cdpr-gateway run ARGS`` in a subprocess; stderr (the log) and stdout collected.

    ``command`` replaces the program before ``run`` (default: this interpreter running
    :data:`GATEWAY_MAIN`), e.g. another tree's CLI. ``log_path``: every line also goes
    to that file (kept for a look after a benchmark). A context manager: leaving it
    terminates the process.
    """

    def __init__(self, *args: str, env: dict[str, str] | None = None,
                 command: Sequence[str] = (sys.executable, "-c", GATEWAY_MAIN),
                 log_path: Path | None = None) -> None:
        self._log_file = log_path.open("w", encoding="utf-8") if log_path else None
        self.process = subprocess.Popen(
            [*command, "run", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.pid = self.process.pid
        self.lines: list[str] = []
        self.line_times: list[float] = []
        self._changed = threading.Condition()
        self._pumps = [threading.Thread(target=self._pump, args=(s,), daemon=True)
                       for s in (self.process.stderr, self.process.stdout)]
        for pump in self._pumps:
            pump.start()

    def _pump(self, stream) -> None:
        for line in stream:
            with self._changed:
                self.lines.append(line.rstrip("\n"))
                self.line_times.append(time.monotonic())
                if self._log_file is not None and not self._log_file.closed:
                    self._log_file.write(line)
                    self._log_file.flush()
                self._changed.notify_all()

    @property
    def log(self) -> str:
        return "\n".join(self.lines)

    def lines_matching(self, pattern: str, after: int = 0) -> list[str]:
        regex = re.compile(pattern)
        return [line for line in self.lines[after:] if regex.search(line)]

    def wait_for_line(self, pattern: str, timeout_s: float, after: int = 0) -> str:
        """The first log line (from index ``after``) matching ``pattern``; AssertionError
        with the log's tail when none came within ``timeout_s`` or the process ended."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                for line in self.lines[after:]:
                    if regex.search(line):
                        return line
                left = deadline - time.monotonic()
                exited = self.process.poll() is not None and not any(
                    p.is_alive() for p in self._pumps)
                if left <= 0 or exited:
                    raise AssertionError(f"no log line matching {pattern!r} within {timeout_s} s"
                                         f" (exit code {self.process.poll()}); log:\n"
                                         + "\n".join(self.lines[-80:]))
                self._changed.wait(min(left, 0.2))

    def signal(self, signum: int) -> None:
        os.kill(self.pid, signum)

    def terminate(self, timeout_s: float = 20.0) -> int:
        """SIGTERM (the gateway writes a last not-safe verdict), SIGKILL after ``timeout_s``;
        the exit code."""
        if self.process.poll() is None:
            try:
                os.kill(self.pid, signal.SIGCONT)  # a stopped process cannot handle SIGTERM
            except ProcessLookupError:
                pass
            self.process.send_signal(signal.SIGTERM)
        try:
            code = self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait(5)
        for pump in self._pumps:
            pump.join(5)
        if self._log_file is not None:
            with self._changed:
                self._log_file.close()
        return code

    def __enter__(self) -> GatewayProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.terminate()


def write_gateway_config(folder: Path, *, plc_ip: str, opcua_ip: str,
                         ams_net_id: str | None = None, opcua_port: int | None = None,
                         metrics_port: int | None = None, metrics: bool = True,
                         calibration_s: float | None = 4.0, detector_extra: str = "",
                         models: Path | None = None, extra_robot: str = "",
                         extra: str = "") -> Path:
    """``folder/gateway.toml``: one robot ``cdpr1`` on the PLC at ``plc_ip`` (its ADS port
    48898; ``ams_net_id`` default: ``plc_ip.1.1``); OPC-UA None, read-only, on
    ``opcua_ip``; metrics there too (``metrics=False``: none). Ports not given are asked
    from the OS. ``calibration_s=None`` leaves the default; ``detector_extra`` goes into
    ``[detector]``, ``extra_robot`` into ``[[robots]]``, ``extra`` at the end."""
    path = folder / "gateway.toml"
    calibration = "" if calibration_s is None else f"calibration_s = {calibration_s}"
    ams = "" if ams_net_id is None else f'ams_net_id = "{ams_net_id}"'
    metrics_table = (f'host = "{opcua_ip}"\nport = {metrics_port or free_port(opcua_ip)}'
                     if metrics else "enabled = false")
    path.write_text(f"""
[opcua]
endpoint = "opc.tcp://{opcua_ip}:{opcua_port or free_port(opcua_ip)}/cdpr-gateway"
allow_insecure_read = true
security_policies = []

[detector]
{calibration}
{detector_extra}

[[robots]]
name = "cdpr1"
ip = "{plc_ip}"
{ams}
{extra_robot}

[metrics]
{metrics_table}

[models]
directory = "{models or folder / 'models'}"
{extra}
""", encoding="utf-8")
    return path


def opcua_endpoint_of(config: Path) -> str:
    return re.search(r'endpoint = "([^"]+)"', config.read_text()).group(1)


def metrics_url_of(config: Path) -> str:
    text = config.read_text()
    host = re.search(r'\[metrics\]\s*host = "([^"]+)"', text).group(1)
    port = re.search(r'\[metrics\]\s*host = "[^"]+"\s*port = (\d+)', text).group(1)
    return f"http://{host}:{port}/metrics"
