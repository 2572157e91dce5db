"""Processes and observers for the fault-matrix and soak tests (tests/reliability, benchmarks).

- :func:`calm_recording`: a calm recording from the simulator (``cdpr-plc-mock simulate``),
  optionally with rows replaced (bad torques);
- :func:`write_gateway_config`: a gateway config for one robot on loopback;
- :class:`GatewayProcess`: ``cdpr-gateway run`` in a subprocess, its log collected;
- :class:`PlcWatcher`: an independent pyads client (docs/INTERFACES.md section 3 byte
  layout only) that samples what reaches the PLC every few ms in a thread;
- :func:`read_flags`: the gateway's OPC-UA flags (None endpoint, read-only);
- :func:`rss_kib`: resident memory of a process.

Nothing here imports ``gateway.plc`` or ``gateway.runtime``: the observers
see only what a PLC or an HMI would see.
"""

from __future__ import annotations

import asyncio
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pyads

__all__ = ["GATEWAY_STATUS", "FlagPoller", "GatewayProcess", "PlcView", "PlcWatcher",
           "lag_samples",
           "calm_recording", "free_port", "press_reset", "proceed_after_reset", "read_flags",
           "rss_kib", "wait_until", "write_gateway_config"]

GATEWAY_STATUS = struct.Struct("<IIBBhf")  # ST_GatewayStatus (pack_mode 1, 16 bytes)
OFFLINE, CALIBRATING, MONITORING, UPDATING, FAULT = range(5)


def free_port(ip: str) -> int:
    with socket.socket() as probe:
        probe.bind((ip, 0))
        return probe.getsockname()[1]


def wait_until(condition: Callable[[], object], timeout_s: float, what: str,
               poll_s: float = 0.01):
    """``condition()``'s first truthy value; AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


def calm_recording(folder: Path, seconds: float, *, seed: int = 3,
                   replace_rows: dict[int, tuple[float, float, float, float]] | None = None
                   ) -> Path:
    """A calm recording of ``seconds``; ``replace_rows`` {row: torques} overwrites some rows."""
    path = folder / f"calm-{seed}-{int(seconds)}.csv"
    subprocess.run([sys.executable, "-m", "plc_mock", "simulate", "--scenario", "calm",
                    "--hours", str(seconds / 3600), "--seed", str(seed), "--out", str(path)],
                   check=True, capture_output=True, timeout=120)
    if replace_rows:
        # Edit the text itself: the writer refuses values it cannot print exactly (1e39).
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
        for index, line in enumerate(lines):
            match = re.match(r"#(\d+),", line)
            if match and int(match[1]) in replace_rows:
                values = ", ".join(repr(float(v)) for v in replace_rows[int(match[1])])
                lines[index] = re.sub(r"Data: \([^)]*\)", f"Data: ({values})", line)
        path = folder / f"bad-{seed}-{int(seconds)}.csv"
        path.write_text("".join(lines), encoding="utf-8")
    return path


def write_gateway_config(folder: Path, *, plc_ip: str, ams_net_id: str, opcua_ip: str,
                         models: Path | None = None, calibration_s: float = 4.0,
                         extra_robot: str = "", extra: str = "") -> Path:
    """One robot ``cdpr1`` on the PLC at ``plc_ip`` (its ADS port 48898); OPC-UA None,
    read-only, on ``opcua_ip``; metrics on ``opcua_ip`` too."""
    path = folder / "gateway.toml"
    models = models or folder / "models"
    path.write_text(f"""
[opcua]
endpoint = "opc.tcp://{opcua_ip}:{free_port(opcua_ip)}/cdpr-gateway"
allow_insecure_read = true
security_policies = []

[detector]
calibration_s = {calibration_s}

[[robots]]
name = "cdpr1"
ip = "{plc_ip}"
ams_net_id = "{ams_net_id}"
{extra_robot}

[metrics]
host = "{opcua_ip}"
port = {free_port(opcua_ip)}

[models]
directory = "{models}"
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


class GatewayProcess:
    """``cdpr-gateway run ARGS`` in a subprocess; stderr (the log) and stdout collected."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-c", "from gateway.cli import main; main()", "run", *args],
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
                self._changed.notify_all()

    @property
    def log(self) -> str:
        return "\n".join(self.lines)

    def lines_matching(self, pattern: str, after: int = 0) -> list[str]:
        regex = re.compile(pattern)
        return [line for line in self.lines[after:] if regex.search(line)]

    def wait_for_line(self, pattern: str, timeout_s: float, after: int = 0) -> str:
        """The first log line (from index ``after``) matching ``pattern``."""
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
        return code

    def __enter__(self) -> GatewayProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.terminate()


def lag_samples(view: PlcView) -> int:
    """``nSampleCount - nEvaluatedSeq`` as a signed number: the two are read one after the
    other, so a write in between can make the verdict look newer than the count (< 0)."""
    return (view.sample_count - view.evaluated_seq + 2**31) % 2**32 - 2**31


@dataclass(frozen=True)
class PlcView:
    """What the PLC held at one moment, read by the independent client."""

    wall_s: float
    sample_count: int
    heartbeat: int
    evaluated_seq: int
    anomaly: bool
    safe: bool
    state: int
    relative_distance: float
    may_proceed: bool
    reason: int


class PlcWatcher:
    """Reads count, stGateway, bMayProceed and eGateReason every ``period_s`` in a thread
    (one ADS sum-free read each: four plain reads; the mock serves many clients).
    Read errors (PLC down) are recorded as gaps, never raised."""

    def __init__(self, ams_net_id: str, ip: str, period_s: float = 0.005) -> None:
        self.ams_net_id, self.ip, self.period_s = ams_net_id, ip, period_s
        self.views: list[PlcView] = []
        self.errors = 0
        self.error_times: list[float] = []  # when this client's own reads failed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="plc-watcher")
        self._plc: pyads.Connection | None = None

    def _connect(self) -> pyads.Connection:
        plc = pyads.Connection(self.ams_net_id, 851, self.ip)
        plc.open()
        plc.set_timeout(1000)
        return plc

    def look(self, plc: pyads.Connection) -> PlcView:
        count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
        raw = bytes(plc.read_by_name("GVL_CDPR.stGateway", pyads.PLCTYPE_BYTE * 16))
        may = plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL)
        reason = plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT)
        hb, seq, anomaly, safe, state, distance = GATEWAY_STATUS.unpack(raw)
        return PlcView(time.monotonic(), count, hb, seq, bool(anomaly), bool(safe), state,
                       distance, bool(may), reason)

    def _run(self) -> None:
        plc = None
        while not self._stop.is_set():
            try:
                if plc is None:
                    plc = self._connect()
                self.views.append(self.look(plc))
            except (pyads.ADSError, OSError, RuntimeError):
                self.errors += 1
                self.error_times.append(time.monotonic())
                if plc is not None:
                    try:
                        plc.close()
                    except (pyads.ADSError, OSError, RuntimeError):
                        pass
                plc = None
                self._stop.wait(0.05)
                continue
            self._stop.wait(self.period_s)
        if plc is not None:
            try:
                plc.close()
            except (pyads.ADSError, OSError, RuntimeError):
                pass

    def start(self) -> PlcWatcher:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def __enter__(self) -> PlcWatcher:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def latest(self) -> PlcView | None:
        return self.views[-1] if self.views else None

    def since(self, wall_s: float) -> list[PlcView]:
        return [v for v in list(self.views) if v.wall_s >= wall_s]

    def wait_for(self, predicate: Callable[[PlcView], bool], timeout_s: float, what: str,
                 after_s: float = 0.0) -> PlcView:
        """The first view (at or after ``after_s``) for which ``predicate`` holds."""
        checked = 0
        deadline = time.monotonic() + timeout_s
        while True:
            views = self.views
            for view in views[checked:]:
                if view.wall_s >= after_s and predicate(view):
                    return view
            checked = len(views)
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what};"
                                     f" last view: {self.latest()}")
            time.sleep(0.005)


def press_reset(ams_net_id: str, ip: str) -> None:
    """The operator's reset button (GVL_IO.bReset rising edge), as an HMI would press it."""
    plc = pyads.Connection(ams_net_id, 851, ip)
    plc.open()
    try:
        plc.write_by_name("GVL_IO.bReset", True, pyads.PLCTYPE_BOOL)
        time.sleep(0.05)
        plc.write_by_name("GVL_IO.bReset", False, pyads.PLCTYPE_BOOL)
    finally:
        plc.close()


def proceed_after_reset(plc: PlcWatcher, ams_net_id: str, ip: str, timeout_s: float) -> PlcView:
    """Wait for a safe verdict, press reset if a fault latched (start-up stalls on a loaded
    machine can trip the 300 ms heartbeat), and wait for bMayProceed."""
    deadline = time.monotonic() + timeout_s
    plc.wait_for(lambda v: v.safe, timeout_s, "a safe verdict")
    while True:
        view = plc.latest()
        if view.may_proceed:
            return view
        if view.reason >= 10:
            press_reset(ams_net_id, ip)
        assert time.monotonic() < deadline, f"no bMayProceed: {view}"
        time.sleep(0.3)


def read_flags(endpoint: str, names: tuple[str, ...] = ("SafeToProceed", "State", "Heartbeat",
                                                        "SamplesLost", "SamplesProcessed"),
               timeout_s: float = 5.0) -> dict:
    """One read of the gateway's OPC-UA flags of robot cdpr1 (None endpoint, anonymous)."""
    from asyncua import Client

    async def read() -> dict:
        async with Client(endpoint, timeout=timeout_s) as client:
            ns = await client.get_namespace_index("urn:cdpr-gateway")
            nodes = [client.get_node(f"ns={ns};s=CDPR.cdpr1.Detector.{n}") for n in names]
            return dict(zip(names, await client.read_values(nodes), strict=True))

    return asyncio.run(read())


class FlagPoller:
    """Reads the OPC-UA flags every ``period_s`` in a thread, on one session."""

    def __init__(self, endpoint: str, period_s: float = 0.02) -> None:
        self.endpoint, self.period_s = endpoint, period_s
        self.samples: list[tuple[float, dict]] = []
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)

    async def _run(self) -> None:
        from asyncua import Client

        names = ("SafeToProceed", "State", "Heartbeat", "SamplesLost", "SamplesProcessed")
        while not self._stop.is_set():
            try:
                async with Client(self.endpoint, timeout=2) as client:
                    ns = await client.get_namespace_index("urn:cdpr-gateway")
                    nodes = [client.get_node(f"ns={ns};s=CDPR.cdpr1.Detector.{n}")
                             for n in names]
                    while not self._stop.is_set():
                        values = await client.read_values(nodes)
                        self.samples.append((time.monotonic(),
                                             dict(zip(names, values, strict=True))))
                        await asyncio.sleep(self.period_s)
            except Exception:  # gateway not up yet, or gone: retry
                self.errors += 1
                await asyncio.sleep(0.2)

    def start(self) -> FlagPoller:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def __enter__(self) -> FlagPoller:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait_for(self, predicate: Callable[[dict], bool], timeout_s: float, what: str,
                 after_s: float = 0.0) -> tuple[float, dict]:
        deadline = time.monotonic() + timeout_s
        checked = 0
        while True:
            samples = self.samples
            for wall_s, flags in samples[checked:]:
                if wall_s >= after_s and predicate(flags):
                    return wall_s, flags
            checked = len(samples)
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                     f"last: {self.samples[-1] if self.samples else None}")
            time.sleep(0.005)


def rss_kib(pid: int) -> int:
    """Resident set size of ``pid`` in KiB (from /proc)."""
    with open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise ProcessLookupError(pid)
