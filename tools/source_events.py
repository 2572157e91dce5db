"""A source's events in real time, for tests and benchmarks: poll on a PollSchedule.

The runtime's job polls the same way (gateway.runtime.robot); here the events
come out one by one, so a test can wait for the one it expects.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from gateway.plc import PollSchedule, SampleBatch, Source, SourceEvent

__all__ = ["collect_batches", "events_of", "next_event"]


def events_of(source: Source, poll_interval_s: float = 0.05) -> Iterator[SourceEvent]:
    """Every event of polling ``source`` every ``poll_interval_s``, in order, forever."""
    schedule = PollSchedule(source, poll_interval_s)
    while True:
        time.sleep(max(0.0, schedule.next_poll_s - time.monotonic()))
        yield from schedule.poll()


def next_event(events: Iterator[SourceEvent], kind: type, timeout_s: float = 10.0):
    """The next event of ``kind`` (for SampleBatch, one with samples or a gap)."""
    deadline = time.monotonic() + timeout_s
    for event in events:
        if isinstance(event, kind) and not (
                isinstance(event, SampleBatch) and not len(event) and not event.gaps):
            return event
        if time.monotonic() > deadline:
            break
    raise AssertionError(f"no {kind.__name__} within {timeout_s} s")


def collect_batches(events: Iterator[SourceEvent], for_s: float) -> list[SampleBatch]:
    """The batches of the next ``for_s`` seconds; any link event fails the caller's test."""
    batches = []
    deadline = time.monotonic() + for_s
    for event in events:
        assert isinstance(event, SampleBatch), f"unexpected {event}"
        batches.append(event)
        if time.monotonic() > deadline:
            break
    return batches
