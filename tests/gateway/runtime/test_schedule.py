"""The robot's job (poll, judge, write) in simulated time.

The real RobotRuntime job and the real detector pipeline (fits inline) run
on a simulated clock: waiting advances the clock instead of sleeping, so a
2-minute gust recording takes a few CPU seconds and every timing below is
exact. The source replays the recording at 100 samples per simulated second;
the sink records what would reach the PLC. What they stand in for, the ADS
and OPC-UA links, is tested over real TCP elsewhere (tests/gateway/plc/).
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import pytest

from gateway.config import RobotConfig
from gateway.plc import PlcUnreachable, RobotLink, SampleBatch
from gateway.plc.layout import GatewayStatusRecord
from gateway.plc.stream import Gap
from gateway.runtime.metrics import GatewayMetrics
from gateway.runtime.pipeline import RobotPipeline
from gateway.runtime.robot import RobotRuntime
from gateway.status import RobotStatus

from .conftest import PARAMS, InlineExecutor

POLL_S, WRITE_S, SAMPLE_S = 0.05, 0.1, 0.01
STALE_S = 50 * SAMPLE_S  # FB_AnomalyGate nMaxSeqLag: no "safe" on older samples


def verdict(record: GatewayStatusRecord) -> tuple:
    return record.safe_to_proceed, record.anomaly, record.state


class SimClock:
    """Simulated time that ends (sets the job's stop) at ``end_s``."""

    def __init__(self, end_s: float) -> None:
        self.t = 0.0
        self.end_s = end_s

    def now(self) -> float:
        return self.t

    def wait(self, stop: threading.Event, until_s: float) -> bool:
        self.t = max(self.t, until_s)
        if self.t >= self.end_s:
            stop.set()
        return stop.is_set()

    def spend(self, seconds: float) -> None:
        """A call that takes ``seconds`` (a slow read, a slow step)."""
        self.t += seconds


class ReplaySource:
    """The recording's rows at 100 samples per simulated second; unreachable in ``down``."""

    def __init__(self, clock: SimClock, torque: np.ndarray,
                 down: tuple[float, float] = (math.inf, math.inf)) -> None:
        self.clock, self.torque, self.down = clock, torque, down
        self.next_seq = 0
        self.polls: list[float] = []
        self.reconnects = 0
        self._was_down = False

    def poll(self) -> SampleBatch:
        now = self.clock.now()
        if self.down[0] <= now < self.down[1]:
            self._was_down = True
            raise PlcUnreachable("simulated outage")
        if self._was_down:
            self._was_down, self.reconnects = False, self.reconnects + 1
        self.polls.append(now)
        newest = min(int(now / SAMPLE_S), len(self.torque))
        seq = np.arange(self.next_seq, newest, dtype=np.uint32)
        gaps = Gap.START if self.next_seq == 0 else Gap.NONE
        self.next_seq = newest
        return SampleBatch(seq=seq, dc_time=seq.astype(np.uint64) * 100_000,
                           torque_nm=self.torque[seq], at_stop=True, stop_id=1, lost=0,
                           gaps=gaps, read_monotonic_s=now)

    def seconds_until_retry(self) -> float:
        return 0.1

    def close(self) -> None:
        pass


class RecordingSink:
    """What the PLC would get: (simulated time, record) per write; fails in ``failing``."""

    def __init__(self, clock: SimClock,
                 failing: tuple[float, float] = (math.inf, math.inf)) -> None:
        self.clock, self.failing = clock, failing
        self.written: list[tuple[float, GatewayStatusRecord]] = []
        self.failed: list[float] = []

    def write(self, status: RobotStatus, evaluated_seq: int) -> GatewayStatusRecord:
        now = self.clock.now()
        if self.failing[0] <= now < self.failing[1]:
            self.failed.append(now)
            raise PlcUnreachable("simulated write failure")
        record = GatewayStatusRecord(
            heartbeat=len(self.written) + 1, evaluated_seq=evaluated_seq,
            anomaly=status.anomaly, safe_to_proceed=status.safe_to_proceed,
            state=status.state, relative_distance=status.relative_distance)
        self.written.append((now, record))
        return record


class Run:
    """One job run in simulated time, and what it delivered for OPC-UA and metrics."""

    def __init__(self, torque: np.ndarray, end_s: float, tmp_path, *,
                 down=(math.inf, math.inf), failing=(math.inf, math.inf),
                 slow_step_at_s: float | None = None, poll_phase_s: float = 0.0) -> None:
        self.clock = SimClock(end_s)
        self.source = ReplaySource(self.clock, torque, down)
        self.sink = RecordingSink(self.clock, failing)
        pipeline = RobotPipeline("cdpr1", PARAMS, InlineExecutor(), tmp_path / "models")
        if slow_step_at_s is not None:
            handle, clock = pipeline.handle, self.clock

            def slow_once(events):
                nonlocal slow_step_at_s
                output = handle(events)
                if slow_step_at_s is not None and clock.now() >= slow_step_at_s:
                    slow_step_at_s = None
                    clock.spend(1.0)  # as a long fit on a starved machine
                return output

            pipeline.handle = slow_once  # type: ignore[method-assign]
        config = RobotConfig(name="cdpr1", poll_interval_s=POLL_S, write_interval_s=WRITE_S)
        link = RobotLink("cdpr1", self.source, self.sink, ads=None)  # type: ignore[arg-type]
        self.runtime = RobotRuntime(config, pipeline, link, GatewayMetrics(),
                                    sample_period_s=SAMPLE_S, clock=self.clock,
                                    poll_phase_s=poll_phase_s)
        self.delivered: list[tuple[float, RobotStatus, GatewayStatusRecord | None]] = []
        self.runtime.run_job(threading.Event(), lambda status, record: self.delivered.append(
            (self.clock.now(), status, record)))
        pipeline.close()

    def writes(self, start_s: float = 0.0, end_s: float = math.inf):
        return [(t, r) for t, r in self.sink.written if start_s <= t < end_s]


@pytest.fixture(scope="module")
def calm(gust_recording):
    """The recording's calm opening: calibration, then monitoring, no gust."""
    first_gust_s = gust_recording.labels[0][0]
    return gust_recording.torque[: int((first_gust_s - 1.0) / SAMPLE_S)]


def test_writes_follow_the_polls_at_the_exact_write_period(calm, tmp_path):
    run = Run(calm, 20.0, tmp_path)
    writes = run.writes(1.0)
    times = np.array([t for t, _ in writes])
    # every write shares a poll's wake-up, one write period after the last, except a
    # verdict change, which goes at once (and the period starts again from it)
    assert set(times) <= set(run.source.polls)
    early = [i + 1 for i, gap in enumerate(np.diff(times)) if not math.isclose(gap, WRITE_S)]
    assert all(verdict(writes[i][1]) != verdict(writes[i - 1][1]) for i in early), early
    assert np.diff(times).max() == pytest.approx(WRITE_S)
    assert len(early) == 1  # calibrating -> monitoring
    assert [r.heartbeat for _, r in run.sink.written] == list(range(1, len(run.sink.written) + 1))
    # calibrating (not safe) first, then safe, and everything written was delivered
    safe = [r.safe_to_proceed for _, r in run.sink.written]
    assert not safe[0] and safe[-1]
    assert [record for _, _, record in run.delivered] == [r for _, r in run.sink.written]


def test_a_phased_robot_polls_on_its_own_phase_and_its_writes_ride_on_those_polls(
        calm, tmp_path):
    phase_s = 3 / 4 * POLL_S  # robot 3 of a fleet of 4
    run = Run(calm, 20.0, tmp_path, poll_phase_s=phase_s)
    polls = np.array(run.source.polls)
    np.testing.assert_allclose(polls, phase_s + POLL_S * np.arange(len(polls)), atol=1e-9)
    # the first write goes at once (the PLC hears of the gateway without waiting for a
    # poll); from the first poll on, every write shares a poll's wake-up, a period apart
    assert run.sink.written[0][0] == 0.0
    later = np.array([t for t, _ in run.writes(phase_s)])
    assert set(later) <= set(run.source.polls)
    assert np.diff(later).max() == pytest.approx(WRITE_S)
    assert run.sink.written[-1][1].safe_to_proceed


def test_a_gust_is_written_at_the_poll_that_judged_it(gust_recording, tmp_path):
    start_s, end_s = gust_recording.labels[0]
    run = Run(gust_recording.torque, end_s, tmp_path)
    flagged = [(t, r) for t, r in run.writes(start_s) if r.anomaly]
    assert flagged, "the gust was never flagged"
    first_s, first = flagged[0]
    before = [r for t, r in run.sink.written if t < first_s]
    assert before[-1].safe_to_proceed and not first.safe_to_proceed
    # a verdict change does not wait for the periodic write: it goes with its poll
    assert first_s in run.source.polls
    assert first_s - max(t for t, _ in run.writes() if t < first_s) < WRITE_S
    assert not any(r.safe_to_proceed for t, r in run.writes(first_s, end_s))


def test_while_the_source_is_down_the_writes_keep_their_period_and_never_say_safe(
        calm, tmp_path, caplog):
    down = (12.0, 15.0)
    with caplog.at_level(logging.WARNING, logger="gateway.runtime"):
        run = Run(calm, 20.0, tmp_path, down=down)
    assert all(r.safe_to_proceed for _, r in run.writes(down[0] - 1, down[0]))  # safe before
    during = run.writes(down[0], down[1])
    np.testing.assert_allclose(np.diff([t for t, _ in during]), WRITE_S, atol=1e-9)
    # the last samples read get older: never a "safe" on samples older than the PLC allows
    assert all(not r.safe_to_proceed for t, r in during if t > down[0] + STALE_S)
    assert caplog.text.count("event=link_down") == 1
    assert caplog.text.count("event=link_up") == 1
    assert run.writes(down[1] + 1)[-1][1].safe_to_proceed  # back, and safe again
    # OPC-UA heard of the outage at once, before the next write
    told = [t for t, status, record in run.delivered if record is None]
    assert told and down[0] <= told[0] < down[0] + POLL_S + 1e-9
    assert not any(status.safe_to_proceed for _, status, record in run.delivered if record is None)


def test_a_slow_step_never_writes_a_safe_on_old_samples(calm, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="gateway.runtime"):
        run = Run(calm, 20.0, tmp_path, slow_step_at_s=15.0)
    after = run.writes(15.0)
    assert not after[0][1].safe_to_proceed  # its samples were read 1 s before the write
    assert "event=stale_verdict" in caplog.text and "event=slow_step" in caplog.text
    assert after[-1][1].safe_to_proceed  # the next judged batch brings "safe" back


def test_a_failed_write_tells_opcua_not_safe_under_the_last_heartbeat(calm, tmp_path, caplog):
    failing = (14.0, 16.0)
    with caplog.at_level(logging.WARNING, logger="gateway.runtime"):
        run = Run(calm, 20.0, tmp_path, failing=failing)
    assert run.sink.failed and run.writes(failing[0] - 0.5, failing[0])[-1][1].safe_to_proceed
    last = run.writes(0, failing[0])[-1][1].heartbeat
    unwritten = [status for t, status, record in run.delivered
                 if record is None and failing[0] <= t < failing[1]]
    assert unwritten and all(not s.safe_to_proceed and s.heartbeat == last for s in unwritten)
    assert caplog.text.count("event=write_failed") == 1
    assert caplog.text.count("event=write_restored") == 1
    # failed writes keep the period: no burst of retries
    np.testing.assert_allclose(np.diff(run.sink.failed), WRITE_S, atol=1e-9)
