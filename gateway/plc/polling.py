"""The one poll loop every source runs: fixed-rate polls, link events, backoff waits.

A source supplies ``poll()`` (one read; raises a PlcLinkError when the PLC
cannot be read, reconnecting inside when its backoff allows) and
:func:`poll_events` turns it into the event stream of
:class:`~gateway.plc.stream.SourceEvent`: a SampleBatch per successful poll
(possibly empty, which itself says "the PLC answered"), LinkDown once per
outage, LinkUp when it ends.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Awaitable, Callable

from gateway.plc.errors import PlcLinkError
from gateway.plc.stream import LinkDown, LinkUp, SampleBatch, SourceEvent

__all__ = ["poll_events"]

_MIN_RETRY_WAIT_S = 0.01


async def poll_events(
    poll: Callable[[], Awaitable[SampleBatch]],
    *,
    poll_interval_s: float,
    retry_in_s: Callable[[], float],
    reconnects: Callable[[], int],
) -> AsyncIterator[SourceEvent]:
    """Poll forever at ``poll_interval_s``; never raises a PlcLinkError.

    ``retry_in_s()`` says how long the source's backoff wants to wait before
    the next attempt; ``reconnects()`` how many reconnects it has made.
    """
    down = False
    next_poll_s = time.monotonic()
    while True:
        try:
            batch = await poll()
        except PlcLinkError as error:
            if not down:
                down = True
                yield LinkDown(error, time.monotonic())
            await asyncio.sleep(max(retry_in_s(), _MIN_RETRY_WAIT_S))
            next_poll_s = time.monotonic()
            continue
        if down:
            down = False
            yield LinkUp(time.monotonic(), reconnects())
        yield batch
        # Fixed-rate schedule; after a stall, start afresh instead of bursting.
        next_poll_s = max(next_poll_s + poll_interval_s, time.monotonic())
        await asyncio.sleep(next_poll_s - time.monotonic())
