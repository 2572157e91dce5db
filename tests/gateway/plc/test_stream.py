"""Gap accounting of the sequence tracker, on ring snapshots built in memory."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.plc.layout import RING_LENGTH, SAMPLE_DTYPE
from gateway.plc.stream import Gap, SequenceTracker


class Ring:
    """A PLC ring buffer in memory: slot = nSeq MOD 512."""

    def __init__(self, dc_base: int = 1_000_000):
        self.records = np.zeros(RING_LENGTH, dtype=SAMPLE_DTYPE)
        self.count = 0
        self.dc_base = dc_base

    def produce(self, n: int) -> None:
        seq = (np.arange(n, dtype=np.uint64) + self.count) % 2**32
        self.records["seq"][seq % RING_LENGTH] = seq
        self.records["dc_time"][seq % RING_LENGTH] = self.dc_base + seq * 100_000
        self.records["torque_nm"][seq % RING_LENGTH] = (seq % 1000)[:, None] / 4.0
        self.count = int((self.count + n) % 2**32)

    def take(self, tracker: SequenceTracker, count: int | None = None):
        return tracker.take(
            self.count if count is None else count,
            self.records.copy(),
            at_stop=True,
            stop_id=3,
            read_monotonic_s=0.0,
        )


def test_first_batch_is_a_start_and_holds_everything_in_the_ring():
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(7)
    batch = ring.take(tracker)
    assert batch.seq.tolist() == list(range(7))
    assert batch.gaps == Gap.START and batch.discontinuity and batch.lost == 0
    assert batch.torque_nm.dtype == np.float64 and batch.torque_nm.shape == (7, 4)
    assert batch.at_stop and batch.stop_id == 3


def test_consecutive_batches_are_seamless():
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(600)
    first = ring.take(tracker)
    assert first.seq.tolist() == list(range(88, 600))  # the ring holds the newest 512
    seen = []
    for n in (5, 0, 511, 512):
        ring.produce(n)
        batch = ring.take(tracker)
        assert batch.gaps == Gap.NONE and batch.lost == 0 and not batch.discontinuity
        seen.extend(batch.seq.tolist())
    assert seen == list(range(600, 600 + 5 + 511 + 512))
    assert batch.torque_nm[:, 0].tolist() == ((np.array(seen[-512:]) % 1000) / 4.0).tolist()


@pytest.mark.parametrize("extra", [1, 2, 100, 5000])
def test_overrun_counts_exactly_the_overwritten_samples(extra):
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(10)
    ring.take(tracker)
    ring.produce(RING_LENGTH + extra)
    batch = ring.take(tracker)
    assert batch.gaps == Gap.OVERRUN and batch.discontinuity
    assert batch.lost == extra
    assert batch.seq.tolist() == list(range(10 + extra, 10 + RING_LENGTH + extra))


def test_count_going_backwards_is_a_restart():
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(300)
    ring.take(tracker)
    restarted = Ring(dc_base=9_000_000)
    restarted.produce(40)
    batch = restarted.take(tracker)
    assert batch.gaps == Gap.RESTART and batch.discontinuity
    assert batch.lost == 0  # all 40 samples of the new run are still in the ring
    assert batch.seq.tolist() == list(range(40))


def test_restart_that_ran_past_our_count_is_seen_by_the_time_stamp():
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(100)
    ring.take(tracker)
    restarted = Ring(dc_base=5_555_555)  # new run, same numbers, other time base
    restarted.produce(300)
    batch = restarted.take(tracker)
    assert batch.gaps == Gap.RESTART and batch.lost == 0
    assert batch.seq.tolist() == list(range(300))


def test_restart_that_ran_far_past_our_count_is_still_a_discontinuity():
    # Our last sample's slot is reused, so nothing tells a restart from an
    # overrun; either way the batch is marked and the loss is a lower bound.
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(100)
    ring.take(tracker)
    restarted = Ring(dc_base=5_555_555)
    restarted.produce(700)
    batch = restarted.take(tracker)
    assert batch.gaps == Gap.OVERRUN and batch.discontinuity
    assert batch.lost == 700 - 100 - RING_LENGTH
    assert batch.seq.tolist() == list(range(700 - RING_LENGTH, 700))


def test_restart_to_zero_samples_then_resume():
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(50)
    ring.take(tracker)
    restarted = Ring(dc_base=7)
    batch = restarted.take(tracker)
    assert batch.gaps == Gap.RESTART and len(batch) == 0 and batch.lost == 0
    restarted.produce(3)
    batch = restarted.take(tracker)
    assert batch.gaps == Gap.NONE and batch.seq.tolist() == [0, 1, 2]


def test_a_slot_with_the_wrong_seq_is_dropped_and_counted():
    # Count read first, then the ring (two reads): the PLC wrote 2 more
    # samples in between and overwrote the two oldest slots of our range.
    ring, tracker = Ring(), SequenceTracker()
    ring.produce(100)
    ring.take(tracker)
    ring.produce(RING_LENGTH)
    count_read_first = ring.count
    ring.produce(2)
    batch = ring.take(tracker, count=count_read_first)
    assert batch.gaps == Gap.TORN and batch.lost == 2
    assert batch.seq.tolist() == list(range(102, 100 + RING_LENGTH))
    ring.produce(1)  # the two newer samples were not counted yet: they come next, seamless
    batch = ring.take(tracker)
    assert batch.gaps == Gap.NONE and batch.seq.tolist() == [612, 613, 614]


def test_sequence_wraps_at_2_pow_32_without_a_gap():
    ring, tracker = Ring(), SequenceTracker()
    ring.count = 2**32 - 5
    ring.produce(3)
    ring.take(tracker)
    ring.produce(6)
    batch = ring.take(tracker)
    assert batch.gaps == Gap.NONE and batch.lost == 0
    assert batch.seq.tolist() == [2**32 - 2, 2**32 - 1, 0, 1, 2, 3]
    assert batch.seq.dtype == np.uint32


def test_opcua_source_reads_exactly_the_slots_the_tracker_needs():
    from gateway.plc.opcua_source import OpcUaSource

    source = OpcUaSource("opc.tcp://127.0.0.1:1")  # never connected: slot planning only
    assert source._slots_to_read(3) == [0, 1, 2]  # first poll: everything there is
    assert source._slots_to_read(1000) == [k % 512 for k in range(488, 1000)]
    ring = Ring()
    ring.produce(100)
    ring.take(source._tracker)
    # Steady state: from our last sample (the restart check) to the newest.
    assert source._slots_to_read(105) == [99, 100, 101, 102, 103, 104]
    # Overrun: the newest full ring only.
    assert source._slots_to_read(100 + 600) == [k % 512 for k in range(700 - 512, 700)]
    # Count went backwards (restart): what the new run has.
    assert source._slots_to_read(4) == [0, 1, 2, 3]
