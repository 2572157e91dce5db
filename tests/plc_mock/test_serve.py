"""`cdpr-plc-mock serve` in a subprocess, read over real ADS/TCP with pyads."""

from __future__ import annotations

import asyncio
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pyads
import pytest

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.task import dc_time_100ns
from tools.waiting import wait_until

from .conftest import TORQUE_ATOL_NM

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SAMPLE = struct.Struct("<IQ4f")  # ST_TorqueSample, docs/INTERFACES.md section 3
RING = 512
RING_TYPE = pyads.PLCTYPE_BYTE * (RING * SAMPLE.size)


def symbol_entry(plc: pyads.Connection, name: str) -> pyads.structs.SAdsSymbolEntry:
    """ADS symbol info (size, index group/offset, type) as any ADS client gets it."""
    return plc.read_write(pyads.constants.ADSIGRP_SYM_INFOBYNAMEEX, 0,
                          pyads.structs.SAdsSymbolEntry, name, pyads.PLCTYPE_STRING)


def sample_count(plc: pyads.Connection) -> int:
    return plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)


def read_ring(plc: pyads.Connection) -> list[tuple]:
    raw = bytes(plc.read_by_name("GVL_CDPR.aTorqueBuffer", RING_TYPE))
    return [SAMPLE.unpack_from(raw, SAMPLE.size * i) for i in range(RING)]


def collect_samples(plc: pyads.Connection, mock, rows: int, timeout_s: float) -> dict[int, tuple]:
    """Every sample 0..rows-1 read back from the ring, by nSeq (stops early if the mock exits)."""
    samples: dict[int, tuple] = {}
    deadline = time.monotonic() + timeout_s
    while len(samples) < rows and time.monotonic() < deadline:
        try:
            count = sample_count(plc)
            ring = read_ring(plc)
        except pyads.ADSError:
            if mock.process.poll() is not None:
                break  # the recording ended and the mock exited
            raise
        for k in range(max(0, count - RING), min(count, rows)):
            slot = ring[k % RING]
            if slot[0] == k:
                samples[k] = slot
        time.sleep(0.02)
    return samples


def assert_torques(values, expected: np.ndarray, what: str = "") -> None:
    np.testing.assert_allclose(np.float32(values), expected, rtol=0, atol=TORQUE_ATOL_NM,
                               err_msg=what)


def assert_rows_match(samples: dict[int, tuple], reported: np.ndarray, dc_start: int) -> None:
    """``reported``: the recording's torques as the drives report them (mock_plc_as_reported)."""
    for k, (seq, dc_time, *values) in samples.items():
        assert seq == k
        assert dc_time == dc_start + k * 100_000, f"nDcTime of sample {k}"
        assert_torques(values, reported[k], f"torques of sample {k}")


@pytest.mark.parametrize("mode", [["--no-program"], []], ids=["no-program", "program"])
def test_ring_holds_every_row_in_order_across_wraparound(mode, mock_plc_recording,
                                                         mock_plc_start, mock_plc_connect,
                                                         mock_plc_as_reported):
    recording = mock_plc_recording(1300)
    mock = mock_plc_start(["--recording", str(recording.path), "--speed", "10", *mode])
    plc = mock_plc_connect(mock)
    samples = collect_samples(plc, mock, 1300, timeout_s=30)
    assert sorted(samples) == list(range(1300)), "gaps in the samples read back"
    assert_rows_match(samples, mock_plc_as_reported(plc, recording.torque),
                      dc_time_100ns(recording.start))
    assert mock.wait(10) == 0
    assert "SUMMARY cycles=1300" in mock.output()


def test_too_slow_for_the_speed_says_so(mock_plc_recording, mock_plc_start):
    recording = mock_plc_recording(3000)
    mock = mock_plc_start(["--recording", str(recording.path), "--speed", "100000",
                           "--linger", "0"])
    assert mock.wait(30) == 0
    assert "WARNING: plc-mock too slow for --speed 100000" in "".join(mock.stderr_lines)
    summary = "".join(mock.stdout_lines)
    assert "SUMMARY cycles=3000" in summary and "WARNING: too slow for --speed 100000" in summary


def test_struct_layouts_match_interfaces(mock_plc_recording, mock_plc_start, mock_plc_connect,
                                        mock_plc_as_reported):
    recording = mock_plc_recording(3000)
    mock = mock_plc_start(["--recording", str(recording.path), "--no-program"])
    plc = mock_plc_connect(mock)
    sizes = {name: symbol_entry(plc, name).size for name in (
        "GVL_CDPR.aTorqueBuffer", "GVL_CDPR.nSampleCount", "GVL_CDPR.bAtStop",
        "GVL_CDPR.nStopId", "GVL_CDPR.stGateway", "GVL_CDPR.bMayProceed",
        "GVL_CDPR.eGateReason")}
    assert sizes == {"GVL_CDPR.aTorqueBuffer": 512 * 28, "GVL_CDPR.nSampleCount": 4,
                     "GVL_CDPR.bAtStop": 1, "GVL_CDPR.nStopId": 2, "GVL_CDPR.stGateway": 16,
                     "GVL_CDPR.bMayProceed": 1, "GVL_CDPR.eGateReason": 2}
    # ST_TorqueSample: one element, decoded with the documented layout.
    wait_until(lambda: sample_count(plc) > 3, 10, "three samples")
    raw = bytes(plc.read_by_name("GVL_CDPR.aTorqueBuffer[2]", pyads.PLCTYPE_BYTE * 28))
    seq, dc_time, *values = SAMPLE.unpack(raw)
    assert (seq, dc_time) == (2, dc_time_100ns(recording.start) + 2 * 100_000)
    assert_torques(values, mock_plc_as_reported(plc, recording.torque[2:3])[0])
    assert plc.read_by_name("GVL_CDPR.aTorqueBuffer[2].nSeq", pyads.PLCTYPE_UDINT) == 2
    ring = symbol_entry(plc, "GVL_CDPR.aTorqueBuffer")  # the same bytes by index group/offset
    assert bytes(plc.read(ring.iGroup, ring.iOffs + 2 * 28, pyads.PLCTYPE_BYTE * 28)) == raw
    # ST_GatewayStatus: one 16-byte write, members read back one by one.
    status = GATEWAY_STATUS_STRUCT.pack(7, 123, True, False, 3, 0.75)
    assert len(status) == 16
    plc.write_by_name("GVL_CDPR.stGateway", status, pyads.PLCTYPE_BYTE * 16)
    member = {"nHeartbeat": (pyads.PLCTYPE_UDINT, 7), "nEvaluatedSeq": (pyads.PLCTYPE_UDINT, 123),
              "bAnomaly": (pyads.PLCTYPE_BOOL, True), "bSafeToProceed": (pyads.PLCTYPE_BOOL, False),
              "eState": (pyads.PLCTYPE_INT, 3), "fRelDistance": (pyads.PLCTYPE_REAL, 0.75)}
    for name, (plc_type, expected) in member.items():
        assert plc.read_by_name(f"GVL_CDPR.stGateway.{name}", plc_type) == expected, name
    offsets = {name: symbol_entry(plc, f"GVL_CDPR.stGateway.{name}").iOffs for name in member}
    base = symbol_entry(plc, "GVL_CDPR.stGateway").iOffs
    assert {n: o - base for n, o in offsets.items()} == {
        "nHeartbeat": 0, "nEvaluatedSeq": 4, "bAnomaly": 8, "bSafeToProceed": 9, "eState": 10,
        "fRelDistance": 12}
    assert bytes(plc.read_by_name("GVL_CDPR.stGateway", pyads.PLCTYPE_BYTE * 16)) == status
    # While a recording replays the platform rests at stop 1.
    assert plc.read_by_name("GVL_CDPR.bAtStop", pyads.PLCTYPE_BOOL) is True
    assert plc.read_by_name("GVL_CDPR.nStopId", pyads.PLCTYPE_UINT) == 1


def test_only_the_gateway_status_is_writable(mock_plc_recording, mock_plc_start,
                                             mock_plc_connect):
    recording = mock_plc_recording(3000)
    mock = mock_plc_start(["--recording", str(recording.path), "--no-program"])
    plc = mock_plc_connect(mock)
    for name, plc_type, value in [("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT, 0),
                                  ("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL, True),
                                  ("GVL_IO.aiTorqueRaw", pyads.PLCTYPE_INT * 4, [0] * 4),
                                  ("GVL_IO.fMotorTorqueConstant", pyads.PLCTYPE_REAL, 1.0)]:
        with pytest.raises(pyads.ADSError) as refused:
            plc.write_by_name(name, value, plc_type)
        assert refused.value.err_code == 0x704, name
    with pytest.raises(pyads.ADSError) as unknown:
        plc.read_by_name("GVL_CDPR.nNoSuchSymbol", pyads.PLCTYPE_UDINT)
    assert unknown.value.err_code == 0x710
    plc.write_by_name("GVL_CDPR.stGateway.nHeartbeat", 5, pyads.PLCTYPE_UDINT)
    assert plc.read_by_name("GVL_CDPR.stGateway.nHeartbeat", pyads.PLCTYPE_UDINT) == 5
    plc.write_by_name("GVL_IO.bReset", True, pyads.PLCTYPE_BOOL)  # the operator's button
    assert plc.read_by_name("GVL_IO.bReset", pyads.PLCTYPE_BOOL) is True
    # Sum write: each sub-write answered on its own; sum read: one snapshot.
    errors = plc.write_list_by_name({"GVL_CDPR.stGateway.nEvaluatedSeq": 9,
                                     "GVL_CDPR.nStopId": 3})
    assert errors == {"GVL_CDPR.stGateway.nEvaluatedSeq": "no error",
                      "GVL_CDPR.nStopId": "reading/writing not permitted"}
    values = plc.read_list_by_name(["GVL_CDPR.stGateway.nEvaluatedSeq", "GVL_CDPR.nStopId",
                                    "GVL_CDPR.bAtStop"])
    assert values == {"GVL_CDPR.stGateway.nEvaluatedSeq": 9, "GVL_CDPR.nStopId": 1,
                      "GVL_CDPR.bAtStop": True}
    assert plc.read_state()[0] == pyads.ADSSTATE_RUN
    names = {symbol.name for symbol in plc.get_all_symbols()}
    assert {"GVL_CDPR.aTorqueBuffer", "GVL_CDPR.stGateway", "GVL_CDPR.bMayProceed"} <= names


def test_loop_keeps_counting_and_replays_from_row_zero(mock_plc_recording, mock_plc_start,
                                                       mock_plc_connect, mock_plc_as_reported):
    recording = mock_plc_recording(100)
    mock = mock_plc_start(["--recording", str(recording.path), "--speed", "10", "--loop",
                           "--no-program"])
    plc = mock_plc_connect(mock)
    count = wait_until(lambda: (n := sample_count(plc)) > 250 and n, 20, "250 samples")
    ring = read_ring(plc)
    reported = mock_plc_as_reported(plc, recording.torque)
    newest = count - 1
    for k in range(newest - 200, newest + 1):
        slot = ring[k % RING]
        if slot[0] == k:  # not yet overwritten
            assert_torques(slot[2:], reported[k % 100])
    assert mock.process.poll() is None, "a looping mock must not stop at the end"


def test_sigterm_stops_promptly_and_frees_the_port(mock_plc_recording, mock_plc_start):
    recording = mock_plc_recording(3000)
    mock = mock_plc_start(["--recording", str(recording.path), "--no-program"])
    started = time.monotonic()
    mock.process.send_signal(signal.SIGTERM)
    assert mock.wait(5) == 0
    assert time.monotonic() - started < 1.0
    summary = next(line for line in mock.stdout_lines if line.startswith("SUMMARY"))
    assert "lateness_ms median=" in summary and "overruns=" in summary
    again = mock_plc_start(["--recording", str(recording.path), "--no-program"], ip=mock.ip)
    again.process.send_signal(signal.SIGINT)
    assert again.wait(5) == 0


def test_two_mocks_serve_side_by_side(mock_plc_recording, mock_plc_start, mock_plc_connect,
                                      mock_plc_as_reported):
    first = mock_plc_recording(600, seed=1, name="first.csv")
    second = mock_plc_recording(600, seed=2, name="second.csv")
    # --linger: the first keeps serving its ring while the second starts (seconds under load)
    mocks = [mock_plc_start(["--recording", str(r.path), "--speed", "5", "--no-program",
                             "--linger", "60"])
             for r in (first, second)]
    assert mocks[0].ip != mocks[1].ip
    plcs = [mock_plc_connect(m) for m in mocks]
    for plc in plcs:
        wait_until(lambda plc=plc: sample_count(plc) > 300, 20, "300 samples")
    for plc, recording in zip(plcs, (first, second), strict=True):
        ring = read_ring(plc)
        reported = mock_plc_as_reported(plc, recording.torque)
        for k in range(100, 300):
            assert ring[k][0] == k
            assert_torques(ring[k][2:], reported[k])


_OTHER_CLIENT = """
import sys, pyads
plc = pyads.Connection(sys.argv[1], 851, sys.argv[2])
plc.open()
counts = [plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT) for _ in range(200)]
assert counts == sorted(counts) and counts[-1] > counts[0], counts
print(counts[-1])
"""


def test_several_clients_at_once(mock_plc_recording, mock_plc_start, mock_plc_connect):
    recording = mock_plc_recording(3000)
    mock = mock_plc_start(["--recording", str(recording.path), "--no-program"])
    others = [subprocess.Popen([sys.executable, "-c", _OTHER_CLIENT, mock.ams_net_id, mock.ip],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
              for _ in range(2)]
    plc = mock_plc_connect(mock)
    mine = [sample_count(plc) for _ in range(200)]
    assert mine == sorted(mine)
    for other in others:
        out, err = other.communicate(timeout=30)
        assert other.returncode == 0, err
        assert int(out) > 0


def test_opcua_reads_equal_ads_reads(mock_plc_recording, mock_plc_start, mock_plc_connect):
    from asyncua import Client, ua

    from plc_mock.opcua_server import NAMESPACE_URI

    recording = mock_plc_recording(3000)
    port = 4841 + np.random.default_rng().integers(0, 50)
    mock = mock_plc_start(["--recording", str(recording.path), "--no-program",
                           "--opcua-endpoint", "opc.tcp://{ip}:" + str(port)])
    assert mock.opcua_endpoint is not None
    plc = mock_plc_connect(mock)
    status = GATEWAY_STATUS_STRUCT.pack(41, 17, False, True, 2, 0.5)
    plc.write_by_name("GVL_CDPR.stGateway", status, pyads.PLCTYPE_BYTE * 16)
    wait_until(lambda: sample_count(plc) > 20, 10, "20 samples")
    element = bytes(plc.read_by_name("GVL_CDPR.aTorqueBuffer[10]", pyads.PLCTYPE_BYTE * 28))
    seq, dc_time, *torques = SAMPLE.unpack(element)

    async def read_opcua() -> dict:
        async with Client(mock.opcua_endpoint) as client:
            index = await client.get_namespace_index(NAMESPACE_URI)

            async def value(path: str):
                return (await client.get_node(f"ns={index};s={path}").read_data_value()).Value

            # The OPC-UA side refreshes every 20 ms: wait until it shows the write.
            deadline = time.monotonic() + 5
            while (await value("GVL_CDPR.stGateway.nHeartbeat")).Value != 41:
                assert time.monotonic() < deadline, "OPC-UA never showed the ADS write"
                await asyncio.sleep(0.02)
            before = sample_count(plc)
            count = (await value("GVL_CDPR.nSampleCount")).Value
            after = sample_count(plc)
            return {
                "count": (before, count, after),
                "heartbeat": (await value("GVL_CDPR.stGateway.nHeartbeat")).Value,
                "seq": (await value("GVL_CDPR.stGateway.nEvaluatedSeq")).Value,
                "safe": (await value("GVL_CDPR.stGateway.bSafeToProceed")).Value,
                "state": (await value("GVL_CDPR.stGateway.eState")).Value,
                "distance": await value("GVL_CDPR.stGateway.fRelDistance"),
                "element": [(await value(f"GVL_CDPR.aTorqueBuffer[10].{m}")).Value
                            for m in ("nSeq", "nDcTime")],
                "torque": await value("GVL_CDPR.aTorqueBuffer[10].afTorque"),
                "at_stop": (await value("GVL_CDPR.bAtStop")).Value,
                "stop_id": (await value("GVL_CDPR.nStopId")).Value,
            }

    seen = asyncio.run(read_opcua())
    before, count, after = seen["count"]
    assert before - 5 <= count <= after  # at most a refresh period (2 cycles) behind
    assert (seen["heartbeat"], seen["seq"], seen["safe"], seen["state"]) == (41, 17, True, 2)
    assert seen["distance"].VariantType == ua.VariantType.Float
    assert seen["distance"].Value == 0.5
    assert seen["element"] == [seq, dc_time]
    assert seen["torque"].VariantType == ua.VariantType.Float
    assert seen["torque"].Value == pytest.approx(torques, abs=0)
    assert (seen["at_stop"], seen["stop_id"]) == (True, 1)


def _serve_error(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plc_mock", "serve", *args],
                          capture_output=True, text=True, timeout=60)


def test_bad_arguments_give_one_line_errors(mock_plc_recording, mock_plc_start, tmp_path):
    missing = _serve_error("--recording", str(tmp_path / "nope.csv"), "--ip", "127.0.0.251")
    assert missing.returncode != 0
    assert f"recording {tmp_path / 'nope.csv'} not found" in missing.stderr
    unknown = _serve_error("--scenario", "no-such-thing", "--ip", "127.0.0.251")
    assert unknown.returncode != 0
    assert "unknown scenario 'no-such-thing'" in unknown.stderr and "calm" in unknown.stderr
    recording = mock_plc_recording(3000)
    bad_speed = _serve_error("--recording", str(recording.path), "--speed", "0")
    assert bad_speed.returncode != 0 and "--speed must be a positive number" in bad_speed.stderr
    bad_ip = _serve_error("--recording", str(recording.path), "--ip", "127.0.0.300")
    assert bad_ip.returncode != 0 and "is not an IPv4 address" in bad_ip.stderr
    for result in (missing, unknown, bad_speed, bad_ip):
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    running = mock_plc_start(["--recording", str(recording.path), "--no-program"])
    in_use = _serve_error("--recording", str(recording.path), "--no-program", "--ip", running.ip)
    assert in_use.returncode != 0
    assert f"cannot serve ADS {running.ip}:48898" in in_use.stderr
    assert len(in_use.stderr.strip().splitlines()) == 1, in_use.stderr


def test_scenario_is_simulated_on_the_fly_like_simulate(mock_plc_start, mock_plc_connect,
                                                        mock_plc_as_reported):
    from plc_mock.cli import _SIMULATED_START
    from plc_mock.simulator import simulate

    expected = simulate("gust-cycles", seed=3, hours=0.02).torque_nm
    mock = mock_plc_start(["--scenario", "gust-cycles", "--hours", "0.02", "--seed", "3",
                           "--speed", "10", "--no-program"])
    plc = mock_plc_connect(mock)
    samples = collect_samples(plc, mock, 700, timeout_s=20)
    assert sorted(samples) == list(range(700)), "gaps in the samples read back"
    assert_rows_match(samples, mock_plc_as_reported(plc, expected),
                      dc_time_100ns(_SIMULATED_START))


def test_project_runs_a_copy_of_the_st_with_its_own_tuning(mock_plc_recording, mock_plc_start,
                                                           mock_plc_connect, tmp_path):
    import shutil

    from plc_mock.plc import DEFAULT_PROJECT_DIR

    project = tmp_path / "tuned"
    shutil.copytree(DEFAULT_PROJECT_DIR, project)
    gvl = project / "CDPR" / "GVLs" / "GVL_Config.TcGVL"
    source = gvl.read_text(encoding="utf-8")
    assert "tMinSafeTime      : TIME := T#2S;" in source
    gvl.write_text(source.replace("tMinSafeTime      : TIME := T#2S;",
                                  "tMinSafeTime      : TIME := T#7S;"), encoding="utf-8")
    recording = mock_plc_recording(3000)
    tuned = mock_plc_connect(mock_plc_start(["--recording", str(recording.path),
                                             "--project", str(project)]))
    assert tuned.read_by_name("GVL_Config.tMinSafeTime", pyads.PLCTYPE_TIME) == 7000
    default = mock_plc_connect(mock_plc_start(["--recording", str(recording.path)]))
    assert default.read_by_name("GVL_Config.tMinSafeTime", pyads.PLCTYPE_TIME) == 2000

    missing = _serve_error("--recording", str(recording.path), "--project",
                           str(tmp_path / "nowhere"), "--ip", "127.0.0.251")
    assert missing.returncode != 0
    assert f"--project {tmp_path / 'nowhere'}: no such folder" in missing.stderr
    broken = tmp_path / "broken"
    shutil.copytree(DEFAULT_PROJECT_DIR, broken)
    (broken / "CDPR" / "GVLs" / "GVL_Config.TcGVL").write_text(
        source.replace("T#2S;", "T#2S"), encoding="utf-8")  # a missing semicolon
    bad = _serve_error("--recording", str(recording.path), "--project", str(broken),
                       "--ip", "127.0.0.251")
    assert bad.returncode != 0 and "GVL_Config.TcGVL" in bad.stderr, bad.stderr
