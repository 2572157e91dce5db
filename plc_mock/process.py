"""Start ``cdpr-plc-mock serve`` as a subprocess and wait until it serves.

For tests, benchmarks and demos: ``start_mock`` runs the mock with the
current interpreter (``python -m plc_mock serve ...``), reads its stdout
until the ``READY`` line and returns a ``MockProcess`` that knows the
addresses it printed. As a context manager it stops the mock on exit
(SIGTERM, then SIGKILL after a grace period) and keeps its output.

    with start_mock(["--recording", "rec.csv", "--ip", "127.0.0.23"]) as mock:
        plc = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)

The READY line (one line on stdout, keys in this order, opcua only when
served):

    READY ads=127.0.0.23:48898 ams=127.0.0.23.1.1:851 opcua=opc.tcp://127.0.0.23:4841 ns=2
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import TracebackType

__all__ = ["MockProcess", "MockStartError", "ReadyInfo", "parse_ready", "start_mock"]


class MockStartError(RuntimeError):
    """The mock exited or did not print READY in time; the message holds its output."""


@dataclass(frozen=True)
class ReadyInfo:
    """The addresses a serving mock announced."""

    ip: str
    ads_port: int
    ams_net_id: str
    ams_port: int
    opcua_endpoint: str | None = None
    opcua_namespace_index: int | None = None


def parse_ready(line: str) -> ReadyInfo:
    """Parse a READY line (see the module docstring); raises ValueError if it is not one."""
    words = line.split()
    if not words or words[0] != "READY":
        raise ValueError(f"not a READY line: {line!r}")
    fields = dict(word.split("=", 1) for word in words[1:])
    ip, ads_port = fields["ads"].rsplit(":", 1)
    ams_net_id, ams_port = fields["ams"].rsplit(":", 1)
    return ReadyInfo(ip=ip, ads_port=int(ads_port), ams_net_id=ams_net_id,
                     ams_port=int(ams_port), opcua_endpoint=fields.get("opcua"),
                     opcua_namespace_index=int(fields["ns"]) if "ns" in fields else None)


@dataclass
class MockProcess:
    """A running mock. ``stdout_lines``/``stderr_lines`` grow while it runs."""

    process: subprocess.Popen
    ready: ReadyInfo
    stdout_lines: list[str] = field(default_factory=list)
    stderr_lines: list[str] = field(default_factory=list)
    pumps: tuple[threading.Thread, ...] = ()

    def _drain(self) -> None:
        # After exit, let the readers take the last lines (the SUMMARY).
        for pump in self.pumps:
            pump.join(5)

    @property
    def ip(self) -> str:
        return self.ready.ip

    @property
    def ams_net_id(self) -> str:
        return self.ready.ams_net_id

    @property
    def ams_port(self) -> int:
        return self.ready.ams_port

    @property
    def opcua_endpoint(self) -> str | None:
        return self.ready.opcua_endpoint

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL; returns the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout_s)
        self._drain()
        return self.process.returncode

    def wait(self, timeout_s: float) -> int:
        """Wait for the mock to exit by itself (raises subprocess.TimeoutExpired)."""
        code = self.process.wait(timeout_s)
        self._drain()
        return code

    def output(self) -> str:
        return "".join(self.stdout_lines) + "".join(self.stderr_lines)

    def __enter__(self) -> MockProcess:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


def _pump(stream, lines: list[str], ready: threading.Event | None = None) -> None:
    for line in stream:
        lines.append(line)
        if ready is not None and line.startswith("READY"):
            ready.set()
    if ready is not None:
        ready.set()  # EOF: the mock exited; start_mock reports it


def start_mock(args: Sequence[str], timeout_s: float = 30.0,
               env: dict[str, str] | None = None) -> MockProcess:
    """Run ``cdpr-plc-mock serve *args`` and return once it prints READY.

    Raises ``MockStartError`` (with the mock's output) if it exits first or
    ``timeout_s`` passes.
    """
    command = [sys.executable, "-m", "plc_mock", "serve", *args]
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
        env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
    stdout_lines: list[str] = []
    stderr_lines: list[str] = []
    ready = threading.Event()
    pumps = (threading.Thread(target=_pump, args=(process.stdout, stdout_lines, ready),
                              daemon=True),
             threading.Thread(target=_pump, args=(process.stderr, stderr_lines), daemon=True))
    for pump in pumps:
        pump.start()
    ready.wait(timeout_s)
    ready_lines = [line for line in stdout_lines if line.startswith("READY")]
    if not ready_lines:
        if process.poll() is None:
            process.kill()
        process.wait(5)
        for pump in pumps:
            pump.join(5)
        raise MockStartError(
            f"cdpr-plc-mock serve {' '.join(args)} did not become ready"
            f" (exit code {process.returncode}):\n" + "".join(stdout_lines + stderr_lines))
    return MockProcess(process, parse_ready(ready_lines[0]), stdout_lines, stderr_lines, pumps)
