"""The clock the runtime's schedule reads and waits on.

Production uses :data:`MONOTONIC` (``time.monotonic``, which the sources
also stamp their batches with, ``SampleBatch.read_monotonic_s``). A test
injects a clock of its own to run the schedule in simulated time: waiting
then advances the clock instead of sleeping.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

__all__ = ["MONOTONIC", "Clock", "MonotonicClock"]


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on a monotonic scale (only differences mean anything)."""
        ...

    def wait(self, stop: threading.Event, until_s: float) -> bool:
        """Block until ``now() >= until_s`` or ``stop`` is set; True if stopped."""
        ...


class MonotonicClock:
    """Real time: ``time.monotonic``, and ``stop.wait`` for the rest of the wait."""

    def now(self) -> float:
        return time.monotonic()

    def wait(self, stop: threading.Event, until_s: float) -> bool:
        return stop.wait(max(0.0, until_s - time.monotonic()))


MONOTONIC: Clock = MonotonicClock()
