"""Process faults on a real pair: ``cdpr-plc-mock serve`` and ``cdpr-gateway run``, at 1x.

One scenario, recorded once (module fixture), checked by the tests below:

1. the gateway reaches a safe verdict and the gate lets the toolpath go;
2. **PLC killed** (SIGKILL) while safe, restarted 1 s later: the gateway
   survives, says not safe on OPC-UA within 1 s, reconnects within 5 s of
   the PLC serving again and refills a fresh window (CALIBRATING) before it
   writes safe again;
3. **gateway frozen** (SIGSTOP) for 6.5 s, longer than the 5.12 s ring: the
   PLC's FB_AnomalyGate drops bMayProceed within its 300 ms heartbeat
   timeout and latches (HEARTBEAT_LOST, still held after the gateway is
   back), read by an independent pyads client;
4. **ring overrun**: after SIGCONT the gateway counts exactly the samples
   that were overwritten as SamplesLost (checked against the PLC's own
   sample numbers: ``nEvaluatedSeq + 1 - SamplesProcessed - SamplesLost`` is
   the same before and after), logs the gap, and is not safe until it has
   judged fresh samples; an operator reset then releases the gate.

Speed 1: at --speed X the gate's timeouts are PLC time, and on this shared
2-core machine a 150 ms stall at 2x would already trip them.
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field

import pytest

from plc_mock.process import start_mock
from tools.gateway_process import GatewayProcess, opcua_endpoint_of, write_gateway_config
from tools.opcua_flags import FlagPoller
from tools.plc_watcher import CALIBRATING, PlcView, PlcWatcher, proceed_after_reset

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]
HEARTBEAT_LOST = 10
FREEZE_S = 6.5
RING = 512
S_SAMPLES = 100


@dataclass
class Scenario:
    log: str = ""
    alive_after: bool = False
    # PLC kill
    kill_to_opcua_unsafe_s: float = 0.0
    kill_link_down_line: str = ""
    ready_to_first_write_s: float = 0.0
    ready_to_safe_s: float = 0.0
    restart_views: list[PlcView] = field(default_factory=list)
    restart_safe: PlcView | None = None
    # freeze
    freeze_to_hold_s: float = 0.0
    frozen_views: list[PlcView] = field(default_factory=list)
    after_freeze_views: list[PlcView] = field(default_factory=list)
    before_freeze: tuple | None = None  # (evaluated_seq, processed, lost) at one heartbeat
    after_freeze: tuple | None = None
    gap_line: str = ""
    overwritten: int = 0
    released_after_reset: bool = False


def _paired(plc: PlcWatcher, flags: FlagPoller, after_s: float) -> tuple | None:
    """(nEvaluatedSeq, SamplesProcessed, SamplesLost) of one write: the ADS view and the
    OPC-UA flags that carry the same heartbeat (the runtime publishes what it wrote)."""
    by_heartbeat = {v.heartbeat: v for v in plc.since(after_s)}
    for wall_s, f in reversed(flags.samples):
        if wall_s < after_s or f["State"] not in ("MONITORING", "UPDATING"):
            continue
        view = by_heartbeat.get(f["Heartbeat"])
        if view is not None:
            return view.evaluated_seq, f["SamplesProcessed"], f["SamplesLost"]
    return None


@pytest.fixture(scope="module")
def scenario(calm, tmp_path_factory, next_ip) -> Scenario:
    ip = next_ip()
    folder = tmp_path_factory.mktemp("process-faults")
    config = write_gateway_config(folder, plc_ip=ip, ams_net_id=f"{ip}.1.1", opcua_ip=ip)
    mock_args = ["--recording", str(calm), "--ip", ip, "--loop"]
    result = Scenario()
    with GatewayProcess("--config", str(config)) as gateway:
        gateway.wait_for_line("event=opcua_serving", timeout_s=90)
        mock = start_mock(mock_args)
        try:
            with PlcWatcher(mock.ams_net_id, ip) as plc, \
                    FlagPoller(opcua_endpoint_of(config)) as flags:
                proceed_after_reset(plc, 60)
                flags.wait_for(lambda f: f["SafeToProceed"], 5, "OPC-UA safe before the fault")

                # ---- 2. PLC killed, restarted
                mark = len(gateway.lines)
                killed_s = time.monotonic()
                mock.process.send_signal(signal.SIGKILL)
                mock.process.wait(5)
                unsafe_s, _ = flags.wait_for(lambda f: not f["SafeToProceed"], 10,
                                             "OPC-UA SafeToProceed false", after_s=killed_s)
                result.kill_to_opcua_unsafe_s = unsafe_s - killed_s
                result.kill_link_down_line = gateway.wait_for_line("event=link_down", 5,
                                                                   after=mark)
                time.sleep(max(0.0, killed_s + 1.0 - time.monotonic()))
                mock = start_mock(mock_args)
                ready_s = time.monotonic()
                first = plc.wait_for(lambda v: v.heartbeat != 0, 10,
                                     "the gateway's first write to the new PLC", after_s=ready_s)
                result.ready_to_first_write_s = first.wall_s - ready_s
                safe = plc.wait_for(lambda v: v.safe, 40, "a safe verdict on the new PLC run",
                                    after_s=ready_s)
                result.ready_to_safe_s = safe.wall_s - ready_s
                result.restart_safe = safe
                result.restart_views = [v for v in plc.since(ready_s) if v.wall_s <= safe.wall_s]
                proceed_after_reset(plc, 30)

                # ---- 3./4. gateway frozen longer than the ring
                time.sleep(1.0)  # some MONITORING flags to pair with
                result.before_freeze = _paired(plc, flags, time.monotonic() - 1.0)
                mark = len(gateway.lines)
                frozen_s = time.monotonic()
                gateway.signal(signal.SIGSTOP)
                held = plc.wait_for(lambda v: not v.may_proceed, 5, "the gate to hold",
                                    after_s=frozen_s)
                result.freeze_to_hold_s = held.wall_s - frozen_s
                time.sleep(max(0.0, frozen_s + FREEZE_S - time.monotonic()))
                result.frozen_views = plc.since(frozen_s)
                gateway.signal(signal.SIGCONT)
                resumed_s = time.monotonic()
                result.gap_line = gateway.wait_for_line(r"event=gap .*OVERRUN", 10, after=mark)
                plc.wait_for(lambda v: v.safe, 20, "safe again after the freeze",
                             after_s=resumed_s)
                time.sleep(1.5)
                result.after_freeze_views = plc.since(resumed_s)
                result.after_freeze = _paired(plc, flags, resumed_s)
                plc.press_reset()
                try:
                    plc.wait_for(lambda v: v.may_proceed, 10, "bMayProceed after the reset",
                                 after_s=time.monotonic())
                    result.released_after_reset = True
                except AssertionError:
                    result.released_after_reset = False
                result.alive_after = gateway.process.poll() is None
        finally:
            mock.stop()
        result.log = gateway.log
    if result.before_freeze and result.after_freeze:
        lost = result.after_freeze[2] - result.before_freeze[2]
    else:
        lost = None
    print(f"\nfigures: PLC kill -> OPC-UA not safe {result.kill_to_opcua_unsafe_s:.3f} s; "
          f"PLC READY -> first write {result.ready_to_first_write_s:.3f} s; READY -> safe "
          f"{result.ready_to_safe_s:.2f} s; SIGSTOP -> gate holds {result.freeze_to_hold_s:.3f}"
          f" s; {FREEZE_S} s frozen -> SamplesLost {lost}; gap line: {result.gap_line}")
    return result


def test_gateway_survives_every_fault(scenario: Scenario) -> None:
    assert scenario.alive_after, scenario.log[-5000:]


def test_plc_kill_is_reported_not_safe_within_1_s_with_a_log_line(scenario: Scenario) -> None:
    assert scenario.kill_to_opcua_unsafe_s < 1.0
    assert "robot=cdpr1" in scenario.kill_link_down_line


def test_gateway_reconnects_within_5_s_of_the_plc_serving(scenario: Scenario) -> None:
    assert scenario.ready_to_first_write_s < 5.0


def test_after_the_restart_safe_needs_a_fresh_window(scenario: Scenario) -> None:
    written = [v for v in scenario.restart_views if v.heartbeat != 0]
    assert any(v.state == CALIBRATING for v in written), "safe again without a refill phase"
    first_safe = scenario.restart_safe
    assert first_safe.evaluated_seq >= S_SAMPLES, first_safe
    assert "gaps=RESTART" in scenario.log  # the new run's count went backwards: a gap
    assert not any(v.safe for v in written if v.wall_s < first_safe.wall_s)


def test_frozen_gateway_drops_may_proceed_within_the_heartbeat_timeout(
        scenario: Scenario) -> None:
    # 300 ms of PLC time, plus this watcher's read period and the loaded machine's jitter.
    assert scenario.freeze_to_hold_s < 0.3 + 0.2
    assert not any(v.may_proceed for v in scenario.frozen_views
                   if v.wall_s > scenario.frozen_views[0].wall_s + 0.5)
    assert any(v.reason == HEARTBEAT_LOST for v in scenario.frozen_views)


def test_the_heartbeat_fault_latches_until_reset(scenario: Scenario) -> None:
    # The gateway is back and safe, but the gate still holds for the latched fault.
    after = scenario.after_freeze_views
    assert any(v.safe for v in after)
    assert not any(v.may_proceed for v in after)
    assert scenario.released_after_reset


def test_ring_overrun_counts_exactly_the_overwritten_samples(scenario: Scenario) -> None:
    assert scenario.before_freeze is not None and scenario.after_freeze is not None
    seq0, processed0, lost0 = scenario.before_freeze
    seq1, processed1, lost1 = scenario.after_freeze
    # Every sample number the PLC produced in between was either judged or counted lost.
    assert seq1 + 1 - processed1 - lost1 == seq0 + 1 - processed0 - lost0
    lost = lost1 - lost0
    assert lost > 0
    assert f"lost={lost} " in scenario.gap_line, scenario.gap_line
    # 6.5 s frozen at 100 samples/s is ~650 samples; the ring holds 512.
    assert 0 < lost < FREEZE_S * 100 + 200 - RING


def test_no_safe_verdict_right_after_the_overrun(scenario: Scenario) -> None:
    after = [v for v in scenario.after_freeze_views
             if v.heartbeat > scenario.frozen_views[0].heartbeat]
    first_safe = next(v for v in after if v.safe)
    gap_first_seq = int(scenario.gap_line.split("first_seq=")[1].split()[0])
    assert first_safe.evaluated_seq >= gap_first_seq + S_SAMPLES
