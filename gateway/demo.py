"""``cdpr-gateway demo``: the whole loop on one machine, in about a minute (``make demo``).

Three processes, as in a plant:

1. ``cdpr-plc-mock simulate`` writes a gust scenario (``gust-cycles`` over
   3 minutes: two gusts) and its true anomaly intervals (the ``.log``);
2. ``cdpr-gateway run --config demo.toml --speed X`` is the gateway, on a copy of
   ``config/demo.toml`` in the demo's folder that keeps the models there too;
3. ``cdpr-plc-mock serve --recording ... --speed X`` is the mock CX5130
   running the project's Structured Text program (FB_AnomalyGate holds the
   toolpath at its stop unless the gateway's verdict is safe).

The mock runs X times faster than real time; ``--speed X`` divides the
gateway's poll and write intervals by X, so in PLC time it still polls every
50 ms and writes every 100 ms (the gate's heartbeat timeout is 300 ms of PLC
time). This command is a fourth, independent observer: it reads GVL_CDPR
over ADS (pyads, docs/INTERFACES.md section 3 layouts) and prints a live timeline
of what the PLC sees, then scores the anomaly flags *as they reached the PLC*
against the true intervals (gateway.scoring, the paper's protocol) and
writes a plot. The demo never imports ``plc_mock``: it runs its command line.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import click

from gateway.errors import GatewayError

if TYPE_CHECKING:  # numpy is imported where it is used, so --help stays fast
    import numpy as np

DEMO_SCENARIO = "gust-cycles"
DEMO_HOURS = 0.05  # 180 s of PLC time: calibration, two gusts of ~28 s, calm after each
DEMO_SEED = 7
#: 180 s of PLC time in 60 s. The gate's 300 ms heartbeat timeout is then 100 ms of
#: wall time, which a busy 2-core machine still meets; at 6x and more it may not.
DEMO_SPEED = 3.0
_MODELS_DIRECTORY = re.compile(r'^directory = ".*"$', re.MULTILINE)  # demo.toml's [models]
_STOP_BEFORE_END_S = 8.0  # PLC seconds before the recording ends: stop the gateway then
_LOOK_EVERY_S = 0.03  # wall time between two looks at the PLC
_STATES = ("OFFLINE", "CALIBRATING", "MONITORING", "UPDATING", "FAULT")
_REASONS = {0: "NONE", 1: "NOT_AT_STOP", 2: "GATEWAY_OFFLINE", 3: "GATEWAY_NOT_READY",
            4: "ANOMALY", 5: "WAIT_SAFE_TIME", 10: "HEARTBEAT_LOST", 11: "STALE_VERDICT",
            12: "GATEWAY_FAULT", 13: "MAX_HOLD"}


class DemoError(GatewayError, click.ClickException):
    """The demo could not run; the message says which part failed and why."""


def _shipped_demo_config() -> Path:
    """``config/demo.toml``: in a wheel ``gateway/demo_config/demo.toml`` (pyproject.toml
    maps it there), in a source checkout, editable install or not, the repo's file."""
    installed = resources.files("gateway") / "demo_config" / "demo.toml"
    if installed.is_file():
        return Path(str(installed))
    return Path(__file__).resolve().parents[1] / "config" / "demo.toml"


def _write_demo_config(work: Path) -> Path:
    """The shipped demo config, copied into ``work`` with its models kept in
    ``work/models``: not beside the shipped file, which may sit in a read-only install."""
    shipped = _shipped_demo_config()
    text, count = _MODELS_DIRECTORY.subn('directory = "models"', shipped.read_text("utf-8"))
    if count != 1:
        raise DemoError(f"{shipped}: models.directory: expected one 'directory = ...' line, "
                        f"found {count}")
    path = work / "demo.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _mock_command() -> list[str]:
    exe = shutil.which("cdpr-plc-mock", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "plc_mock"]


def _gateway_command() -> list[str]:
    exe = shutil.which("cdpr-gateway", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-c", "from gateway.cli import main; main()"]


@dataclass(frozen=True)
class _View:
    """One look at the PLC."""

    plc_s: float
    at_stop: bool
    stop_id: int
    may_proceed: bool
    reason: int
    heartbeat: int
    evaluated_seq: int
    anomaly: bool
    safe: bool
    state: int
    relative_distance: float


def _look(plc) -> _View:
    import pyads

    from gateway.plc import layout

    status = layout.decode_gateway_status(bytes(plc.read_by_name(
        layout.GATEWAY_STATUS, pyads.PLCTYPE_BYTE * layout.GATEWAY_STATUS_SIZE)))
    count = plc.read_by_name(layout.SAMPLE_COUNT, pyads.PLCTYPE_UDINT)
    return _View(
        plc_s=count / 100.0,
        at_stop=plc.read_by_name(layout.AT_STOP, pyads.PLCTYPE_BOOL),
        stop_id=plc.read_by_name(layout.STOP_ID, pyads.PLCTYPE_UINT),
        # the gate's own outputs: not part of the gateway's contract, read for the timeline
        may_proceed=plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL),
        reason=plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT),
        heartbeat=status.heartbeat, evaluated_seq=status.evaluated_seq, anomaly=status.anomaly,
        safe=status.safe_to_proceed, state=status.state,
        relative_distance=status.relative_distance)


class _Timeline:
    """Prints a line whenever something the operator cares about changes.

    Verdict flips shorter than ``settle_s`` of PLC time (the moving average
    hovering at the threshold) are counted, not printed one by one.
    """

    def __init__(self, labels: list[tuple[float, float]], settle_s: float = 1.0) -> None:
        self.labels = labels
        self.settle_s = settle_s
        self._label_events = sorted(
            [(a, f"FAN ON   true anomaly {i + 1} starts (the demo knows; the gateway does not)")
             for i, (a, _) in enumerate(labels)]
            + [(b, f"FAN OFF  true anomaly {i + 1} ends") for i, (_, b) in enumerate(labels)])
        self._last: _View | None = None
        self._shown: tuple | None = None  # the verdict last printed
        self._pending: _View | None = None  # a verdict change waiting to settle
        self._flips = 0
        self._gate_shown: tuple | None = None
        self._gate_pending: _View | None = None

    @staticmethod
    def _say(plc_s: float, text: str) -> None:
        click.echo(f"  [{plc_s:6.1f} s]  {text}")

    def update(self, v: _View) -> None:
        while self._label_events and self._label_events[0][0] <= v.plc_s:
            at_s, text = self._label_events.pop(0)
            self._say(at_s, click.style(text, fg="yellow"))
        if v.plc_s < 0.05:
            return  # the PLC's first cycle: the toolpath has not reported its stop yet
        last = self._last
        self._last = v
        if last is None or (v.at_stop, v.stop_id) != (last.at_stop, last.stop_id):
            self._say(v.plc_s, f"platform {'at stop ' + str(v.stop_id) if v.at_stop else 'moving'}"
                      + ("  (replay mode: the mock's toolpath rests at stop 1)"
                         if v.at_stop and last is None else ""))
        if last is None or v.heartbeat == 0:
            return
        if last.heartbeat == 0:
            self._say(v.plc_s, "gateway connected: first verdict written")
        self._settle_verdict(v)
        self._settle_gate(v)

    def _settle_verdict(self, v: _View) -> None:
        key = (v.state, v.anomaly, v.safe)
        if self._pending is not None and key != (self._pending.state, self._pending.anomaly,
                                                 self._pending.safe):
            self._flips += 1
            self._pending = None
        if key == self._shown:
            self._pending = None
            return
        if self._pending is None:
            self._pending = v
        if v.plc_s - self._pending.plc_s >= self.settle_s or v.state in (0, 1, 4):
            self._print_verdict()

    def _print_verdict(self) -> None:
        v = self._pending
        assert v is not None  # called with a verdict change pending
        text = self._verdict_text(v)
        if self._flips:
            text += f"  (after {self._flips} brief flip(s) at the threshold)"
        self._say(v.plc_s, text)
        self._shown, self._pending, self._flips = (v.state, v.anomaly, v.safe), None, 0

    def _settle_gate(self, v: _View) -> None:
        key = (v.may_proceed, v.reason)
        if key == self._gate_shown:
            self._gate_pending = None
            return
        if self._gate_pending is None or (self._gate_pending.may_proceed,
                                          self._gate_pending.reason) != key:
            self._gate_pending = v
        waited_s = v.plc_s - self._gate_pending.plc_s
        if waited_s < 0.3 and v.reason < 10:
            return
        shown_anomaly = self._shown is not None and self._shown[1]
        if v.reason == 4 and not shown_anomaly and waited_s < 2.0:
            return  # print the anomaly verdict first, once it has settled
        p = self._gate_pending
        if self._pending is not None and self._pending.plc_s <= p.plc_s:
            self._print_verdict()  # the cause before its effect
        if p.may_proceed:
            self._say(p.plc_s, click.style("gate: MAY PROCEED", fg="green")
                      + " (verdict safe for tMinSafeTime = 2 s: the next move may start)")
        else:
            self._say(p.plc_s, click.style("gate: HOLD", fg="red", bold=True)
                      + f" (reason {_REASONS.get(p.reason, p.reason)})")
        self._gate_shown, self._gate_pending = key, None

    def _verdict_text(self, v: _View) -> str:
        state = _STATES[v.state] if 0 <= v.state < len(_STATES) else str(v.state)
        distance = "" if math.isnan(v.relative_distance) else \
            f", relative distance {v.relative_distance:.2f}"
        if v.anomaly:
            inside = next((v.plc_s - a for a, b in self.labels if a <= v.plc_s <= b), None)
            settling = next((v.plc_s - b for a, b in self.labels if b < v.plc_s <= b + 30), None)
            if inside is not None:
                when = f" ({inside:.1f} s after the fan came on)"
            elif settling is not None:
                when = f" ({settling:.0f} s after the fan stopped: the platform still settles)"
            else:
                when = " (no wind now: a false alarm)"
            return click.style(f"gateway: ANOMALY{distance}{when}", fg="red")
        if v.safe:
            return click.style(f"gateway: {state}, safe{distance}", fg="green")
        explain = {"CALIBRATING": " (learning this stop's normal torques)",
                   "UPDATING": " (model update running in the worker)",
                   "OFFLINE": " (not monitoring)", "FAULT": " (detector fault)"}
        return f"gateway: {state}, not safe{distance}{explain.get(state, '')}"


def _wait_for_log(path: Path, text: str, process: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in path.read_text(encoding="utf-8", errors="replace"):
            return
        if process.poll() is not None:
            break
        time.sleep(0.1)
    tail = "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-15:])
    raise DemoError(f"the gateway did not start (log {path}):\n{tail}")


def _start_mock(recording: Path, speed: float, log: Path) -> subprocess.Popen:
    mock = subprocess.Popen(
        [*_mock_command(), "serve", "--recording", str(recording), "--speed", f"{speed:g}",
         "--ip", "127.0.0.1", "--linger", "60"],  # stopped by the demo once it has looked
        stdout=subprocess.PIPE, stderr=log.open("w"), text=True, bufsize=1,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    ready = threading.Event()
    lines: list[str] = []

    def pump() -> None:
        assert mock.stdout is not None  # stdout=PIPE
        for line in mock.stdout:
            lines.append(line.rstrip())
            if line.startswith("READY"):
                ready.set()

    threading.Thread(target=pump, daemon=True).start()
    if not ready.wait(60):
        mock.kill()
        raise DemoError(f"the mock PLC did not start: {log.read_text()[-2000:]}")
    return mock


def _flags_per_sample(views: list[_View], n: int) -> tuple[np.ndarray, int]:
    """The anomaly flag of every sample as the PLC saw it: each observed verdict covers
    the samples after the previous one observed up to its nEvaluatedSeq."""
    import numpy as np

    flags = np.zeros(n, dtype=bool)
    covered = 0
    for v in views:
        if v.heartbeat == 0 or v.state in (0, 1):  # not monitoring: no flag
            covered = max(covered, min(n, v.evaluated_seq + 1))
            continue
        end = min(n, v.evaluated_seq + 1)
        if end > covered:
            flags[covered:end] = v.anomaly
            covered = end
    return flags, covered


def _plot(path: Path, views: list[_View], labels, calibration_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    t = np.array([v.plc_s for v in views])
    distance = np.array([v.relative_distance for v in views])
    fig, (ax, gate) = plt.subplots(2, 1, figsize=(11, 5), sharex=True,
                                   gridspec_kw={"height_ratios": [3, 1]})
    for i, (a, b) in enumerate(labels):
        for axis in (ax, gate):
            axis.axvspan(a, b, color="gold", alpha=0.35, lw=0,
                         label="true anomaly (fan on)" if i == 0 and axis is ax else None)
    ax.plot(t, np.clip(distance, 1e-2, None), lw=0.8, color="tab:blue",
            label="relative distance written to the PLC (moving average / threshold)")
    ax.axhline(1.0, color="black", ls="--", lw=0.8, label="threshold")
    flagged = np.array([v.anomaly for v in views])
    ax.fill_between(t, 0, 1, where=flagged, transform=ax.get_xaxis_transform(), color="red",
                    alpha=0.15, lw=0, label="gateway: anomaly")
    ax.set_yscale("log")
    ax.set_ylim(bottom=0.2)
    ax.set_ylabel("relative distance")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("cdpr-gateway demo: what reached the PLC")
    gate.step(t, [v.may_proceed for v in views], where="post", color="tab:green",
              label="FB_AnomalyGate.bMayProceed")
    gate.step(t, [v.safe for v in views], where="post", color="tab:gray", lw=0.8, ls=":",
              label="stGateway.bSafeToProceed")
    gate.set_yticks([0, 1], ["FALSE", "TRUE"])
    gate.set_xlabel("PLC time (s)")
    gate.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@click.command("demo")
@click.option("--out-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where to keep the demo's files (default: a temporary folder).")
@click.option("--speed", type=click.FloatRange(min=1.0, max=10.0), default=DEMO_SPEED,
              show_default=True, help="How much faster than real time the mock PLC runs.")
def demo_command(out_dir: Path | None, speed: float) -> None:
    """Mock PLC + gateway + live timeline of the PLC's gate, then scores and a plot."""
    import pyads

    from gateway.config import load_config
    from gateway.recordings import read_labels, read_recording
    from gateway.scoring import score_flags

    operator = _Operator(speed)
    work = out_dir or Path(tempfile.mkdtemp(prefix="cdpr-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    config_path = _write_demo_config(work)
    config = load_config(config_path)
    recording = work / f"{DEMO_SCENARIO}.csv"
    click.echo(click.style("cdpr-gateway demo", bold=True)
               + f": mock CX5130 + gateway, {speed:g}x faster than real time\n")
    load = os.getloadavg()[0] / (os.cpu_count() or 1)
    if load > 1.5:
        click.echo(click.style(f"note: this machine is busy (load {load:.1f} per core); at "
                               f"{speed:g}x the gate's heartbeat check may trip (try --speed 2)"
                               "\n", fg="yellow"))
    click.echo(f"1. Simulating scenario {DEMO_SCENARIO!r} ({DEMO_HOURS * 60:.0f} min, "
               f"seed {DEMO_SEED}) ...")
    subprocess.run([*_mock_command(), "simulate", "--scenario", DEMO_SCENARIO, "--out",
                    str(recording), "--hours", str(DEMO_HOURS), "--seed", str(DEMO_SEED)],
                   check=True, stdout=subprocess.DEVNULL)
    rec = read_recording(recording)
    labels = read_labels(recording.with_suffix(".log"))
    click.echo(f"   {recording}: {len(rec.time_s)} samples, {rec.duration_s:.0f} s, first "
               f"{rec.calibration_s:.0f} s calm; true anomalies: "
               + ", ".join(f"{a:.0f}-{b:.0f} s" for a, b in labels))

    models = config.models.directory / config.robots[0].name
    stale = sorted(models.glob("stop-*.npz")) if models.is_dir() else []
    for path in stale:
        path.unlink()
    click.echo(f"2. Starting the gateway: cdpr-gateway run --config {config_path} --speed {speed:g}"
               + (f"  (removed {len(stale)} model(s) of an earlier demo run)" if stale else ""))
    gateway_log = work / "gateway.log"
    gateway = subprocess.Popen([*_gateway_command(), "run", "--config", str(config_path),
                                "--speed", f"{speed:g}"], stdout=subprocess.DEVNULL,
                               stderr=gateway_log.open("w"))
    mock = None
    views: list[_View] = []
    try:
        _wait_for_log(gateway_log, "event=robot_start", gateway, timeout_s=90)
        click.echo(f"   OPC-UA flags at {config.opcua.endpoint} (read-only, anonymous), "
                   f"metrics at http://{config.metrics.host}:{config.metrics.port}/metrics, "
                   f"log {gateway_log}")
        click.echo(f"3. Starting the mock PLC (ST program) replaying the recording at "
                   f"{speed:g}x ...")
        mock = _start_mock(recording, speed, work / "mock.log")
        click.echo("\nLIVE TIMELINE (PLC time; read from GVL_CDPR over ADS):")
        plc = pyads.Connection("127.0.0.1.1.1", 851, "127.0.0.1")
        plc.open()
        timeline = _Timeline(labels)
        os.nice(5)  # the observer yields to the gateway and the PLC (children keep their own)
        try:
            while mock.poll() is None:
                try:
                    view = _look(plc)
                except pyads.ADSError:
                    break  # the mock finished its recording and closed
                views.append(view)
                timeline.update(view)
                operator.look(plc, view)
                if view.plc_s >= rec.duration_s - _STOP_BEFORE_END_S:
                    break  # stop the gateway while the PLC still cycles and can react
                time.sleep(_LOOK_EVERY_S)
            gateway.send_signal(signal.SIGTERM)
            code = gateway.wait(20)
            time.sleep(1.0 / speed)  # 1 s of PLC time: the gate sees the last write and silence
            try:
                last = _look(plc)
                click.echo(f"  [{last.plc_s:6.1f} s]  gateway stopped (SIGTERM, exit {code}): "
                           f"last verdict {_STATES[last.state]}, safe={last.safe}; gate "
                           f"{'MAY PROCEED' if last.may_proceed else 'HOLD'} "
                           f"({_REASONS.get(last.reason, last.reason)}: the gate trips when "
                           "the heartbeat stops)")
            except pyads.ADSError:
                pass
        finally:
            _quietly(plc.close)  # AdsLib prints "connection closed" to stderr
    finally:
        for process in (gateway, mock):
            if process is not None and process.poll() is None:
                process.terminate()
                try:
                    process.wait(10)
                except subprocess.TimeoutExpired:
                    process.kill()
    if not views:
        raise DemoError("nothing was read from the mock PLC")

    flags, covered = _flags_per_sample(views, len(rec.time_s))
    score = score_flags(rec.time_s[:covered], flags[:covered], labels, rec.calibration_s)
    click.echo(f"\nSCORES of the anomaly flags as they reached the PLC (looked at every "
               f"{_LOOK_EVERY_S * 1000:.0f} ms of wall time), against the true intervals; the "
               "paper's protocol: the calibration and 30 s after each anomaly are not scored:")
    click.echo(f"  TP {_pct(score.tp_pct)} of anomaly time flagged, TN {_pct(score.tn_pct)} of "
               f"normal time not flagged, false alarms "
               f"{_num(score.false_alarms_per_hour)} per hour")
    for i, event in enumerate(score.events):
        latency = f"flagged after {event.latency_s:.1f} s" if event.detected else "MISSED"
        click.echo(f"  anomaly {i + 1} ({event.start_s:.0f}-{event.end_s:.0f} s): {latency}")
    hold_s = _held_by_anomaly_s(views)
    click.echo(f"  the gate held the toolpath for ANOMALY during {hold_s:.0f} s of PLC time; "
               f"{covered} of {len(rec.time_s)} samples covered by verdicts")
    if operator.resets:
        click.echo(f"  the demo pressed Reset {len(operator.resets)} time(s) after latched gate "
                   f"faults ({', '.join(sorted(set(operator.resets)))}): late writes, not "
                   "detector verdicts")
    plot = work / "demo.png"
    _plot(plot, views, labels, rec.calibration_s)
    click.echo(f"\nPlot: {plot}")


class _Operator:
    """Presses Reset (GVL_IO.bReset) as an operator would: a latched gate fault
    (reason >= 10) after 1 s of PLC time once the gateway is monitoring again, and says so
    (in full the first time). ``resets`` are the faults reset, in order."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.resets: list[str] = []
        self._fault_since_s: float | None = None

    def look(self, plc, view: _View) -> None:
        import pyads

        if view.reason < 10:
            self._fault_since_s = None
            return
        if self._fault_since_s is None:
            self._fault_since_s = view.plc_s
            return
        if view.plc_s - self._fault_since_s < 1.0 or view.state not in (2, 3):
            return
        reason = _REASONS.get(view.reason, str(view.reason))
        self.resets.append(reason)
        if len(self.resets) == 1:
            click.echo(f"  [{view.plc_s:6.1f} s]  demo presses Reset (GVL_IO.bReset), as an "
                       f"operator would after a latched {reason} fault: a write came later "
                       f"than the gate's 300 ms of PLC time allow (= {300 / self.speed:.0f} ms "
                       "of wall time at this speed; this machine is busy)")
        else:
            click.echo(f"  [{view.plc_s:6.1f} s]  demo presses Reset again ({reason}, "
                       f"#{len(self.resets)})")
        plc.write_by_name("GVL_IO.bReset", True, pyads.PLCTYPE_BOOL)
        time.sleep(0.02)
        plc.write_by_name("GVL_IO.bReset", False, pyads.PLCTYPE_BOOL)
        self._fault_since_s = None


def _held_by_anomaly_s(views: list[_View]) -> float:
    held = 0.0
    for before, view in zip(views, views[1:], strict=False):
        if before.reason == 4 and not before.may_proceed:
            held += view.plc_s - before.plc_s
    return held


def _quietly(action) -> None:
    """Run ``action`` with file descriptor 2 sent to /dev/null (AdsLib's C++ logging)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            action()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f} %"


def _num(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"
