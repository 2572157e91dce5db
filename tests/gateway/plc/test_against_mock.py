"""The PLC link against the real mock PLC (``cdpr-plc-mock serve`` in a subprocess).

Real ADS and OPC-UA over loopback TCP to another process; the mock replays a
recording, so every sample read must equal its row (REAL = float32).
"""

from __future__ import annotations

import asyncio
import time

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
    PlcUnreachable,
    SampleBatch,
)
from gateway.plc.opcua_source import TF6100_NAMESPACE_URI, OpcUaSource
from gateway.recordings import read_recording
from gateway.status import DetectorState, RobotStatus

plc_mock_process = pytest.importorskip("plc_mock.process")

pytestmark = pytest.mark.timeout(90)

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


def assert_rows_match(batches: list[SampleBatch], recording) -> np.ndarray:
    rows = read_recording(recording).torque.astype(np.float32)
    seq = np.concatenate([b.seq for b in batches]).astype(np.int64)
    torque = np.concatenate([b.torque_nm for b in batches])
    assert seq[0] == 0 and np.all(np.diff(seq) == 1), "samples missing or repeated"
    np.testing.assert_array_equal(torque, rows[seq].astype(np.float64))
    return seq


async def collect(events, until_s: float) -> list[SampleBatch]:
    batches = []
    deadline = time.monotonic() + until_s
    async for event in events:
        assert isinstance(event, SampleBatch), f"unexpected {event}"
        batches.append(event)
        if time.monotonic() > deadline:
            return batches


async def test_ads_reads_every_row_and_the_verdict_reads_back(recording):
    with start(recording, "--opcua-endpoint", OPCUA) as mock:
        link = AdsLink(mock.ams_net_id, mock.ip, mock.ams_port)
        source, sink = AdsSource(link), AdsSink(link)
        events = source.batches()
        try:
            batches = await collect(events, READ_S)
            seq = assert_rows_match(batches, recording)
            assert len(seq) > 100 * float(SPEED) * READ_S / 2
            assert sum(b.lost for b in batches) == 0
            assert [b.gaps for b in batches if b.gaps] == [Gap.START]
            assert all(b.at_stop and b.stop_id == 1 for b in batches)

            status = RobotStatus(anomaly=True, safe_to_proceed=False, relative_distance=1.75,
                                 state=DetectorState.MONITORING)
            written = await sink.write(status, evaluated_seq=int(seq[-1]))
        finally:
            await events.aclose()
            await link.aclose()
        # Read back through the mock's other side, its TF6100-style OPC-UA nodes.
        async with Client(mock.opcua_endpoint) as client:
            ns = await client.get_namespace_index(TF6100_NAMESPACE_URI)
            names = ["nHeartbeat", "nEvaluatedSeq", "bAnomaly", "bSafeToProceed", "eState",
                     "fRelDistance"]
            nodes = [client.get_node(f"ns={ns};s=GVL_CDPR.stGateway.{n}") for n in names]
            deadline = time.monotonic() + 5
            while (values := await client.read_values(nodes))[0] != written.heartbeat:
                assert time.monotonic() < deadline, f"stGateway never showed the write: {values}"
                await asyncio.sleep(0.02)
        assert values == [1, int(seq[-1]), True, False, 2, 1.75]


async def test_killed_mock_is_unreachable_within_a_second_and_reconnect_counts_the_restart(
    recording,
):
    mock = start(recording)
    link = AdsLink(mock.ams_net_id, mock.ip, mock.ams_port, backoff=Backoff(0.1, 0.5))
    events = AdsSource(link).batches()
    try:
        before = await collect(events, 1.0)
        last_seq_before = int(before[-1].seq[-1])
        mock.process.kill()  # SIGKILL: no goodbye on the socket beyond the kernel's
        killed = time.monotonic()
        async with asyncio.timeout(5):
            async for event in events:
                if isinstance(event, LinkDown):
                    break
        assert time.monotonic() - killed < 1.0
        assert isinstance(event.error, PlcUnreachable)
        mock.process.wait(5)

        mock = start(recording)
        async with asyncio.timeout(20):
            async for event in events:
                if isinstance(event, LinkUp):
                    break
        assert event.reconnects == 1
        async with asyncio.timeout(10):
            async for event in events:
                if isinstance(event, SampleBatch) and (len(event) or event.gaps):
                    break
        # The fresh run counts from 0 again: seen as a restart, never as continuity.
        assert event.gaps & Gap.RESTART, f"{event.gaps} after restart (last seq {last_seq_before})"
        assert event.discontinuity
    finally:
        await events.aclose()
        await link.aclose()
        mock.stop()


async def test_opcua_source_reads_every_row(recording):
    with start(recording, "--opcua-endpoint", OPCUA):
        source = OpcUaSource(OPCUA, poll_interval_s=0.05)
        events = source.batches()
        try:
            batches = await collect(events, READ_S)
        finally:
            await events.aclose()
            await source.aclose()
    seq = assert_rows_match(batches, recording)
    assert len(seq) > 100 * float(SPEED) * READ_S / 2
    assert sum(b.lost for b in batches) == 0
    assert [b.gaps for b in batches if b.gaps] == [Gap.START]
    assert all(b.at_stop and b.stop_id == 1 for b in batches)
