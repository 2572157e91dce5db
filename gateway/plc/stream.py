"""What a PLC source yields: sample batches with exact gap accounting, and link events.

Ring buffer to batches: turning snapshots into gap-free batches, or saying
exactly where they are not.

The PLC writes sample ``nSeq = k`` into slot ``k MOD 512`` every 10 ms task
cycle and then sets ``nSampleCount = k + 1``. The gateway reads the count and
the ring every ~50 ms. :class:`SequenceTracker` takes one such snapshot and
returns the samples not delivered before as a :class:`SampleBatch`, with the
accounting the safety logic needs:

- ``Gap.START``: first batch of this source; nothing came before it.
- ``Gap.OVERRUN``: more than 512 samples arrived since the last read; the
  oldest were overwritten. ``lost`` is exact.
- ``Gap.RESTART``: the count went backwards, or the sample we delivered last
  is no longer in its slot with the same time stamp while the count says it
  should be: the PLC restarted. ``lost`` counts the new run's samples that are
  gone already; how many the old run wrote after our last read is unknowable.
- ``Gap.TORN``: a slot in the range did not hold the expected ``nSeq``
  (overwritten between reading the count and the ring, or a torn read).
  That record is dropped and counted in ``lost``.

Any gap sets ``discontinuity``: the pipeline must not say "safe" until it has
evaluated enough fresh samples after it. Sequence numbers are UDINT and are
compared modulo 2**32, so a wrap after 497 days is not a restart.

Pure code (numpy only), shared by the ADS and OPC-UA sources.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from gateway.plc.layout import RING_LENGTH, UDINT_MODULUS

__all__ = ["Gap", "LinkDown", "LinkUp", "SampleBatch", "SequenceTracker", "SourceEvent"]

_HALF_RANGE = UDINT_MODULUS // 2


class Gap(enum.IntFlag):
    """Why a batch is not the seamless continuation of the previous one."""

    NONE = 0
    START = enum.auto()
    OVERRUN = enum.auto()
    RESTART = enum.auto()
    TORN = enum.auto()


@dataclass(frozen=True, eq=False)
class SampleBatch:
    """Samples read in one poll, oldest first.

    ``seq`` (uint32, n), ``dc_time`` (uint64 100 ns ticks since 1601, n),
    ``torque_nm`` (float64, n x 4, motors 1..4). ``seq`` strictly increases
    (mod 2**32) and has holes only where ``lost`` counted them. ``at_stop``
    and ``stop_id`` are the PLC's values at the time of the read, i.e. they
    belong to the newest sample. ``read_monotonic_s`` is ``time.monotonic()``
    when the read returned, for sample-to-write latency.
    """

    seq: np.ndarray
    dc_time: np.ndarray
    torque_nm: np.ndarray
    at_stop: bool
    stop_id: int
    lost: int
    gaps: Gap
    read_monotonic_s: float

    @property
    def discontinuity(self) -> bool:
        """True if samples before or inside this batch are missing or unknown."""
        return self.gaps != Gap.NONE

    def __len__(self) -> int:
        return int(self.seq.shape[0])


@dataclass(frozen=True)
class LinkDown:
    """The link to the PLC broke (or never came up); no batches until :class:`LinkUp`.

    Yielded once per outage, with the error that started it.
    """

    error: Exception
    at_monotonic_s: float


@dataclass(frozen=True)
class LinkUp:
    """The link is back after a :class:`LinkDown`; ``reconnects`` counts them so far."""

    at_monotonic_s: float
    reconnects: int


SourceEvent = SampleBatch | LinkDown | LinkUp


class SequenceTracker:
    """Remembers the last delivered sample and cuts new batches from snapshots."""

    def __init__(self) -> None:
        self._next_seq: int | None = None  # first sequence number not yet delivered
        self._last_dc_time: int | None = None  # dc time of sample _next_seq - 1

    @property
    def next_seq(self) -> int | None:
        """First sequence number not yet delivered (None before the first batch)."""
        return self._next_seq

    def take(
        self,
        sample_count: int,
        ring: np.ndarray,
        *,
        at_stop: bool,
        stop_id: int,
        read_monotonic_s: float,
    ) -> SampleBatch:
        """New samples in ``ring`` (a :data:`~gateway.plc.layout.SAMPLE_DTYPE` array of
        512 records) given ``nSampleCount`` read at the same time or before it."""
        count = int(sample_count) % UDINT_MODULUS
        gaps = Gap.NONE
        lost = 0
        available = min(count, RING_LENGTH)  # samples of this run the ring can hold
        if self._next_seq is None:
            gaps |= Gap.START
            start = count - available
        else:
            new = (count - self._next_seq) % UDINT_MODULUS
            if new >= _HALF_RANGE or self._restarted_under_us(count, ring):
                gaps |= Gap.RESTART
                start = count - available
                lost = start
                self._last_dc_time = None
            elif new > RING_LENGTH:
                gaps |= Gap.OVERRUN
                lost = new - RING_LENGTH
                start = (count - RING_LENGTH) % UDINT_MODULUS
            else:
                start = self._next_seq
        n_wanted = (count - start) % UDINT_MODULUS
        wanted = (np.arange(n_wanted, dtype=np.uint64) + start) % UDINT_MODULUS
        records = ring[wanted % RING_LENGTH]
        valid = records["seq"] == wanted
        n_torn = n_wanted - int(np.count_nonzero(valid))
        if n_torn:
            gaps |= Gap.TORN
            lost += n_torn
            records = records[valid]
        if n_wanted:
            newest = (count - 1) % UDINT_MODULUS
            complete = len(records) > 0 and int(records["seq"][-1]) == newest
            self._last_dc_time = int(records["dc_time"][-1]) if complete else None
        self._next_seq = count
        return SampleBatch(
            seq=records["seq"].astype(np.uint32),
            dc_time=records["dc_time"].astype(np.uint64),
            torque_nm=records["torque_nm"].astype(np.float64),
            at_stop=bool(at_stop),
            stop_id=int(stop_id),
            lost=lost,
            gaps=gaps,
            read_monotonic_s=read_monotonic_s,
        )

    def _restarted_under_us(self, count: int, ring: np.ndarray) -> bool:
        """True if the last delivered sample still has its slot but another time stamp.

        Catches a PLC restart whose new count has already passed ours, which
        the count alone cannot show.
        """
        if self._next_seq is None or self._last_dc_time is None:
            return False
        last_seq = (self._next_seq - 1) % UDINT_MODULUS
        if (count - last_seq) % UDINT_MODULUS > RING_LENGTH:
            return False  # slot already reused by a newer sample: nothing to compare
        record = ring[last_seq % RING_LENGTH]
        return int(record["seq"]) == last_seq and int(record["dc_time"]) != self._last_dc_time
