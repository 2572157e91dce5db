"""One robot's task: PLC source -> detector pipeline -> PLC sink and OPC-UA flags.

One job per robot, in a thread of its own, does the whole per-poll path every
``poll_interval_s``, whichever the source (ADS or OPC-UA: both are a
:class:`~gateway.plc.polling.Source` whose ``poll()`` blocks): the poll, the
detector pipeline (:class:`~gateway.runtime.pipeline.RobotPipeline`; every
fit runs in the pipeline's worker process) and, when the verdict changed or
the periodic write falls due, the ADS write of ST_GatewayStatus. It writes
every ``write_interval_s`` and at once on a verdict change; the periodic
write follows right after a poll (when it is due within half a poll), so it
carries the newest verdict and shares the poll's wake-up; only when no poll
comes (link down) does its own timer write. Doing all of it in one pass
while the code is warm costs about a third less CPU than handing each step
between the event loop and a thread (docs/RUNTIME.md).

The event loop publishes every written status (with the heartbeat just
written) to the metrics and the OPC-UA flag server (in its own process,
:mod:`gateway.opcua.process`), in write order, and a watchdog there
publishes "not safe" when no write has finished for three write periods
(FB_AnomalyGate's heartbeat timeout: the PLC's gate holds by then), so HMIs
never keep showing a "safe" the PLC no longer has.

Who owns what: the job owns the poll schedule, the current output, the
write schedule and the last record written; the loop owns the publisher's
queue and the watchdog's "writes are slow" state. The loop only reads what
the job replaces whole (``output``, ``last_record``, the last write's start
and end), never changes it. Every reading of time and every wait goes
through one injected :class:`~gateway.clock.Clock`, so a test can run the
job in simulated time (:meth:`RobotRuntime.run_job`).

:meth:`RobotRuntime.finish` (shutdown) writes a last not-safe verdict
(OFFLINE) to the PLC.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple, Protocol

from gateway.clock import MONOTONIC, Clock
from gateway.config import RobotConfig
from gateway.errors import FlagServerError
from gateway.plc import LinkDown, LinkUp, PlcLinkError, RobotLink, SampleBatch, SourceEvent
from gateway.plc.layout import GatewayStatusRecord
from gateway.plc.polling import PollSchedule
from gateway.runtime.metrics import GatewayMetrics
from gateway.runtime.pipeline import PipelineOutput, RobotPipeline
from gateway.status import DetectorState, RobotStatus

__all__ = ["SLOW_WRITE_PERIODS", "Deliver", "FlagPublisher", "RobotRuntime", "WriteObserver"]

_log = logging.getLogger("gateway.runtime")

#: A "safe" is written only on samples read at most this many sample periods ago.
_MAX_EVIDENCE_SAMPLES = 50

#: No write finished for this many write periods outlasts FB_AnomalyGate's heartbeat
#: timeout (tHeartbeatTimeout 300 ms = 3 writes of 100 ms): the gate holds; say so.
SLOW_WRITE_PERIODS = 3

#: On shutdown, wait this long for the job's current step (an ADS request times
#: out after 0.5 s; a connect makes several).
_JOB_END_WAIT_S = 2.0

#: Called after every successful write with (robot, record written, status published).
WriteObserver = Callable[[str, GatewayStatusRecord, RobotStatus], None]

#: Where the job hands each status to publish, with the record written (None: none was).
Deliver = Callable[[RobotStatus, GatewayStatusRecord | None], None]


class _WriteAttempt(NamedTuple):
    """When the job's last write began and ended, and whether it was written."""

    started_s: float
    ended_s: float
    written: bool


class FlagPublisher(Protocol):
    """Where statuses go for OPC-UA: a FlagServer, or the FlagServerProcess that runs one."""

    async def publish(self, robot_name: str, status: RobotStatus) -> None: ...


class RobotRuntime:
    """Source, pipeline and sinks of one robot (see the module docstring).

    ``sample_period_s`` is the PLC's sample period in wall-clock seconds
    (10 ms; less against a mock PLC run with ``--speed``), used for the
    latency estimate and the age limit of a "safe". ``clock`` is what the
    schedule reads and waits on (real time unless a test injects its own).
    """

    def __init__(
        self,
        config: RobotConfig,
        pipeline: RobotPipeline,
        link: RobotLink,
        metrics: GatewayMetrics,
        flags: FlagPublisher | None = None,
        *,
        sample_period_s: float = 0.01,
        on_write: WriteObserver | None = None,
        clock: Clock = MONOTONIC,
        poll_phase_s: float = 0.0,
    ) -> None:
        self.config = config
        self.name = config.name
        self.pipeline = pipeline
        self.link = link
        self.metrics = metrics
        self.flags = flags
        self.sample_period_s = sample_period_s
        self.on_write = on_write
        self.clock = clock
        self.poll_phase_s = poll_phase_s  # first poll this long after the job starts
        # Owned by the job (the loop only reads what is replaced whole):
        self.output: PipelineOutput = pipeline.output
        self.last_record: GatewayStatusRecord | None = None
        self._last_write = _WriteAttempt(clock.now(), clock.now(), written=False)
        self._change: PipelineOutput | None = None  # a verdict change not yet written
        self._write_due_s = -math.inf  # clock time when the next periodic write is due
        self._observed: PipelineOutput | None = None  # output whose latency was observed
        self._write_failing = False
        self._stale_logged: PipelineOutput | None = None  # stale "safe" already logged
        self._reconnects = 0
        self._deliver: Deliver = _not_running
        # Owned by the loop's watchdog:
        self._write_slow = False
        self._slow_write_limit_s = SLOW_WRITE_PERIODS * config.write_interval_s
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"robot-{self.name}")
        for counter in (metrics.samples_processed, metrics.samples_lost, metrics.model_updates,
                        metrics.reconnects, metrics.link_outages, metrics.write_failures):
            counter.labels(self.name)  # scraped as 0 before the first event, not missing

    # ------------------------------------------------------------------ public
    def request_recalibration(self, user: str) -> str:
        """OPC-UA Recalibrate by ``user``: see RobotPipeline.request_recalibration (the
        returned text is the call's Result; RecalibrationRefused when it cannot be done)."""
        result = self.pipeline.request_recalibration(user)
        _log.warning("event=recalibration_call robot=%s source=opcua user=%s result=%r",
                     self.name, user, result)
        return result

    async def run(self) -> None:
        """Run the job and the publisher until cancelled; an unexpected error in one
        ends the other."""
        loop = asyncio.get_running_loop()
        outbox: asyncio.Queue[tuple[RobotStatus, GatewayStatusRecord | None]] = asyncio.Queue()

        def deliver(status: RobotStatus, record: GatewayStatusRecord | None) -> None:
            loop.call_soon_threadsafe(outbox.put_nowait, (status, record))

        now = self.clock.now()
        self._last_write = _WriteAttempt(now, now, written=False)
        self._deliver = deliver  # the watchdog may publish before the job has started
        async with asyncio.TaskGroup() as group:
            group.create_task(self._publisher(outbox), name=f"publish-{self.name}")
            group.create_task(self._watch_writes(), name=f"watchdog-{self.name}")
            group.create_task(self._job_task(deliver), name=f"job-{self.name}")

    async def finish(self) -> None:
        """Write a last not-safe verdict (OFFLINE) and close the link."""
        final = RobotStatus(state=DetectorState.OFFLINE, stop_id=self.output.status.stop_id,
                            samples_processed=self.output.status.samples_processed,
                            samples_lost=self.output.status.samples_lost,
                            model_updates=self.output.status.model_updates)
        loop = asyncio.get_running_loop()
        try:  # in the robot's thread, behind a job step that may still be running
            record = await asyncio.wait_for(
                loop.run_in_executor(self._thread, self.link.sink.write_final_unsafe), 2.0)
        except (PlcLinkError, TimeoutError) as error:
            _log.error("event=final_write_failed robot=%s error=%r", self.name, str(error))
        else:
            self.last_record = record
            _log.info("event=final_write robot=%s heartbeat=%d state=OFFLINE safe=0",
                      self.name, record.heartbeat)
            await self._publish(dataclasses.replace(final, heartbeat=record.heartbeat), record)
        try:
            await asyncio.wait_for(loop.run_in_executor(self._thread, self.link.close), 2.0)
        except (PlcLinkError, TimeoutError, OSError) as error:
            _log.warning("event=link_close_failed robot=%s error=%r", self.name, str(error))
        # Last in the robot's thread: closing waits for a fit still running in a
        # replacement worker, which must not hold up the loop (the other robots'
        # final writes); the interpreter joins that thread before it exits.
        self._thread.submit(self.pipeline.close)
        self._thread.shutdown(wait=False)

    def run_job(self, stop: threading.Event, deliver: Deliver) -> None:
        """Poll, judge and write on schedule until ``stop`` is set (blocks: :meth:`run`
        runs it in the robot's thread). ``deliver`` gets every status to publish."""
        self._deliver = deliver
        schedule = PollSchedule(self.link.source, self.config.poll_interval_s, self.clock,
                                phase_s=self.poll_phase_s)
        while True:
            # While polls come the periodic write waits half a poll longer than due,
            # so a poll that is a little late still goes first and the write follows it.
            write_at_s = self._write_due_s + (
                0.0 if schedule.down else self.config.poll_interval_s / 2)
            if self.clock.wait(stop, min(schedule.next_poll_s, write_at_s)):
                return
            changed = False
            if self.clock.now() >= schedule.next_poll_s:
                events = schedule.poll()
                for event in events:
                    self._note_link_event(event)
                if events:
                    changed = self._take(self._handle(events))
            if changed or self._periodic_write_due():
                self._write()

    # ------------------------------------------------------------------ the job
    async def _job_task(self, deliver: Deliver) -> None:
        """Run :meth:`run_job` in the robot's thread until cancelled."""
        stop = threading.Event()
        job = asyncio.get_running_loop().run_in_executor(self._thread, self.run_job, stop,
                                                         deliver)
        try:
            await asyncio.shield(job)
        finally:
            stop.set()  # cancelled: the job ends after its current step
            _, pending = await asyncio.wait([job], timeout=_JOB_END_WAIT_S)
            if pending:  # a hung call; finish() still tries its final write behind it
                _log.error("event=job_stuck robot=%s waited_s=%g", self.name, _JOB_END_WAIT_S)

    def _write(self) -> None:
        output = self.output
        status, started_s = self._status_to_write(output), self.clock.now()
        try:
            record = self.link.sink.write(status, output.evaluated_seq or 0)
        except PlcLinkError as error:
            self._write_failed(error, output)
            written = False
        else:
            self._written(output, status, record)
            written = True
        ended_s = self.clock.now()
        self._last_write = _WriteAttempt(started_s, ended_s, written)
        # Fixed rate from this write; after a stall start afresh instead of bursting.
        self._write_due_s = max(started_s + self.config.write_interval_s, ended_s)

    def _note_link_event(self, event: SourceEvent) -> None:
        if isinstance(event, LinkDown):
            self.metrics.link_outages.labels(self.name).inc()
            _log.error("event=link_down robot=%s error=%r", self.name, str(event.error))
            # Tell HMIs at once; the next write may wait out a request timeout.
            self._emit_unwritten(self.output.status)
        elif isinstance(event, LinkUp):
            self.metrics.reconnects.labels(self.name).inc(
                max(0, event.reconnects - self._reconnects))
            self._reconnects = event.reconnects
            _log.warning("event=link_up robot=%s reconnects=%d", self.name, event.reconnects)

    def _handle(self, events: list[SourceEvent]) -> PipelineOutput:
        """The pipeline's verdict on ``events`` (not yet taken as the current output)."""
        started_s = self.clock.now()
        output = self.pipeline.handle(events)
        took_s = self.clock.now() - started_s
        if took_s > self.config.write_interval_s:
            _log.warning("event=slow_step robot=%s events=%d took_ms=%.0f", self.name,
                         len(events), 1000 * took_s)
        lost = sum(e.lost for e in events if isinstance(e, SampleBatch))
        if lost:
            self.metrics.samples_lost.labels(self.name).inc(lost)
        return output

    def _take(self, output: PipelineOutput) -> bool:
        """Make ``output`` the current one; True if its verdict changed (write at once)."""
        before, self.output = self.output, output
        processed = output.status.samples_processed - before.status.samples_processed
        if processed > 0:
            self.metrics.samples_processed.labels(self.name).inc(processed)
        fits = output.status.model_updates - before.status.model_updates
        if fits > 0:
            self.metrics.model_updates.labels(self.name).inc(fits)
        if output.verdict == before.verdict:
            return False
        self._change = output  # logged, with its latency, when it is written
        return True

    def _periodic_write_due(self) -> bool:
        """The periodic write falls due before the next poll: do it now, after this one."""
        return self._write_due_s - self.clock.now() <= self.config.poll_interval_s / 2

    def _status_to_write(self, output: PipelineOutput) -> RobotStatus:
        """What to write for ``output``: its status, but never an old "safe" (a late
        write is logged here, as the write begins)."""
        status = output.status
        now = self.clock.now()
        if status.safe_to_proceed and not self._evidence_fresh(output, now):
            # After a stall (the process was stopped, the thread held up) the newest
            # verdict is old: never repeat an old "safe"; the next judged batch brings it back.
            status = dataclasses.replace(status, safe_to_proceed=False)
            if output is not self._stale_logged:
                self._stale_logged = output
                _log.warning("event=stale_verdict robot=%s age_s=%.3f action=write_not_safe",
                             self.name, now - output.read_monotonic_s
                             if output.read_monotonic_s is not None else math.inf)
        late_s = now - self._write_due_s
        if self.config.write_interval_s < late_s < math.inf:
            _log.warning("event=write_late robot=%s late_ms=%.0f", self.name, 1000 * late_s)
        return status

    def _written(self, output: PipelineOutput, status: RobotStatus,
                 record: GatewayStatusRecord) -> None:
        if self._write_failing:
            self._write_failing = False
            _log.warning("event=write_restored robot=%s heartbeat=%d", self.name,
                         record.heartbeat)
        self.last_record = record
        self._observe_latency(output, self.clock.now())
        self._deliver(dataclasses.replace(status, heartbeat=record.heartbeat), record)

    def _write_failed(self, error: PlcLinkError, output: PipelineOutput) -> None:
        self.metrics.write_failures.labels(self.name).inc()
        if not self._write_failing:
            self._write_failing = True
            _log.error("event=write_failed robot=%s error=%r", self.name, str(error))
        self._emit_unwritten(output.status)

    def _emit_unwritten(self, status: RobotStatus) -> None:
        """The PLC did not get a verdict: OPC-UA and metrics must not keep showing the last
        one written (possibly "safe"). The heartbeat stays, so it stops rising."""
        heartbeat = self.last_record.heartbeat if self.last_record is not None else 0
        self._deliver(dataclasses.replace(status, safe_to_proceed=False, heartbeat=heartbeat),
                      None)

    def _evidence_fresh(self, output: PipelineOutput, now: float) -> bool:
        """The samples behind ``output`` were read less than the PLC's stale limit ago
        (FB_AnomalyGate nMaxSeqLag: 50 samples, 0.5 s at 1x)."""
        if output.read_monotonic_s is None:
            return False
        return now - output.read_monotonic_s <= _MAX_EVIDENCE_SAMPLES * self.sample_period_s

    def _observe_latency(self, output: PipelineOutput, written_s: float) -> None:
        if (output.newest_seq is not None and output.read_monotonic_s is not None
                and output is not self._observed):
            self._observed = output
            self.metrics.sample_to_write.labels(self.name).observe(
                written_s - output.read_monotonic_s)
        change, self._change = self._change, None
        if change is None:
            return
        age_ms = "none"
        if (change.cause_seq is not None and change.newest_seq is not None
                and change.read_monotonic_s is not None):
            age_s = ((change.newest_seq - change.cause_seq) % 2**32 * self.sample_period_s
                     + written_s - change.read_monotonic_s)
            self.metrics.verdict_change_latency.labels(self.name).observe(age_s)
            age_ms = f"{1000 * age_s:.1f}"
        status = change.status
        _log.info("event=verdict robot=%s stop=%d state=%s safe=%d anomaly=%d "
                  "relative_distance=%.3f cause_seq=%s written_after_ms=%s", self.name,
                  status.stop_id, status.state.name, status.safe_to_proceed, status.anomaly,
                  status.relative_distance, change.cause_seq, age_ms)

    # ------------------------------------------------------------ the event loop
    async def _publisher(
        self, outbox: asyncio.Queue[tuple[RobotStatus, GatewayStatusRecord | None]]
    ) -> None:
        while True:
            status, record = await outbox.get()
            await self._publish(status, record)

    async def _watch_writes(self) -> None:
        """Publish "not safe" once per stall in which no write finished for
        ``SLOW_WRITE_PERIODS`` write periods (logged once until writes are prompt again)."""
        reported = None  # the last write before the stall already reported
        while True:
            last = self._last_write
            started_s, ended_s = last.started_s, last.ended_s
            if self._write_slow and last is not reported and last.written and \
                    ended_s - started_s <= self._slow_write_limit_s:
                self._write_slow = False
                _log.warning("event=write_fast_again robot=%s write_ms=%.0f", self.name,
                             1000 * (ended_s - started_s))
            overdue_s = self.clock.now() - ended_s - self._slow_write_limit_s
            if overdue_s < 0:
                await asyncio.sleep(min(-overdue_s, self.config.write_interval_s)
                                    if self._write_slow else -overdue_s)
                continue
            if last is not reported:
                reported = last
                if not self._write_slow:
                    self._write_slow = True
                    _log.error("event=write_slow robot=%s limit_ms=%.0f (no write finished for "
                               "the PLC's heartbeat timeout: its gate holds)", self.name,
                               1000 * self._slow_write_limit_s)
                self._emit_unwritten(self.output.status)
            await asyncio.sleep(self.config.write_interval_s)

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


def _not_running(status: RobotStatus, record: GatewayStatusRecord | None) -> None:
    raise RuntimeError("the robot's job is not running: nothing to publish to")
