"""The whole loop: mock PLC (ST program) in one process, ``cdpr-gateway run`` in another.

An independent pyads client (its own connection; the bytes of stGateway taken
apart with the layout's raw struct, which test_layout pins to docs/INTERFACES.md
section 3) and an independent asyncua client watch what
reaches the PLC and the gateway's OPC-UA server while a gust recording
replays at 3x; the gateway runs with ``--speed 3`` so that in PLC time it
polls every 50 ms and writes every 100 ms.
"""

from __future__ import annotations

import asyncio
import math
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pyads
import pytest
from asyncua import Client

from plc_mock.process import start_mock
from tools.plc_watcher import PlcView, read_gateway_status

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SPEED = 3  # heartbeat timeout 300 ms of PLC time = 100 ms of wall time
OFFLINE, CALIBRATING, MONITORING = 0, 1, 2
ANOMALY_REASON = 4  # E_GateReason.ANOMALY
STATE_NAMES = ("OFFLINE", "CALIBRATING", "MONITORING", "UPDATING", "FAULT")


class Watcher:
    """Reads GVL_CDPR by name, the verdict first: the gate's outputs read after it were
    computed from it or from the verdict before (the mock serves one request per lock)."""

    def __init__(self, plc: pyads.Connection) -> None:
        self.plc = plc

    def look(self) -> PlcView:
        plc = self.plc
        heartbeat, seq, anomaly, safe, state, distance = read_gateway_status(plc)
        count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
        return PlcView(
            wall_s=time.monotonic(), sample_count=count,
            at_stop=plc.read_by_name("GVL_CDPR.bAtStop", pyads.PLCTYPE_BOOL),
            stop_id=plc.read_by_name("GVL_CDPR.nStopId", pyads.PLCTYPE_UINT),
            may_proceed=plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL),
            reason=plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT),
            heartbeat=heartbeat, evaluated_seq=seq, anomaly=bool(anomaly), safe=bool(safe),
            state=state, relative_distance=distance)


def timeline(views: list[PlcView]) -> str:
    """The views where anything the gate acts on changed, one line each (for failures)."""
    lines, last = [], None
    for v in views:
        key = (v.at_stop, v.stop_id, v.may_proceed, v.reason, v.state, v.safe, v.anomaly)
        if key != last:
            lines.append(f"{v.plc_s:7.2f} s stop={v.stop_id}/{v.at_stop:d} may={v.may_proceed:d} "
                         f"reason={v.reason} state={v.state} safe={v.safe:d} anomaly={v.anomaly:d} "
                         f"hb={v.heartbeat} seq={v.evaluated_seq}")
            last = key
    return "\n".join(lines)


@dataclass
class GustRun:
    views: list[PlcView] = field(default_factory=list)
    opcua: list[tuple[dict, PlcView]] = field(default_factory=list)  # (flags, ADS view, same hb)
    exit_code: int | None = None
    resets: list[tuple[float, int]] = field(default_factory=list)  # (PLC s, fault reason)
    after_exit: list[PlcView] = field(default_factory=list)
    log: str = ""
    metrics: str = ""
    labels: list[tuple[float, float]] = field(default_factory=list)


async def _watch(plc: Watcher, endpoint: str, run: GustRun, until_plc_s: float,
                 resume_after_s: float) -> None:
    """Look at the PLC every ~30 ms and at the OPC-UA flags every ~50 ms until the
    gate has let the toolpath go again after the first gust, or ``until_plc_s``."""
    by_heartbeat: dict[int, PlcView] = {}
    done = asyncio.Event()

    async def ads() -> None:
        latched_at: float | None = None
        while not done.is_set():
            view = plc.look()
            run.views.append(view)
            # A latched gate fault (heartbeat lost, stale verdict) needs an operator's reset;
            # on a starved machine the accelerated heartbeat can trip it. Reset like an
            # operator once the gateway is alive again, and count it.
            if view.reason >= 10 and view.state in (CALIBRATING, MONITORING):
                latched_at = latched_at or view.wall_s
                if view.wall_s - latched_at > 0.3:
                    plc.plc.write_by_name("GVL_IO.bReset", True, pyads.PLCTYPE_BOOL)
                    plc.plc.write_by_name("GVL_IO.bReset", False, pyads.PLCTYPE_BOOL)
                    run.resets.append((view.plc_s, view.reason))
                    latched_at = None
            else:
                latched_at = None
            by_heartbeat.setdefault(view.heartbeat, view)
            if view.plc_s >= until_plc_s or (view.plc_s > resume_after_s and view.may_proceed):
                done.set()
            await asyncio.sleep(0.03)

    async def opcua() -> None:
        async with Client(endpoint, timeout=5) as client:
            ns = await client.get_namespace_index("urn:cdpr-gateway")
            names = ("Heartbeat", "SafeToProceed", "Anomaly", "State", "RelativeDistance",
                     "StopId")
            nodes = [client.get_node(f"ns={ns};s=CDPR.cdpr1.Detector.{n}") for n in names]
            pending: list[dict] = []
            while not done.is_set():
                pending.append(dict(zip(names, await client.read_values(nodes), strict=True)))
                # pair each snapshot with the ADS view of the same heartbeat, once seen
                for flags in list(pending):
                    if flags["Heartbeat"] == 0:  # nothing written yet
                        pending.remove(flags)
                        continue
                    view = by_heartbeat.get(flags["Heartbeat"])
                    if view is not None:
                        run.opcua.append((flags, view))
                        pending.remove(flags)
                await asyncio.sleep(0.05)

    await asyncio.wait_for(asyncio.gather(ads(), opcua()), timeout=60)


@pytest.fixture(scope="module")
def gust_run(gust_recording, tmp_path_factory, gateway_config, start_gateway, addresses):
    next_address, free_port = addresses
    ip = next_address()
    folder = tmp_path_factory.mktemp("gust-run")
    metrics_port = free_port(ip)
    config = gateway_config(folder, ip, opcua_port=free_port(ip), metrics_port=metrics_port)
    run = GustRun(labels=gust_recording.labels)
    gateway = start_gateway("--config", str(config), "--speed", str(SPEED))
    gateway.wait_for_line("event=robot_start", timeout_s=60)
    with start_mock(["--recording", str(gust_recording.path), "--speed", str(SPEED),
                     "--ip", ip, "--linger", "5"]) as mock:
        plc = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)
        plc.open()
        try:
            start_s, end_s = gust_recording.labels[0]
            second_s = gust_recording.labels[1][0]
            endpoint = config.read_text().split('endpoint = "')[1].split('"')[0]
            watcher = Watcher(plc)
            asyncio.run(_watch(watcher, endpoint, run, until_plc_s=second_s - 1.0,
                               resume_after_s=end_s))
            with urllib.request.urlopen(f"http://{ip}:{metrics_port}/metrics", timeout=5) as r:
                run.metrics = r.read().decode()
            run.exit_code = gateway.terminate()
            deadline = time.monotonic() + 0.3 * 3  # three heartbeat timeouts of PLC time
            while time.monotonic() < deadline:
                run.after_exit.append(watcher.look())
                time.sleep(0.02)
        finally:
            plc.close()
    run.log = gateway.log
    return run


def test_verdicts_reach_the_st_gate_and_it_releases_only_on_a_safe_verdict(gust_run):
    views = gust_run.views
    released = [v for v in views if v.may_proceed]
    assert released, "the gate never let the toolpath proceed:\n" + timeline(views)
    # The gate's own conditions, seen from outside: at a stop, and the verdict it judged
    # (this view's, or the one before if a write landed after the PLC cycle) was safe.
    def safe(v: PlcView) -> bool:
        return v.safe and not v.anomaly and v.state == MONITORING

    for before, view in zip(views, views[1:], strict=False):
        if view.may_proceed:
            assert view.at_stop and (safe(view) or safe(before)), timeline(views)
    # Before the first safe verdict the gate held, with the gateway calibrating.
    first_safe = next(i for i, v in enumerate(views) if v.safe)
    assert not any(v.may_proceed for v in views[:first_safe])
    assert CALIBRATING in {v.state for v in views[:first_safe]}
    # Latched faults (10 HEARTBEAT_LOST, 11 STALE_VERDICT) mean the machine starved the
    # gateway or the mock at 3x; never a detector FAULT (12) or a stuck hold (13).
    assert all(v.reason not in (12, 13) for v in views), timeline(views)
    assert "event=gap" not in gust_run.log  # no sample lost while the PLC runs


def test_the_gate_holds_during_the_gust_and_releases_after_it(gust_run):
    start_s, end_s = gust_run.labels[0]
    views = gust_run.views
    seen = timeline(views) + "\ngateway warnings:\n" + "\n".join(
        line for line in gust_run.log.splitlines() if "level=WARNING" in line or "ERROR" in line)
    before = [v for v in views if v.plc_s < start_s]
    assert any(v.may_proceed for v in before), seen
    hold = [v for v in views if start_s <= v.plc_s and v.anomaly]
    assert hold, "the gust was never flagged:\n" + seen
    first_flag_s = hold[0].plc_s
    assert first_flag_s - start_s < 5.0, seen
    # within a few write periods of the flag the gate holds, and says why
    settled = [v for v in views if v.anomaly and v.plc_s > first_flag_s + 0.3]
    assert settled and not any(v.may_proceed for v in settled), seen
    assert any(v.reason == ANOMALY_REASON for v in settled), seen
    resumed = [v for v in views if v.plc_s > end_s and v.may_proceed]
    assert resumed, "the gate did not release after the gust:\n" + seen


def test_the_opcua_flags_equal_what_was_written_over_ads(gust_run):
    pairs = gust_run.opcua
    assert len(pairs) >= 20
    unwritten = ("event=write_slow", "event=write_failed")
    for flags, view in pairs:
        if flags["SafeToProceed"] != view.safe:
            # The one allowed difference: a write that did not finish in time (a starved
            # machine) makes OPC-UA say "not safe" under the last written heartbeat, while
            # the PLC's own gate holds on its heartbeat timeout. Never the other way round.
            assert view.safe and not flags["SafeToProceed"], (flags, view)
            assert any(event in gust_run.log for event in unwritten), (flags, view)
            continue
        assert flags["Anomaly"] == view.anomaly
        assert flags["State"] == STATE_NAMES[view.state]
        if view.state == MONITORING:  # StopId is not in ST_GatewayStatus; the PLC's own
            assert flags["StopId"] == view.stop_id
        if math.isnan(view.relative_distance):
            assert math.isnan(flags["RelativeDistance"])
        else:
            assert flags["RelativeDistance"] == pytest.approx(view.relative_distance, rel=1e-6)
    assert {flags["State"] for flags, _ in pairs} >= {"MONITORING"}


def test_sigterm_writes_a_last_not_safe_verdict_and_exits_0(gust_run):
    assert gust_run.exit_code == 0, gust_run.log
    last = gust_run.after_exit[-1]
    assert not last.safe and last.state == OFFLINE
    assert not last.may_proceed
    assert "event=final_write robot=cdpr1" in gust_run.log
    # the final write is the last heartbeat: nothing was written after it
    assert len({v.heartbeat for v in gust_run.after_exit}) == 1


def test_a_model_file_was_saved_for_the_stop(gust_run):
    assert "event=model_saved robot=cdpr1 stop=1" in gust_run.log
    path = Path(gust_run.log.split("event=model_saved robot=cdpr1 stop=1 file=")[1].split()[0])
    assert path.is_file() and path.name == "stop-1.npz"


def metric(text: str, name: str) -> float:
    """The value of one sample line ``name{robot="cdpr1"} value`` of a Prometheus scrape."""
    for line in text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{name} not in the scrape:\n{text}")


def test_the_metrics_endpoint_counts_samples_and_latency(gust_run):
    text = gust_run.metrics
    processed = metric(text, "cdpr_samples_processed_total")
    assert processed > 0.5 * gust_run.views[-1].plc_s * 100  # most samples judged
    assert metric(text, "cdpr_samples_lost_total") == 0
    assert metric(text, "cdpr_sample_to_write_seconds_count") > 100
    assert metric(text, "cdpr_verdict_change_latency_seconds_count") >= 2  # safe, anomaly, ...
    assert metric(text, "cdpr_model_updates_total") >= 1
