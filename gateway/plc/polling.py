"""What the runtime polls, and when: the :class:`Source` protocol and the :class:`PollSchedule`.

A source's ``poll()`` makes one read and blocks until it is done; it raises
a PlcLinkError when the PLC cannot be read, reconnecting inside when its
backoff allows. :class:`~gateway.plc.ads_link.AdsSource` and
:class:`~gateway.plc.opcua_source.OpcUaSource` are the two. The schedule
says when to poll next and which link events a poll's outcome means: a
SampleBatch per successful poll (possibly empty, which itself says "the PLC
answered"), LinkDown once per outage, LinkUp when it ends. The runtime's one
job per robot (:mod:`gateway.runtime.robot`) runs it.
"""

from __future__ import annotations

from typing import Protocol

from gateway.clock import MONOTONIC, Clock
from gateway.plc.errors import PlcLinkError
from gateway.plc.stream import LinkDown, LinkUp, SampleBatch, SourceEvent

__all__ = ["PollSchedule", "Source"]

_MIN_RETRY_WAIT_S = 0.01


class Source(Protocol):
    """Where a robot's samples come from."""

    @property
    def reconnects(self) -> int:
        """Successful connects after the first."""
        ...

    def poll(self) -> SampleBatch:
        """One read of the new samples (blocking); a PlcLinkError if the PLC cannot be read."""
        ...

    def seconds_until_retry(self) -> float:
        """How long the backoff wants to wait before the next connect attempt."""
        ...

    def close(self) -> None:
        """Disconnect (a later poll connects again)."""
        ...


class PollSchedule:
    """When to poll ``source`` next, and the events a poll's outcome means."""

    def __init__(self, source: Source, poll_interval_s: float, clock: Clock = MONOTONIC, *,
                 phase_s: float = 0.0) -> None:
        """The first poll is ``phase_s`` from now, then one every ``poll_interval_s``."""
        self.source = source
        self.poll_interval_s = poll_interval_s
        self.clock = clock
        self.next_poll_s = clock.now() + phase_s
        self.down = False

    def poll(self) -> list[SourceEvent]:
        """Poll the source once; the events its outcome means (never raises a PlcLinkError)."""
        try:
            batch = self.source.poll()
        except PlcLinkError as error:
            return self._failed(error)
        return self._succeeded(batch)

    def _succeeded(self, batch: SampleBatch) -> list[SourceEvent]:
        events: list[SourceEvent] = []
        if self.down:
            self.down = False
            events.append(LinkUp(self.clock.now(), self.source.reconnects))
        events.append(batch)
        # Fixed-rate schedule; after a stall, start afresh instead of bursting.
        self.next_poll_s = max(self.next_poll_s + self.poll_interval_s, self.clock.now())
        return events

    def _failed(self, error: PlcLinkError) -> list[SourceEvent]:
        self.next_poll_s = self.clock.now() + max(self.source.seconds_until_retry(),
                                                  _MIN_RETRY_WAIT_S)
        if self.down:
            return []
        self.down = True
        return [LinkDown(error, self.clock.now())]
