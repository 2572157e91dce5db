"""PLC link latencies: one ADS sum read vs two reads per poll, the full poll, the write.

Against the mock PLC (``cdpr-plc-mock serve --scenario calm --no-program``,
a separate process, real ADS over loopback TCP). If the mock cannot start,
against pyads's own AdsTestServer in a subprocess holding GVL_CDPR-like
variables, and the result says so.

Variants, each timed per call with ``time.perf_counter`` in the calling thread:

- ``sum_read``: one ADS sum read (ADSIGRP_SUMUP_READ) of nSampleCount,
  aTorqueBuffer, bAtStop, nStopId (and the symbol version when served):
  what the gateway does.
- ``two_reads``: nSampleCount first, then aTorqueBuffer (two requests).
- ``four_reads``: the same plus bAtStop and nStopId, what a poll without sum
  read really needs.
- ``read_state``: the ADS ReadState liveness check (the gateway asks it only
  after a poll whose count did not move).
- ``poll``: ``AdsSource.poll()`` end to end (sum read by handle -> decode ->
  gap accounting).
- ``write``: ``AdsSink.write()`` of ST_GatewayStatus by handle.
- ``cpu``: process CPU share while one robot's source and sink run as the
  runtime drives them (the mock PLC, another process, is not counted).

``python -m benchmarks plc_link``.
"""

from __future__ import annotations

import ctypes
import statistics
import subprocess
import sys
import time

import numpy as np

IP = "127.0.0.79"
CALLS_PER_RUN = 300
RUNS = 3
CPU_WINDOW_S = 10.0


def _serve_testserver(ip: str) -> None:
    """Child process: pyads AdsTestServer with GVL_CDPR-like variables until stdin closes."""
    import struct

    from pyads import constants
    from pyads.testserver import AdsTestServer, AdvancedHandler, PLCVariable

    from gateway.plc.layout import SYMBOL_SIZES

    handler = AdvancedHandler()
    for name, size in SYMBOL_SIZES.items():
        handler.add_variable(PLCVariable(name, bytes(size), constants.ADST_BIGTYPE, "BYTE"))
    handler.add_variable(PLCVariable("SymbolVersion", b"\x01", constants.ADST_UINT8, "USINT",
                                     index_group=constants.ADSIGRP_SYM_VERSION, index_offset=0))
    count = next(v for v in handler._data.values() if v.name.endswith("nSampleCount"))
    count.value = struct.pack("<I", 1)
    server = AdsTestServer(handler=handler, ip_address=ip, logging=False)
    server.start()
    print("READY", flush=True)
    sys.stdin.read()
    server.close()


class _Target:
    """The ADS server being measured, in its own process."""

    def __init__(self) -> None:
        self.description = ""
        self._mock = None
        self._process: subprocess.Popen | None = None

    def __enter__(self) -> _Target:
        try:
            from plc_mock.process import start_mock

            self._mock = start_mock(["--scenario", "calm", "--no-program", "--ip", IP])
            self.description = "mock PLC (cdpr-plc-mock serve --scenario calm --no-program)"
        except Exception as error:  # the mock is optional for this benchmark
            self._process = subprocess.Popen(
                [sys.executable, "-m", "benchmarks.bench_plc_link", "--serve", IP],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            self._process.stdout.readline()
            self.description = (
                f"pyads AdsTestServer in a subprocess (mock not available: "
                f"{type(error).__name__})"
            )
        return self

    def __exit__(self, *exc) -> None:
        if self._mock is not None:
            self._mock.stop()
        if self._process is not None:
            self._process.stdin.close()
            self._process.wait(10)


def _summary(samples_s: list[list[float]]) -> dict:
    """Median over runs of each run's median and p99, in ms."""
    medians = [float(np.median(run)) * 1e3 for run in samples_s]
    p99s = [float(np.percentile(run, 99)) * 1e3 for run in samples_s]
    return {"median_ms": round(statistics.median(medians), 3),
            "p99_ms": round(statistics.median(p99s), 3),
            "runs": len(samples_s), "calls_per_run": len(samples_s[0])}


def _time_calls(fn, calls: int) -> list[float]:
    times = []
    for _ in range(calls):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return times


def _raw_variants() -> dict:
    """sum_read vs two_reads vs read_state with a bare pyads Connection."""
    import pyads
    from pyads import constants
    from pyads.structs import SAdsSumRequest, SAdsSymbolEntry

    from gateway.plc.layout import AT_STOP, SAMPLE_COUNT, STOP_ID, SYMBOL_SIZES, TORQUE_BUFFER

    connection = pyads.Connection(f"{IP}.1.1", 851, IP)
    connection.open()
    connection.set_timeout(2000)
    try:
        entries = {
            name: connection.read_write(constants.ADSIGRP_SYM_INFOBYNAMEEX, 0, SAdsSymbolEntry,
                                        name, pyads.PLCTYPE_STRING)
            for name in (SAMPLE_COUNT, TORQUE_BUFFER, AT_STOP, STOP_ID)
        }
        requests = [(e.iGroup, e.iOffs, SYMBOL_SIZES[n]) for n, e in entries.items()]
        sum_request = (SAdsSumRequest * len(requests))()
        for slot, (group, offset, size) in zip(sum_request, requests, strict=True):
            slot.iGroup, slot.iOffset, slot.size = group, offset, size
        ring_type = ctypes.c_ubyte * SYMBOL_SIZES[TORQUE_BUFFER]
        count, ring = entries[SAMPLE_COUNT], entries[TORQUE_BUFFER]

        def sum_read():
            connection.read_write(constants.ADSIGRP_SUMUP_READ, len(sum_request), None,
                                  sum_request, None, check_length=False)

        def two_reads():
            connection.read(count.iGroup, count.iOffs, pyads.PLCTYPE_UDINT)
            connection.read(ring.iGroup, ring.iOffs, ring_type, return_ctypes=True)

        at_stop, stop_id = entries[AT_STOP], entries[STOP_ID]

        def four_reads():
            two_reads()
            connection.read(at_stop.iGroup, at_stop.iOffs, pyads.PLCTYPE_BOOL)
            connection.read(stop_id.iGroup, stop_id.iOffs, pyads.PLCTYPE_UINT)

        variants = {"sum_read": sum_read, "two_reads": two_reads, "four_reads": four_reads,
                    "read_state": connection.read_state}
        result = {}
        for name, fn in variants.items():
            for _ in range(20):
                fn()  # warm up
            result[name] = _summary([_time_calls(fn, CALLS_PER_RUN) for _ in range(RUNS)])
        return result
    finally:
        connection.close()


def _gateway_calls() -> dict:
    from gateway.plc import AdsLink, AdsSink, AdsSource
    from gateway.status import DetectorState, RobotStatus

    link = AdsLink(f"{IP}.1.1", IP, request_timeout_s=2.0)
    source, sink = AdsSource(link), AdsSink(link)
    status = RobotStatus(anomaly=False, safe_to_proceed=False, relative_distance=0.5,
                         state=DetectorState.CALIBRATING)
    try:
        source.poll()
        result = {}
        for name, call in (("poll", source.poll),
                           ("write", lambda: sink.write(status, evaluated_seq=1))):
            runs = []
            for _ in range(RUNS):
                times = []
                for _ in range(CALLS_PER_RUN):
                    started = time.perf_counter()
                    call()
                    times.append(time.perf_counter() - started)
                runs.append(times)
            result[name] = _summary(runs)
        return result
    finally:
        link.close()


def _link_cpu(duration_s: float = CPU_WINDOW_S) -> dict:
    """CPU share of this process while one robot's link runs as the runtime's job drives
    it: a poll every 50 ms (PollSchedule) and an AdsSink.write() after every second one."""
    from gateway.plc import AdsLink, AdsSink, AdsSource, PollSchedule, SampleBatch
    from gateway.status import RobotStatus

    link = AdsLink(f"{IP}.1.1", IP, request_timeout_s=2.0)
    schedule, sink = PollSchedule(AdsSource(link), 0.05), AdsSink(link)
    samples = polls = 0

    def drive(for_s: float) -> None:
        nonlocal samples, polls
        end_s = time.monotonic() + for_s
        while time.monotonic() < end_s:
            time.sleep(max(0.0, schedule.next_poll_s - time.monotonic()))
            samples += sum(len(e) for e in schedule.poll() if isinstance(e, SampleBatch))
            polls += 1
            if polls % 2 == 0:
                sink.write(RobotStatus(), evaluated_seq=samples)

    try:
        drive(1.0)  # connected and settled
        wall0, cpu0, samples0 = time.perf_counter(), time.process_time(), samples
        drive(duration_s)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    finally:
        link.close()
    return {"cpu_pct_of_one_core": round(100 * cpu / wall, 2), "window_s": round(wall, 1),
            "samples_per_s": round((samples - samples0) / wall, 1)}


def run() -> dict:
    with _Target() as target:
        figures = _raw_variants()
        figures.update(_gateway_calls())
        cpu = _link_cpu()
    return {"target": target.description, "latency": figures, "cpu": cpu}


def markdown(result: dict) -> str:
    rows = "\n".join(
        f"| {name} | {f['median_ms']:.3f} | {f['p99_ms']:.3f} |"
        for name, f in result["latency"].items()
    )
    cpu = result["cpu"]
    return f"""## PLC link (ADS)

Target: {result['target']}, loopback TCP; {result['machine']}, {result['measured_on']}.
Median over {RUNS} runs of {CALLS_PER_RUN} calls of each run's median and p99.

| call | median ms | p99 ms |
| --- | --- | --- |
{rows}

`sum_read` = one ADS sum read (by address) of nSampleCount, aTorqueBuffer (14 336 B),
bAtStop, nStopId; `two_reads` = nSampleCount then aTorqueBuffer; `four_reads` = the same
plus bAtStop and nStopId; `poll` = `AdsSource.poll()` (the sum read by handle, plus
ReadState here since the count does not move between back-to-back calls, + decode + gap
accounting);
`write` = `AdsSink.write()` of ST_GatewayStatus (16 B, by handle).

One robot's link as the runtime drives it (batches every 50 ms, a write every
100 ms, PLC at {cpu['samples_per_s']} samples/s): **{cpu['cpu_pct_of_one_core']} % of one core**
for the gateway process over {cpu['window_s']} s (detector not included).
`python -m benchmarks plc_link`"""


if __name__ == "__main__":
    if sys.argv[1:2] == ["--serve"]:
        _serve_testserver(sys.argv[2])
