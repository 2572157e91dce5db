"""Where one robot's CPU goes: the same 100 Hz poll path built four ways.

Issue 6 asks for at most 5 % of one core per robot. This benchmark measured
how much of the gateway's CPU was the shape of the poll path rather than its
work, and led to the runtime's one-job design (docs/RUNTIME.md, "Where one
robot's CPU goes"). Each variant runs in its own process against one
``cdpr-plc-mock serve`` (ST program, speed 1) replaying the robot at rest (a
fresh mock per run), and reads the ring every 50 ms:

- ``gateway``: ``cdpr-gateway run`` itself (default method, OPC-UA server,
  metrics), the reference: ``bench_runtime``'s CPU figure, on the same day.
  Since 2026-12-13 it runs the whole per-poll path as one job in the ADS
  link's worker, as ``thread_pipeline`` does.
- ``async_link``: the link's asyncio API as the runtime drove it before (and
  still drives it with the OPC-UA source's writes): the event loop's poll
  timer, a hop to the link's worker thread per call, ``AdsSource.batches()``
  and one ``AdsSink.write`` every second poll. No detector, no OPC-UA.
- ``thread_link``: the same sum reads, sequence tracking and writes from one
  plain thread that sleeps until each poll is due.
- ``thread_pipeline``: ``thread_link`` plus the detector pipeline
  (``RobotPipeline.handle``, default method) after every read, and every
  written status handed to the event loop for the OPC-UA flag server and the
  metrics: the whole per-poll path of one robot in one thread, without the
  runtime's fault handling (the prototype of the one-job design).

CPU share: utime + stime of the process (and its fit worker) over a 25 s
window after 15 s of warm-up, divided by the window. ``python -m benchmarks
poll_paths`` (about 6 minutes).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchmarks import bench_runtime
from tools.addresses import free_port
from tools.gateway_process import GatewayProcess
from tools.process_usage import cpu_s

VARIANTS = ("gateway", "async_link", "thread_link", "thread_pipeline")
RUNS = 2
WARM_UP_S = 15.0
WINDOW_S = 25.0
POLL_S = 0.05


def _connect():
    """An open ADS session of the gateway's link, used from the calling thread."""
    from gateway.plc.ads_link import AdsLink

    return AdsLink(f"{bench_runtime.IP}.1.1", bench_runtime.IP)._open_session()


def _status_bytes(heartbeat: int, status, evaluated_seq: int) -> bytes:
    from gateway.plc.layout import GatewayStatusRecord, encode_gateway_status

    return encode_gateway_status(GatewayStatusRecord(
        heartbeat=heartbeat, evaluated_seq=evaluated_seq % 2**32, anomaly=status.anomaly,
        safe_to_proceed=status.safe_to_proceed, state=status.state,
        relative_distance=status.relative_distance))


def _window(pid: int | None = None) -> float:
    """Sleep through the warm-up, then return the CPU share of ``pid`` (default:
    this process) and its children over the window."""
    pid = os.getpid() if pid is None else pid
    time.sleep(WARM_UP_S)
    cpu0, wall0 = cpu_s(pid, with_children=True), time.monotonic()
    time.sleep(WINDOW_S)
    return 100.0 * (cpu_s(pid, with_children=True) - cpu0) / (time.monotonic() - wall0)


def _gateway(config_path: Path) -> float:
    with GatewayProcess("--config", str(config_path),
                        log_path=config_path.with_name("gateway.log")) as gateway:
        gateway.wait_for_line("event=robot_start", timeout_s=60)
        share = _window(gateway.pid)
        if "state=MONITORING" not in gateway.log:
            raise RuntimeError("the gateway did not reach MONITORING")
        return share


def _async_link() -> float:
    from gateway.plc.ads_link import AdsLink, AdsSink, AdsSource
    from gateway.status import DetectorState, RobotStatus

    async def main() -> float:
        link = AdsLink(f"{bench_runtime.IP}.1.1", bench_runtime.IP)
        source, sink = AdsSource(link, POLL_S), AdsSink(link)
        status = RobotStatus(state=DetectorState.MONITORING)

        async def poll() -> None:
            polls = 0
            async for _event in source.batches():
                polls += 1
                if polls % 2 == 0:
                    await sink.write(status, 0)

        task = asyncio.create_task(poll())
        share = await asyncio.get_running_loop().run_in_executor(None, _window)
        task.cancel()
        await link.aclose()
        return share

    return asyncio.run(main())


def _thread_loop(step, stop: threading.Event) -> None:
    """Call ``step(poll_number)`` every POLL_S until ``stop`` is set."""
    due_s, polls = time.monotonic(), 0
    while not stop.is_set():
        due_s += POLL_S
        time.sleep(max(0.0, due_s - time.monotonic()))
        polls += 1
        step(polls)


def _thread_link() -> float:
    from gateway.plc.layout import GATEWAY_STATUS
    from gateway.plc.stream import SequenceTracker
    from gateway.status import DetectorState, RobotStatus

    session = _connect()
    tracker = SequenceTracker()
    status = RobotStatus(state=DetectorState.MONITORING)

    def step(polls: int) -> None:
        snapshot = session.read_snapshot()
        tracker.take(snapshot.sample_count, snapshot.ring, at_stop=snapshot.at_stop,
                     stop_id=snapshot.stop_id, read_monotonic_s=time.monotonic())
        if polls % 2 == 0:
            session.write(GATEWAY_STATUS, _status_bytes(polls // 2, status, 0))

    stop = threading.Event()
    threading.Thread(target=_thread_loop, args=(step, stop), daemon=True).start()
    share = _window()
    stop.set()
    return share


def _thread_pipeline(config_path: Path) -> float:
    from gateway.config import load_config
    from gateway.detector._threads import limit_blas_threads_for_process
    from gateway.opcua.server import FlagServer
    from gateway.plc.layout import GATEWAY_STATUS
    from gateway.plc.stream import SequenceTracker
    from gateway.runtime.metrics import GatewayMetrics
    from gateway.runtime.pipeline import RobotPipeline, detector_params, fit_worker_pool

    config = load_config(config_path)
    limit_blas_threads_for_process()

    async def main() -> float:
        loop = asyncio.get_running_loop()
        pipeline = RobotPipeline("cdpr1", detector_params(config.detector), fit_worker_pool())
        metrics = GatewayMetrics()
        flags = FlagServer(config.opcua, ["cdpr1"], on_recalibrate=lambda _name, _user: None)
        await flags.start()
        session = _connect()
        tracker = SequenceTracker()
        written_verdict = None

        async def publish(status) -> None:
            metrics.safe.labels("cdpr1").set(int(status.safe_to_proceed))
            metrics.state.labels("cdpr1").set(int(status.state))
            metrics.relative_distance.labels("cdpr1").set(status.relative_distance)
            await flags.publish("cdpr1", status)

        def step(polls: int) -> None:
            nonlocal written_verdict
            snapshot = session.read_snapshot()
            batch = tracker.take(snapshot.sample_count, snapshot.ring, at_stop=snapshot.at_stop,
                                 stop_id=snapshot.stop_id, read_monotonic_s=time.monotonic())
            output = pipeline.handle([batch])
            if polls % 2 == 0 or output.verdict != written_verdict:
                written_verdict = output.verdict
                session.write(GATEWAY_STATUS, _status_bytes(
                    polls, output.status, output.evaluated_seq or 0))
                status = dataclasses.replace(output.status, heartbeat=polls)
                loop.call_soon_threadsafe(lambda: loop.create_task(publish(status)))

        stop = threading.Event()
        poller = threading.Thread(target=_thread_loop, args=(step, stop), daemon=True)
        poller.start()
        share = await loop.run_in_executor(None, _window)
        stop.set()
        await loop.run_in_executor(None, poller.join)  # no publish after the server stopped
        await asyncio.sleep(0)  # let the last publish task run
        state = pipeline.output.status.state.name
        await flags.stop()
        pipeline.close()
        if state != "MONITORING":
            raise RuntimeError(f"the pipeline did not reach MONITORING (state {state})")
        return share

    return asyncio.run(main())


def _child(variant: str, config_path: str) -> None:
    if variant == "gateway":
        share = _gateway(Path(config_path))
    elif variant == "async_link":
        share = _async_link()
    elif variant == "thread_link":
        share = _thread_link()
    else:
        share = _thread_pipeline(Path(config_path))
    print(json.dumps({"cpu_pct": share}))


def run() -> dict:
    from plc_mock.process import start_mock

    shares: dict[str, list[float]] = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="bench-poll-paths-") as tmp:
        folder = Path(tmp)
        recording = bench_runtime._recording(folder)
        config = bench_runtime._config(folder, free_port(bench_runtime.IP), "adaptive")
        for _ in range(RUNS):
            for variant in VARIANTS:
                # a fresh mock per run: it stops serving when its recording ends
                with start_mock(["--recording", str(recording), "--ip", bench_runtime.IP]):
                    out = subprocess.run(
                        [sys.executable, "-m", "benchmarks.bench_poll_paths", variant,
                         str(config)], capture_output=True, text=True, timeout=300)
                    if out.returncode:
                        raise RuntimeError(f"{variant} failed:\n{out.stderr[-3000:]}")
                    shares[variant].append(json.loads(out.stdout.splitlines()[-1])["cpu_pct"])
    return {
        "runs": RUNS,
        "cpu_pct_median": {v: statistics.median(s) for v, s in shares.items()},
        "cpu_pct_runs": {v: [round(x, 2) for x in s] for v, s in shares.items()},
        "load_average": os.getloadavg()[0],
    }


def markdown(result: dict) -> str:
    med, runs = result["cpu_pct_median"], result["cpu_pct_runs"]
    rows = "\n".join(
        f"| `{v}` | {med[v]:.2f} % (runs: {runs[v]}) |" for v in VARIANTS)
    return f"""## One robot's poll path, four ways (`bench_poll_paths`)

The same 50 ms polls of one mock PLC (ST program, speed 1, robot at rest),
each variant in its own process; CPU share of one core over {WINDOW_S:g} s.
Machine: {result['machine']}, {result['measured_on']}; load average at the end
{result['load_average']:.1f}.

| variant | CPU |
| --- | --- |
{rows}

`gateway` is `cdpr-gateway run` itself with the default method (as in
`bench_runtime`), measured in the same runs. `async_link` is the link's
asyncio API (event-loop timer, a hop to the worker thread per call, a write
every second poll), without the detector or OPC-UA. `thread_link` makes the
same requests from one thread. `thread_pipeline` adds the detector pipeline
(default method) and hands the written statuses to the event loop for OPC-UA
and the metrics: the whole per-poll path in one thread, without the fault
handling. A poll's cost on this VM is mostly waking up cold code, so the
gateway now runs its whole per-poll path as one job in the ADS link's worker
(docs/RUNTIME.md, "Where one robot's CPU goes"); `gateway` and
`thread_pipeline` should measure the same.

Reproduce: `.venv/bin/python -m benchmarks poll_paths`.
"""


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2])
