"""The PLC link against the real mock PLC (``cdpr-plc-mock serve`` in a subprocess).

Real ADS and OPC-UA over loopback TCP to another process; the mock replays a
recording, so every sample read must equal its row as the drives report it (an
EL7211 INT scaled back to N·m, REAL = float32).
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from asyncua import Client

from gateway.plc import (
    AdsLink,
    AdsSink,
    AdsSource,
    Backoff,
    Gap,
    LinkDown,
    LinkUp,
    PlcProtocolError,
    PlcUnreachable,
    SampleBatch,
)
from gateway.plc.opcua_source import TF6100_NAMESPACE_URI, OpcUaSource
from gateway.recordings import read_recording
from gateway.status import DetectorState, RobotStatus
from tools.source_events import collect_batches, events_of, next_event

plc_mock_process = pytest.importorskip("plc_mock.process")

pytestmark = [pytest.mark.slow, pytest.mark.timeout(90)]

IP = "127.0.0.77"
OPCUA = f"opc.tcp://{IP}:4877"
SPEED = "8"
READ_S = 2.0


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 60 s simulated recording (long enough to outlast every test at 8x)."""
    import subprocess
    import sys

    path = tmp_path_factory.mktemp("plc") / "calm.csv"
    subprocess.run(
        [sys.executable, "-m", "plc_mock", "simulate", "--scenario", "calm", "--out",
         str(path), "--hours", str(60 / 3600), "--seed", "5"],
        check=True, capture_output=True, timeout=60,
    )
    return path


def start(recording, *extra):
    return plc_mock_process.start_mock(
        ["--recording", str(recording), "--speed", SPEED, "--no-program", "--ip", IP, *extra]
    )


def as_the_drives_report(torque: np.ndarray) -> np.ndarray:
    """The recording's torques sent as the EL7211 INT and scaled back (what the mock's ring
    holds), with the motor data of the ST sources."""
    from plc_mock.plc import DEFAULT_PROJECT_DIR
    from plc_mock.replay import TorqueScale
    from plc_mock.st import load_project

    scale = TorqueScale.of(load_project(DEFAULT_PROJECT_DIR).instantiate(programs=[]))
    return np.float32([[scale.newton_metres(scale.counts(v)) for v in row] for row in torque])


def assert_rows_match(batches: list[SampleBatch], recording) -> np.ndarray:
    rows = as_the_drives_report(read_recording(recording).torque)
    seq = np.concatenate([b.seq for b in batches]).astype(np.int64)
    torque = np.concatenate([b.torque_nm for b in batches])
    assert seq[0] == 0 and np.all(np.diff(seq) == 1), "samples missing or repeated"
    np.testing.assert_array_equal(torque, rows[seq].astype(np.float64))
    return seq


def test_ads_and_opcua_read_every_row_and_the_verdict_reads_back(recording):
    with start(recording, "--opcua-endpoint", OPCUA) as mock:
        link = AdsLink(mock.ams_net_id, mock.ip, mock.ams_port)
        source, sink = AdsSource(link), AdsSink(link)
        ua_source = OpcUaSource(mock.opcua_endpoint, poll_interval_s=0.05)
        try:
            # Both sources at once: the mock serves several clients, as a CX does.
            with ThreadPoolExecutor(2) as pool:
                ads_read = pool.submit(collect_batches, events_of(source), READ_S)
                ua_read = pool.submit(collect_batches, events_of(ua_source), READ_S)
                batches, ua_batches = ads_read.result(), ua_read.result()
            for got in (batches, ua_batches):
                seq = assert_rows_match(got, recording)
                assert len(seq) > 100 * float(SPEED) * READ_S / 2
                assert sum(b.lost for b in got) == 0
                assert [b.gaps for b in got if b.gaps] == [Gap.START]
                assert all(b.at_stop and b.stop_id == 1 for b in got)

            seq = np.concatenate([b.seq for b in batches])
            status = RobotStatus(anomaly=True, safe_to_proceed=False, relative_distance=1.75,
                                 state=DetectorState.MONITORING)
            written = sink.write(status, evaluated_seq=int(seq[-1]))

            wrong_namespace = OpcUaSource(mock.opcua_endpoint, namespace_uri="urn:not-a-plc")
            with pytest.raises(PlcProtocolError, match="namespace 'urn:not-a-plc' not served"):
                wrong_namespace.poll()
            assert not wrong_namespace.connected
            wrong_namespace.close()
        finally:
            ua_source.close()
            link.close()
        asyncio.run(_assert_written_reads_back(mock.opcua_endpoint, written, seq))


async def _assert_written_reads_back(endpoint, written, seq) -> None:
    # Read back through the mock's other side, its TF6100-style OPC-UA nodes.
    async with Client(endpoint) as client:
        ns = await client.get_namespace_index(TF6100_NAMESPACE_URI)
        names = ["nHeartbeat", "nEvaluatedSeq", "bAnomaly", "bSafeToProceed", "eState",
                 "fRelDistance"]
        nodes = [client.get_node(f"ns={ns};s=GVL_CDPR.stGateway.{n}") for n in names]
        deadline = time.monotonic() + 5
        while (values := await client.read_values(nodes))[0] != written.heartbeat:
            assert time.monotonic() < deadline, f"stGateway never showed the write: {values}"
            await asyncio.sleep(0.02)
    assert values == [1, int(seq[-1]), True, False, 2, 1.75]


def test_killed_mock_is_unreachable_within_a_second_and_reconnect_counts_the_restart(
    recording,
):
    mock = start(recording)
    link = AdsLink(mock.ams_net_id, mock.ip, mock.ams_port, backoff=Backoff(0.1, 0.5))
    events = events_of(AdsSource(link))
    try:
        before = collect_batches(events, 1.0)
        last_seq_before = int(before[-1].seq[-1])
        mock.process.kill()  # SIGKILL: no goodbye on the socket beyond the kernel's
        killed = time.monotonic()
        down = next_event(events, LinkDown, timeout_s=5)
        assert time.monotonic() - killed < 1.0
        assert isinstance(down.error, PlcUnreachable)
        mock.process.wait(5)

        mock = start(recording)
        assert next_event(events, LinkUp, timeout_s=20).reconnects == 1
        batch = next_event(events, SampleBatch)
        # The fresh run counts from 0 again: seen as a restart, never as continuity.
        assert batch.gaps & Gap.RESTART, f"{batch.gaps} after restart (last seq {last_seq_before})"
        assert batch.discontinuity
    finally:
        link.close()
        mock.stop()


def test_opcua_source_without_a_server_is_unreachable_and_backs_off():
    source = OpcUaSource("opc.tcp://127.0.0.78:4878", request_timeout_s=0.5,
                         backoff=Backoff(1.0, 2.0, seed=0))
    started = time.monotonic()
    with pytest.raises(PlcUnreachable, match="connect"):
        source.poll()
    assert time.monotonic() - started < 2.0
    with pytest.raises(PlcUnreachable, match="next reconnect in"):
        source.poll()
    source.close()
