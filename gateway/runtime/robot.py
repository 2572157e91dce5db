"""One robot's task: PLC source -> detector pipeline -> PLC sink and OPC-UA flags.

:class:`RobotRuntime` runs three asyncio tasks joined by explicit hand-offs:

- **reader**: iterates the source's events (a batch every ``poll_interval_s``,
  LinkDown/LinkUp) into an unbounded queue, so polling never waits for the
  detector: a slow step (the first calibration fit) only delays judging,
  never reading, and the PLC's 512-sample ring is drained on time;
- **judge**: takes every queued event, hands them to the
  :class:`~gateway.runtime.pipeline.RobotPipeline` (in the loop: a 50 ms
  batch costs well under a millisecond, and every fit runs in the pipeline's
  worker process) and keeps the newest output; a changed verdict (safe,
  anomaly, state) wakes the writer at once;
- **writer**: one ADS write of ST_GatewayStatus every ``write_interval_s``
  and at once on a verdict change, then the same status (with the heartbeat
  just written) to the OPC-UA flag server and the metrics. The periodic write
  is phased right after a judged poll (the judge wakes the writer once the
  write is due within half a poll), so it carries the newest verdict and
  shares the poll's wake-up; only when no poll comes does the writer's own
  timer write.

:meth:`RobotRuntime.finish` (shutdown) stops the tasks and writes a last
not-safe verdict (OFFLINE) to the PLC.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time
from collections.abc import Callable

from gateway.config import RobotConfig
from gateway.opcua_server import FlagServer, FlagServerError
from gateway.plc import LinkDown, LinkUp, PlcLinkError, RobotLink, SampleBatch, SourceEvent
from gateway.plc.layout import GatewayStatusRecord
from gateway.runtime.metrics import GatewayMetrics
from gateway.runtime.pipeline import PipelineOutput, RobotPipeline
from gateway.status import DetectorState, RobotStatus

__all__ = ["RobotRuntime", "WriteObserver"]

_log = logging.getLogger("gateway.runtime")

#: A "safe" is written only on samples read at most this many sample periods ago.
_MAX_EVIDENCE_SAMPLES = 50

#: A write slower than this many write periods outlasts FB_AnomalyGate's heartbeat timeout
#: (tHeartbeatTimeout 300 ms = 3 writes of 100 ms): the gate holds; say so in the log.
_SLOW_WRITE_PERIODS = 3

#: Called after every successful write with (robot, record written, status published).
WriteObserver = Callable[[str, GatewayStatusRecord, RobotStatus], None]


class RobotRuntime:
    """Source, pipeline and sinks of one robot (see the module docstring).

    ``sample_period_s`` is the PLC's sample period in wall-clock seconds
    (10 ms; less against a mock PLC run with ``--speed``), used only for the
    latency estimate.
    """

    def __init__(
        self,
        config: RobotConfig,
        pipeline: RobotPipeline,
        link: RobotLink,
        metrics: GatewayMetrics,
        flags: FlagServer | None = None,
        *,
        sample_period_s: float = 0.01,
        on_write: WriteObserver | None = None,
    ) -> None:
        self.config = config
        self.name = config.name
        self.pipeline = pipeline
        self.link = link
        self.metrics = metrics
        self.flags = flags
        self.sample_period_s = sample_period_s
        self.on_write = on_write
        self.output: PipelineOutput = pipeline.output
        self.last_record: GatewayStatusRecord | None = None
        self._queue: asyncio.Queue[SourceEvent] = asyncio.Queue()
        self._write_now = asyncio.Event()  # set by the judge: a change, or a write is due
        self._change: PipelineOutput | None = None  # a verdict change not yet written
        self._write_due_s = -math.inf  # time.monotonic() when the next periodic write is due
        self._observed: PipelineOutput | None = None  # output whose latency was observed
        self._write_failing = False
        self._stale_logged: PipelineOutput | None = None  # stale "safe" already logged
        self._write_slow = False
        self._reconnects = 0
        self._tasks: list[asyncio.Task] = []
        for counter in (metrics.samples_processed, metrics.samples_lost, metrics.model_fits,
                        metrics.reconnects, metrics.link_outages, metrics.write_failures):
            counter.labels(self.name)  # scraped as 0 before the first event, not missing

    # ------------------------------------------------------------------ public
    def request_recalibration(self) -> None:
        """Drop the current stop's model and calibrate afresh (OPC-UA Recalibrate)."""
        _log.warning("event=recalibration_requested robot=%s source=opcua", self.name)
        self.pipeline.request_recalibration()

    async def run(self) -> None:
        """Run until cancelled; an unexpected error in one task ends the others."""
        async with asyncio.TaskGroup() as group:
            self._tasks = [
                group.create_task(self._read(), name=f"read-{self.name}"),
                group.create_task(self._judge(), name=f"judge-{self.name}"),
                group.create_task(self._write_loop(), name=f"write-{self.name}"),
            ]

    async def finish(self) -> None:
        """Write a last not-safe verdict (OFFLINE) and close the link."""
        final = RobotStatus(state=DetectorState.OFFLINE, stop_id=self.output.status.stop_id,
                            samples_processed=self.output.status.samples_processed,
                            samples_lost=self.output.status.samples_lost,
                            model_updates=self.output.status.model_updates)
        try:
            record = await asyncio.wait_for(self.link.sink.write_final_unsafe(), timeout=2.0)
        except (PlcLinkError, TimeoutError) as error:
            _log.error("event=final_write_failed robot=%s error=%r", self.name, str(error))
        else:
            self.last_record = record
            _log.info("event=final_write robot=%s heartbeat=%d state=OFFLINE safe=0",
                      self.name, record.heartbeat)
            await self._publish(dataclasses.replace(final, heartbeat=record.heartbeat), record)
        try:
            await asyncio.wait_for(self.link.aclose(), timeout=2.0)
        except (PlcLinkError, TimeoutError, OSError) as error:
            _log.warning("event=link_close_failed robot=%s error=%r", self.name, str(error))
        self.pipeline.close()

    # ------------------------------------------------------------------ reader
    async def _read(self) -> None:
        async for event in self.link.source.batches():
            if isinstance(event, LinkDown):
                self.metrics.link_outages.labels(self.name).inc()
                _log.error("event=link_down robot=%s error=%r", self.name, str(event.error))
                # Tell HMIs at once; the writer's own attempt may wait out a request timeout.
                await self._publish_unwritten(self.output.status)
            elif isinstance(event, LinkUp):
                self.metrics.reconnects.labels(self.name).inc(
                    max(0, event.reconnects - self._reconnects))
                self._reconnects = event.reconnects
                _log.warning("event=link_up robot=%s reconnects=%d", self.name, event.reconnects)
            self._queue.put_nowait(event)

    # ------------------------------------------------------------------- judge
    async def _judge(self) -> None:
        while True:
            events = [await self._queue.get()]
            before = self.output
            while True:
                await asyncio.sleep(0)  # let a due write go first
                while not self._queue.empty():
                    events.append(self._queue.get_nowait())
                started_s = time.monotonic()
                output = self.pipeline.handle(events)
                took_s = time.monotonic() - started_s
                if took_s > self.config.write_interval_s:
                    _log.warning("event=slow_step robot=%s events=%d took_ms=%.0f", self.name,
                                 len(events), 1000 * took_s)
                lost = sum(e.lost for e in events if isinstance(e, SampleBatch))
                if lost:
                    self.metrics.samples_lost.labels(self.name).inc(lost)
                if self._queue.empty():
                    break
                # A slow step (a calibration fit) left a backlog: judge it before
                # publishing, so no verdict goes out that is older than the PLC's
                # stale limit (FB_AnomalyGate: nMaxSeqLag) while claiming MONITORING.
                events = []
            self.output = output
            processed = output.status.samples_processed - before.status.samples_processed
            if processed > 0:
                self.metrics.samples_processed.labels(self.name).inc(processed)
            fits = output.status.model_updates - before.status.model_updates
            if fits > 0:
                self.metrics.model_fits.labels(self.name).inc(fits)
            if output.verdict != before.verdict:
                self._change = output  # logged, with its latency, when it is written
                self._write_now.set()
            elif self._periodic_write_due():
                self._write_now.set()

    # ------------------------------------------------------------------ writer
    def _periodic_write_due(self) -> bool:
        """The periodic write falls due before the next poll: do it now, after this one."""
        return self._write_due_s - time.monotonic() <= self.config.poll_interval_s / 2

    async def _write_loop(self) -> None:
        interval_s = self.config.write_interval_s
        # While polls come, the judge wakes the writer right after a poll (the phase
        # follows the polls); the timer then waits half a poll longer, so a poll that is
        # a little late still goes first. Without polls the timer keeps the exact period.
        grace_s = 0.0
        while True:
            wait_s = self._write_due_s + grace_s - time.monotonic()
            if wait_s > 0 and not self._write_now.is_set():
                try:
                    await asyncio.wait_for(self._write_now.wait(), wait_s)
                except TimeoutError:
                    pass
            grace_s = self.config.poll_interval_s / 2 if self._write_now.is_set() else 0.0
            self._write_now.clear()
            started_s = time.monotonic()
            late_s = started_s - self._write_due_s
            if interval_s < late_s < math.inf:
                _log.warning("event=write_late robot=%s late_ms=%.0f", self.name, 1000 * late_s)
            await self._write_once()
            # Fixed rate from this write; after a stall start afresh instead of bursting.
            self._write_due_s = max(started_s + interval_s, time.monotonic())

    async def _write_once(self) -> None:
        output = self.output
        status = output.status
        if status.safe_to_proceed and not self._evidence_fresh(output):
            # After a stall (the process was stopped, the loop blocked) the newest verdict
            # is old: never repeat an old "safe"; the next judged batch brings it back.
            status = dataclasses.replace(status, safe_to_proceed=False)
            if output is not self._stale_logged:
                self._stale_logged = output
                _log.warning("event=stale_verdict robot=%s age_s=%.3f action=write_not_safe",
                             self.name, time.monotonic() - output.read_monotonic_s
                             if output.read_monotonic_s is not None else math.inf)
        slow_s = _SLOW_WRITE_PERIODS * self.config.write_interval_s
        started_s = time.monotonic()
        write = asyncio.ensure_future(self.link.sink.write(status, output.evaluated_seq or 0))
        try:
            done, _ = await asyncio.wait([write], timeout=slow_s)
            if not done:
                # Slower than the PLC's heartbeat timeout: its gate holds already, so HMIs
                # hear "not safe" now rather than after the request timeout.
                if not self._write_slow:
                    self._write_slow = True
                    _log.error("event=write_slow robot=%s limit_ms=%.0f (the PLC's heartbeat "
                               "timeout: its gate holds)", self.name, 1000 * slow_s)
                await self._publish_unwritten(output.status)
            record = await write
        except PlcLinkError as error:
            self.metrics.write_failures.labels(self.name).inc()
            if not self._write_failing:
                self._write_failing = True
                _log.error("event=write_failed robot=%s error=%r", self.name, str(error))
            await self._publish_unwritten(output.status)
            return
        written_s = time.monotonic()
        if self._write_slow and written_s - started_s <= slow_s:
            self._write_slow = False
            _log.warning("event=write_fast_again robot=%s write_ms=%.0f", self.name,
                         1000 * (written_s - started_s))
        if self._write_failing:
            self._write_failing = False
            _log.warning("event=write_restored robot=%s heartbeat=%d", self.name,
                         record.heartbeat)
        self.last_record = record
        self._observe_latency(output, written_s)
        await self._publish(dataclasses.replace(status, heartbeat=record.heartbeat), record)

    async def _publish_unwritten(self, status: RobotStatus) -> None:
        """The PLC did not get a verdict: OPC-UA and metrics must not keep showing the last
        one written (possibly "safe"). The heartbeat stays, so it stops rising."""
        heartbeat = self.last_record.heartbeat if self.last_record is not None else 0
        await self._publish(dataclasses.replace(status, safe_to_proceed=False,
                                                heartbeat=heartbeat), None)

    def _evidence_fresh(self, output: PipelineOutput) -> bool:
        """The samples behind ``output`` were read less than the PLC's stale limit ago
        (FB_AnomalyGate nMaxSeqLag: 50 samples, 0.5 s at 1x)."""
        if output.read_monotonic_s is None:
            return False
        return time.monotonic() - output.read_monotonic_s <= _MAX_EVIDENCE_SAMPLES * \
            self.sample_period_s

    def _observe_latency(self, output: PipelineOutput, written_s: float) -> None:
        if output.newest_seq is not None and output is not self._observed:
            self._observed = output
            self.metrics.sample_to_write.labels(self.name).observe(
                written_s - output.read_monotonic_s)
        change, self._change = self._change, None
        if change is None:
            return
        age_ms = "none"
        if change.cause_seq is not None and change.read_monotonic_s is not None:
            age_s = ((change.newest_seq - change.cause_seq) % 2**32 * self.sample_period_s
                     + written_s - change.read_monotonic_s)
            self.metrics.verdict_change_latency.labels(self.name).observe(age_s)
            age_ms = f"{1000 * age_s:.1f}"
        status = change.status
        _log.info("event=verdict robot=%s stop=%d state=%s safe=%d anomaly=%d "
                  "relative_distance=%.3f cause_seq=%s written_after_ms=%s", self.name,
                  status.stop_id, status.state.name, status.safe_to_proceed, status.anomaly,
                  status.relative_distance, change.cause_seq, age_ms)

    async def _publish(self, status: RobotStatus, record: GatewayStatusRecord | None) -> None:
        m = self.metrics
        m.safe.labels(self.name).set(int(status.safe_to_proceed))
        m.anomaly.labels(self.name).set(int(status.anomaly))
        m.state.labels(self.name).set(int(status.state))
        m.relative_distance.labels(self.name).set(status.relative_distance)
        m.stop_id.labels(self.name).set(status.stop_id)
        if self.flags is not None:
            try:
                await self.flags.publish(self.name, status)
            except FlagServerError as error:
                _log.error("event=opcua_publish_failed robot=%s error=%r", self.name, str(error))
        if self.on_write is not None and record is not None:
            self.on_write(self.name, record, status)
