"""AdsLink / AdsSource / AdsSink over real ADS (TCP, loopback) to pyads's test server."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pyads import constants

from gateway.plc import (
    AdsLink,
    AdsSink,
    AdsSource,
    Backoff,
    Gap,
    LinkDown,
    LinkUp,
    PlcNotRunning,
    PlcProtocolError,
    PlcUnreachable,
    SampleBatch,
    WriteNotAllowed,
)
from gateway.plc.layout import (
    GATEWAY_STATUS,
    GATEWAY_STATUS_STRUCT,
    decode_gateway_status,
    encode_gateway_status,
)
from gateway.status import DetectorState, RobotStatus
from tools.source_events import events_of, next_event

pytestmark = pytest.mark.timeout(30)

SAFE = RobotStatus(anomaly=False, safe_to_proceed=True, relative_distance=0.25,
                   state=DetectorState.MONITORING)


def make_link(plc, **kwargs) -> AdsLink:
    kwargs.setdefault("backoff", Backoff(0.05, 0.2, seed=1))
    return AdsLink(plc.ams_net_id, plc.ip, 851, **kwargs)


@pytest.fixture
def link(fake_plc):
    link = make_link(fake_plc)
    yield link
    link.close()


def test_poll_returns_the_samples_the_plc_wrote(fake_plc, link):
    fake_plc.set_stop(True, 4)
    fake_plc.produce(37)
    source = AdsSource(link)
    batch = source.poll()
    assert batch.seq.tolist() == list(range(37))
    assert batch.gaps == Gap.START
    expected_nm = fake_plc.torque_for(np.arange(37)).astype(np.float64)
    np.testing.assert_array_equal(batch.torque_nm, expected_nm)
    assert batch.dc_time.tolist() == [fake_plc.dc_base + k * 100_000 for k in range(37)]
    assert batch.at_stop is True and batch.stop_id == 4
    fake_plc.set_stop(False, 0)
    fake_plc.produce(5)
    batch = source.poll()
    assert batch.seq.tolist() == list(range(37, 42)) and batch.gaps == Gap.NONE
    assert batch.at_stop is False and batch.stop_id == 0


def test_overrun_over_ads_counts_exact_losses(fake_plc, link):
    source = AdsSource(link)
    fake_plc.produce(20)
    source.poll()
    fake_plc.produce(512 + 77)
    batch = source.poll()
    assert batch.gaps == Gap.OVERRUN and batch.lost == 77
    assert batch.seq[0] == 20 + 77 and batch.seq[-1] == 20 + 512 + 77 - 1


def test_plc_restart_under_a_live_link_is_a_discontinuity(fake_plc, link):
    source = AdsSource(link)
    fake_plc.produce(200)
    source.poll()
    fake_plc.restart()
    fake_plc.produce(30)
    batch = source.poll()
    assert batch.gaps == Gap.RESTART and batch.seq.tolist() == list(range(30))


def test_sink_writes_one_status_with_a_rising_heartbeat(fake_plc, link):
    sink = AdsSink(link)
    first = sink.write(SAFE, evaluated_seq=1234)
    second = sink.write(SAFE, evaluated_seq=1239)
    assert (first.heartbeat, second.heartbeat) == (1, 2)
    on_plc = decode_gateway_status(fake_plc.value(GATEWAY_STATUS))
    assert on_plc == second
    assert (on_plc.evaluated_seq, on_plc.safe_to_proceed, on_plc.anomaly) == (1239, True, False)
    assert on_plc.state == DetectorState.MONITORING
    assert fake_plc.value(GATEWAY_STATUS) == GATEWAY_STATUS_STRUCT.pack(2, 1239, 0, 1, 2, 0.25)


def test_heartbeat_skips_zero_on_wrap(fake_plc, link):
    sink = AdsSink(link, last_heartbeat=2**32 - 2)
    written = [(sink.write(SAFE, evaluated_seq=k)).heartbeat for k in range(3)]
    assert written == [2**32 - 1, 1, 2]
    assert decode_gateway_status(fake_plc.value(GATEWAY_STATUS)).heartbeat == 2


def test_only_whitelisted_symbols_can_be_written(fake_plc, link):
    link.connect()
    before = fake_plc.value("GVL_CDPR.bMayProceed")
    with pytest.raises(WriteNotAllowed, match="GVL_CDPR.bMayProceed is not writable"):
        link.write_symbol("GVL_CDPR.bMayProceed", b"\x01")
    with pytest.raises(WriteNotAllowed):
        link.write_symbol("GVL_CDPR.nSampleCount", bytes(4))
    assert fake_plc.value("GVL_CDPR.bMayProceed") == before
    assert link.connected  # a refused write is not a link failure


def test_final_verdict_is_not_safe(fake_plc, link):
    sink = AdsSink(link)
    sink.write(SAFE, evaluated_seq=50)
    final = sink.write_final_unsafe()
    assert fake_plc.value(GATEWAY_STATUS) == encode_gateway_status(final)
    on_plc = decode_gateway_status(fake_plc.value(GATEWAY_STATUS))
    assert on_plc.safe_to_proceed is False and on_plc.state == DetectorState.OFFLINE
    assert on_plc.evaluated_seq == 50 and on_plc.heartbeat == 2


def test_wrong_symbol_size_is_refused_at_connect(make_plc, plc_address):
    plc = make_plc(plc_address, ring_size=511 * 28).start()
    link = make_link(plc)
    try:
        with pytest.raises(PlcProtocolError, match="aTorqueBuffer: PLC symbol is 14308 bytes"):
            link.connect()
        assert not link.connected
    finally:
        link.close()


def test_plc_not_in_run_is_reported_and_recovered(fake_plc, link):
    source = AdsSource(link)
    fake_plc.produce(3)
    source.poll()
    fake_plc.handler.ads_state = constants.ADSSTATE_STOP
    with pytest.raises(PlcNotRunning, match="not RUN"):
        source.poll()
    assert not link.connected
    fake_plc.handler.ads_state = constants.ADSSTATE_RUN
    fake_plc.produce(2)
    time.sleep(link.seconds_until_retry())
    batch = source.poll()
    assert batch.seq.tolist() == [3, 4] and batch.gaps == Gap.NONE
    assert link.reconnects == 1


def test_online_change_recreates_the_session(fake_plc, link):
    source = AdsSource(link)
    fake_plc.produce(3)
    source.poll()
    fake_plc.online_change()
    with pytest.raises(PlcProtocolError, match="symbol version changed 1 -> 2"):
        source.poll()
    time.sleep(link.seconds_until_retry())
    fake_plc.produce(1)
    batch = source.poll()
    assert batch.seq.tolist() == [3] and link.reconnects == 1


def test_a_poll_with_new_samples_is_one_ads_request(fake_plc, link):
    source = AdsSource(link)
    fake_plc.produce(3)
    source.poll()
    fake_plc.handler.commands.clear()
    fake_plc.produce(5)
    batch = source.poll()
    # the sum read carries the symbol version; no ReadState while the count advances
    assert batch.seq.tolist() == [3, 4, 5, 6, 7]
    assert dict(fake_plc.handler.commands) == {constants.ADSCOMMAND_READWRITE: 1}


def test_a_poll_without_new_samples_asks_the_ads_state(fake_plc, link):
    source = AdsSource(link)
    fake_plc.produce(3)
    source.poll()
    fake_plc.handler.commands.clear()
    batch = source.poll()
    assert len(batch) == 0
    assert dict(fake_plc.handler.commands) == {constants.ADSCOMMAND_READWRITE: 1,
                                               constants.ADSCOMMAND_READSTATE: 1}


def test_a_plc_stopping_is_caught_at_the_first_poll_its_count_stands(fake_plc, link):
    source = AdsSource(link)
    fake_plc.produce(3)
    source.poll()
    fake_plc.produce(2)  # two more cycles, then the PLC leaves RUN: its count stops
    fake_plc.handler.ads_state = constants.ADSSTATE_STOP
    batch = source.poll()
    assert batch.seq.tolist() == [3, 4]  # taken while it ran
    with pytest.raises(PlcNotRunning, match="not RUN"):
        source.poll()
    assert not link.connected


def test_an_online_change_is_caught_by_the_handles_it_invalidates(fake_plc, link):
    # TwinCAT's port 851 leaves the symbol version alone on an online change; the
    # polled symbols are read by handle, and a handle it invalidated answers an error.
    source = AdsSource(link)
    fake_plc.produce(3)
    source.poll()
    fake_plc.invalidate_handles()
    fake_plc.produce(1)
    with pytest.raises(PlcProtocolError, match=r"sum read refused: GVL_CDPR.nSampleCount"):
        source.poll()
    assert not link.connected
    time.sleep(link.seconds_until_retry())
    fake_plc.produce(1)
    batch = source.poll()  # new session, new handles
    assert batch.seq.tolist() == [3, 4] and batch.gaps == Gap.NONE


def test_version_outside_the_sum_read_is_read_apart_only_if_required(
        make_plc, plc_address):
    plc = make_plc(plc_address, version_in_sum_read=False).start()
    auto, strict = make_link(plc), make_link(plc, check_symbol_version=True)
    try:
        for link, requests in ((auto, {constants.ADSCOMMAND_READWRITE: 1}),
                               (strict, {constants.ADSCOMMAND_READWRITE: 1,
                                         constants.ADSCOMMAND_READ: 1})):
            source = AdsSource(link)
            plc.produce(3)
            source.poll()
            plc.handler.commands.clear()
            plc.produce(1)
            assert len(source.poll()) == 1
            assert dict(plc.handler.commands) == requests
            link.close()
        source = AdsSource(strict)
        source.poll()
        plc.online_change()
        plc.produce(1)
        with pytest.raises(PlcProtocolError, match="symbol version changed 1 -> 2"):
            source.poll()
    finally:
        auto.close()
        strict.close()


def test_symbol_version_is_optional_unless_required(make_plc, plc_address):
    plc = make_plc(plc_address, serve_symbol_version=False).start()
    plc.produce(2)
    link = make_link(plc)
    try:
        batch = AdsSource(link).poll()  # auto: polls without it
        assert batch.seq.tolist() == [0, 1]
    finally:
        link.close()
    strict = make_link(plc, check_symbol_version=True)
    try:
        with pytest.raises(PlcProtocolError, match="refused"):
            strict.connect()
    finally:
        strict.close()


def test_backoff_refuses_fast_retries_without_touching_the_network(plc_address):
    # Nothing listens at this address: the connect fails, then the backoff holds.
    link = AdsLink(f"{plc_address}.1.1", plc_address, backoff=Backoff(1.0, 2.0, seed=0))
    try:
        with pytest.raises(PlcUnreachable):
            link.connect()
        started = time.monotonic()
        with pytest.raises(PlcUnreachable, match="next reconnect in"):
            link.connect()
        assert time.monotonic() - started < 0.1
    finally:
        link.close()


def test_backoff_doubles_to_its_bound_with_jitter():
    backoff = Backoff(0.1, 2.0, seed=3)
    delays = [backoff.next_delay_s() for _ in range(8)]
    steps = [0.1, 0.2, 0.4, 0.8, 1.6, 2.0, 2.0, 2.0]
    assert all(step / 2 <= d <= step for d, step in zip(delays, steps, strict=True))
    assert len(set(delays)) == len(delays)  # jittered
    backoff.reset()
    assert backoff.next_delay_s() <= 0.1


def test_dead_plc_is_unreachable_within_a_second_and_the_stream_resumes(
    make_plc, plc_address
):
    plc = make_plc(plc_address).start()
    link = make_link(plc)
    events = events_of(AdsSource(link), poll_interval_s=0.02)
    try:
        plc.produce(10)
        batch = next_event(events, SampleBatch)
        assert batch.seq.tolist() == list(range(10))
        plc.stop()
        stopped = time.monotonic()
        down = next_event(events, LinkDown, timeout_s=5)
        assert time.monotonic() - stopped < 1.0
        assert isinstance(down.error, PlcUnreachable)
        # The PLC comes back as a fresh run (counting from 0 again).
        plc = make_plc(plc_address)
        plc.dc_base += 12345
        plc.produce(4)
        plc.start()
        assert next_event(events, LinkUp).reconnects == 1
        batch = next_event(events, SampleBatch)
        assert batch.gaps == Gap.RESTART and batch.seq.tolist() == [0, 1, 2, 3]
    finally:
        link.close()
