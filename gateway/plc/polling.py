"""The one poll loop every source runs: fixed-rate polls, link events, backoff waits.

A source supplies ``poll()`` (one read; raises a PlcLinkError when the PLC
cannot be read, reconnecting inside when its backoff allows).
:class:`PollSchedule` says when to poll next and which link events a poll's
outcome means: a SampleBatch per successful poll (possibly empty, which itself
says "the PLC answered"), LinkDown once per outage, LinkUp when it ends.
:func:`poll_events` runs it on the event loop as a stream of
:class:`~gateway.plc.stream.SourceEvent`; the runtime's ADS job runs the same
schedule in the link's worker thread (gateway.runtime.robot).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Awaitable, Callable

from gateway.plc.errors import PlcLinkError
from gateway.plc.stream import LinkDown, LinkUp, SampleBatch, SourceEvent

__all__ = ["PollSchedule", "poll_events"]

_MIN_RETRY_WAIT_S = 0.01


class PollSchedule:
    """When to poll next, and the events a poll's outcome means.

    ``retry_in_s()`` says how long the source's backoff wants to wait before
    the next attempt; ``reconnects()`` how many reconnects it has made.
    """

    def __init__(self, poll_interval_s: float, retry_in_s: Callable[[], float],
                 reconnects: Callable[[], int]) -> None:
        self.poll_interval_s = poll_interval_s
        self._retry_in_s = retry_in_s
        self._reconnects = reconnects
        self.next_poll_s = time.monotonic()
        self.down = False

    def succeeded(self, batch: SampleBatch) -> list[SourceEvent]:
        """The events of a successful poll: LinkUp first if the link was down."""
        events: list[SourceEvent] = []
        if self.down:
            self.down = False
            events.append(LinkUp(time.monotonic(), self._reconnects()))
        events.append(batch)
        # Fixed-rate schedule; after a stall, start afresh instead of bursting.
        self.next_poll_s = max(self.next_poll_s + self.poll_interval_s, time.monotonic())
        return events

    def failed(self, error: PlcLinkError) -> list[SourceEvent]:
        """The events of a failed poll: LinkDown once per outage; next try after the backoff."""
        self.next_poll_s = time.monotonic() + max(self._retry_in_s(), _MIN_RETRY_WAIT_S)
        if self.down:
            return []
        self.down = True
        return [LinkDown(error, time.monotonic())]


async def poll_events(
    poll: Callable[[], Awaitable[SampleBatch]],
    *,
    poll_interval_s: float,
    retry_in_s: Callable[[], float],
    reconnects: Callable[[], int],
) -> AsyncIterator[SourceEvent]:
    """Poll forever on a :class:`PollSchedule`; never raises a PlcLinkError."""
    schedule = PollSchedule(poll_interval_s, retry_in_s, reconnects)
    while True:
        try:
            events = schedule.succeeded(await poll())
        except PlcLinkError as error:
            events = schedule.failed(error)
        for event in events:
            yield event
        await asyncio.sleep(max(0.0, schedule.next_poll_s - time.monotonic()))
