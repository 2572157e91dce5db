"""Link faults between the gateway and the PLC, through an asyncio TCP proxy, at 1x.

gateway --ADS--> FaultProxy (127.0.0.x+1:48898) --> mock PLC (127.0.0.x:48898). An
independent pyads client talks to the mock directly and watches the gate.
One gateway lives through four faults in turn, each held ~2 s (inside the
5.12 s the ring bridges) and then healed:

- **delay** (0.2 s per chunk each way): heartbeats arrive too late, the gate
  holds; the gateway logs that its writes are late or slow, and says not safe
  on OPC-UA within 1 s;
- **black-hole** (connections stay open, nothing passes): requests time out,
  the gateway logs link_down and says not safe on OPC-UA within 1 s;
- **reset** (every connection RST, new ones too) and **drop** (FIN): the same.

After each fault the link comes back within 5 s of healing, the first safe
verdict covers at least one moving-average window of samples taken since the
fault began (the ring bridged it), an operator reset releases the gate, and at the end no sample was
lost (the ring bridged every outage) while the gateway kept running.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import pytest

from plc_mock.process import start_mock
from tools.fault_proxy import FaultProxy
from tools.gateway_process import GatewayProcess, opcua_endpoint_of, write_gateway_config
from tools.opcua_flags import FlagPoller
from tools.plc_watcher import PlcWatcher, proceed_after_reset

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
FAULT_S = 2.0
S_SAMPLES = 100
FAULTS = ("delay", "blackhole", "reset", "drop")


@dataclass
class FaultRecord:
    hold_after_s: float | None = None  # fault -> gate holds
    opcua_unsafe_after_s: float | None = None  # fault -> OPC-UA SafeToProceed false
    log_lines: list[str] = field(default_factory=list)
    recovered_after_s: float | None = None  # heal -> a fresh write reaches the PLC
    first_safe_seq: int | None = None
    seq_at_heal: int | None = None
    seq_at_fault: int | None = None
    released: bool = False


@dataclass
class LinkRun:
    faults: dict[str, FaultRecord] = field(default_factory=dict)
    samples_lost: int | None = None
    alive: bool = False
    log: str = ""


@pytest.fixture(scope="module")
def link_run(calm, tmp_path_factory, next_ip) -> LinkRun:
    mock_ip = next_ip()
    proxy_ip = next_ip()
    folder = tmp_path_factory.mktemp("link-faults")
    config = write_gateway_config(folder, plc_ip=proxy_ip, ams_net_id=f"{mock_ip}.1.1",
                                  opcua_ip=proxy_ip)
    run = LinkRun()
    with FaultProxy((proxy_ip, 48898), (mock_ip, 48898)) as proxy, \
            start_mock(["--recording", str(calm), "--ip", mock_ip, "--loop"]) as mock, \
            GatewayProcess("--config", str(config)) as gateway, \
            PlcWatcher(mock.ams_net_id, mock_ip) as plc, \
            FlagPoller(opcua_endpoint_of(config)) as flags:
        proceed_after_reset(plc, 90)
        for fault in FAULTS:
            record = FaultRecord()
            run.faults[fault] = record
            flags.wait_for(lambda f: f["SafeToProceed"], 10, f"OPC-UA safe before {fault}")
            mark = len(gateway.lines)
            started_s = time.monotonic()
            record.seq_at_fault = plc.latest().sample_count
            proxy.set_mode(fault, delay_s=0.2)
            held = plc.wait_for(lambda v: not v.may_proceed, 5, f"the gate to hold ({fault})",
                                after_s=started_s)
            record.hold_after_s = held.wall_s - started_s
            try:
                unsafe_s, _ = flags.wait_for(lambda f: not f["SafeToProceed"], FAULT_S,
                                             f"OPC-UA not safe ({fault})", after_s=started_s)
                record.opcua_unsafe_after_s = unsafe_s - started_s
            except AssertionError:
                record.opcua_unsafe_after_s = None
            time.sleep(max(0.0, started_s + FAULT_S - time.monotonic()))
            record.log_lines = gateway.lines_matching(
                r"event=(link_down|write_failed|write_late|write_slow|stale_verdict)", after=mark)
            healed_s = time.monotonic()
            record.seq_at_heal = plc.latest().sample_count
            last_heartbeat = plc.latest().heartbeat
            proxy.set_mode("pass")
            fresh = plc.wait_for(lambda v, hb=last_heartbeat, seq=record.seq_at_heal:
                                 v.heartbeat != hb and v.evaluated_seq >= seq, 15,
                                 f"fresh writes after {fault}", after_s=healed_s)
            record.recovered_after_s = fresh.wall_s - healed_s
            safe = plc.wait_for(lambda v: v.safe, 20, f"safe after {fault}", after_s=fresh.wall_s)
            record.first_safe_seq = safe.evaluated_seq
            plc.press_reset()
            try:
                plc.wait_for(lambda v: v.may_proceed, 10, f"proceed after {fault}",
                             after_s=time.monotonic())
                record.released = True
            except AssertionError:
                record.released = False
        run.samples_lost = flags.samples[-1][1]["SamplesLost"]
        run.alive = gateway.process.poll() is None
        run.log = gateway.log
    for fault, r in run.faults.items():
        unsafe = "never" if r.opcua_unsafe_after_s is None else f"{r.opcua_unsafe_after_s:.3f}"
        print(f"\nfigures {fault}: gate holds {r.hold_after_s:.3f} s, OPC-UA not safe "
              f"{unsafe} s, "
              f"fresh write {r.recovered_after_s:.3f} s after healing, first safe seq "
              f"{r.first_safe_seq} (fault at {r.seq_at_fault}), log: "
              f"{sorted({line.split('event=')[1].split()[0] for line in r.log_lines})}")
    print(f"figures link faults: SamplesLost at the end {run.samples_lost}")
    return run


@pytest.mark.parametrize("fault", FAULTS)
def test_the_gate_holds_within_1_s(link_run: LinkRun, fault: str) -> None:
    assert link_run.faults[fault].hold_after_s < 1.0, link_run.faults[fault]


@pytest.mark.parametrize("fault", FAULTS)
def test_a_log_line_names_the_fault(link_run: LinkRun, fault: str) -> None:
    assert link_run.faults[fault].log_lines, link_run.log[-4000:]


@pytest.mark.parametrize("fault", FAULTS)
def test_opcua_says_not_safe_within_1_s_of_a_fault(link_run: LinkRun, fault: str) -> None:
    # delay: every request still answers, but no write finishes within the PLC's
    # heartbeat timeout, so the gate holds; the write watchdog tells HMIs the same.
    after_s = link_run.faults[fault].opcua_unsafe_after_s
    assert after_s is not None and after_s < 1.0, link_run.faults[fault]


@pytest.mark.parametrize("fault", FAULTS)
def test_link_comes_back_within_5_s_and_safe_needs_a_fresh_window(link_run: LinkRun,
                                                                  fault: str) -> None:
    record = link_run.faults[fault]
    assert record.recovered_after_s < 5.0, record
    # The ring bridged the outage: the samples taken meanwhile are judged (one full
    # moving-average window at least) before the verdict may say safe again.
    assert record.first_safe_seq >= record.seq_at_fault + S_SAMPLES, record
    assert record.released, record


def test_no_sample_lost_and_the_gateway_survived(link_run: LinkRun) -> None:
    assert link_run.alive
    assert link_run.samples_lost == 0
