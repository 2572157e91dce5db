"""The mock PLC's task: a 10 ms cycle on absolute deadlines that joins the pieces.

Owns the cycle scheduler and what one cycle does, nothing else:

1. under the cycle lock, the replay writes the next sample's four torques
   and the cycle's DC time into the ST program's input GVL;
2. then MAIN runs (the ST executor), or with ``run_program=False`` the
   cycle fills the ring buffer itself (``aTorqueBuffer[nSeq MOD 512]``,
   ``nSampleCount``, ``bAtStop``, ``nStopId``) as docs/INTERFACES.md section 3 says.

Deadlines are absolute (``start + k * period``), so nothing drifts; a cycle
that starts late is measured (lateness) and the next ones catch up back to
back. When the machine falls more than ``max_behind_cycles`` behind the
schedule (too slow for the requested speed) it warns once, re-anchors the
schedule at "now" and reports it in the summary: the simulated DC time
still advances exactly 10 ms per cycle, only wall time stretches.
"""

from __future__ import annotations

import array
import datetime as dt
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from plc_mock.ads.state import PlcRunState

__all__ = ["CYCLE_S", "CycleSummary", "PlcTask", "ProgramRuntime", "dc_time_100ns"]

CYCLE_S = 0.010  # the 10 ms PLC task (simulated time per cycle, always)
_DC_TICKS_PER_S = 10_000_000  # DC time: 100 ns units
_DC_EPOCH = dt.datetime(1601, 1, 1, tzinfo=dt.UTC)


def dc_time_100ns(moment: dt.datetime) -> int:
    """``moment`` as TwinCAT DC time (100 ns units since 1601-01-01 UTC).

    A naive datetime (the recordings' ``starttimeE``) is taken as UTC.
    """
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=dt.UTC)
    delta = moment - _DC_EPOCH
    return (delta.days * 86_400 + delta.seconds) * _DC_TICKS_PER_S + delta.microseconds * 10


class ProgramRuntime(Protocol):
    """What the task needs from the ST executor."""

    def read_bytes(self, name: str) -> bytes: ...

    def write_bytes(self, name: str, data: bytes) -> None: ...

    def cycle(self) -> None: ...


@dataclass(frozen=True)
class CycleSummary:
    """Timing of a finished run. Lateness = cycle start minus its deadline."""

    cycles: int
    wall_s: float
    speed_requested: float
    speed_achieved: float
    lateness_median_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    overruns: int  # cycles that started a whole period or more late
    reanchors: int  # times the schedule was given up because it fell too far behind
    cycle_work_median_ms: float
    cycle_work_max_ms: float

    @property
    def fell_behind(self) -> bool:
        return self.reanchors > 0

    def text(self) -> str:
        line = (
            f"cycles={self.cycles} wall_s={self.wall_s:.3f} speed={self.speed_achieved:.2f}x"
            f" (requested {self.speed_requested:g}x)"
            f" lateness_ms median={self.lateness_median_ms:.3f}"
            f" p99={self.lateness_p99_ms:.3f} max={self.lateness_max_ms:.3f}"
            f" overruns={self.overruns} work_ms median={self.cycle_work_median_ms:.3f}"
            f" max={self.cycle_work_max_ms:.3f}"
        )
        if self.fell_behind:
            line += (f"\nWARNING: too slow for --speed {self.speed_requested:g}: fell behind the"
                     f" schedule {self.reanchors} time(s); reached {self.speed_achieved:.2f}x")
        return line


class PlcTask:
    """The cyclic task. ``cycle_body(k)`` does cycle ``k``'s work (under ``lock``)
    and returns False when there is nothing left to do.

    ``run`` returns when ``cycles`` cycles have run (None: no limit), the
    body returned False, or ``stop`` is set; it returns the timing summary.
    While ``run_state`` is not RUN (an ADS WriteControl STOP) no cycle runs;
    on RUN the schedule starts afresh from then. ``after_cycle()`` runs after
    each cycle's body, still under ``lock`` (the ADS notifications' sampling).
    """

    def __init__(self, cycle_body: Callable[[int], bool], lock: threading.RLock, *,
                 speed: float = 1.0, max_behind_cycles: int = 50,
                 warn: Callable[[str], None] | None = None,
                 run_state: PlcRunState | None = None,
                 after_cycle: Callable[[], None] | None = None) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.cycle_body = cycle_body
        self.lock = lock
        self.speed = speed
        self.period_s = CYCLE_S / speed
        self.max_behind_cycles = max_behind_cycles
        self.warn = warn or (lambda text: print(text, file=sys.stderr, flush=True))
        self.cycles_done = 0
        self.run_state = run_state
        self.after_cycle = after_cycle

    def run(self, stop: threading.Event, cycles: int | None = None) -> CycleSummary:
        lateness_s = array.array("f")
        work_s = array.array("f")
        reanchors = 0
        period = self.period_s
        clock = time.perf_counter
        started = anchor = clock()
        anchor_cycle = 0
        k = 0
        while not stop.is_set() and (cycles is None or k < cycles):
            if self.run_state is not None and not self.run_state.running:
                self.run_state.wait_running(stop)
                anchor, anchor_cycle = clock(), k  # no burst of catch-up cycles after STOP
                continue
            deadline = anchor + (k - anchor_cycle) * period
            now = clock()
            if deadline > now:
                # sleep, not Event.wait: a signal handler sets ``stop`` and the
                # longest sleep is one period (10 ms at speed 1).
                time.sleep(deadline - now)
                now = clock()
            late = now - deadline
            if late > self.max_behind_cycles * period:
                if reanchors == 0:
                    self.warn(f"WARNING: plc-mock too slow for --speed {self.speed:g}:"
                              f" {late / period:.0f} cycles behind at cycle {k};"
                              " re-anchoring the schedule (sim time stays 10 ms per cycle)")
                reanchors += 1
                anchor, anchor_cycle = now, k
            with self.lock:
                if self.run_state is not None and not self.run_state.running:
                    continue  # stopped while this cycle waited for its deadline
                more = self.cycle_body(k)
                if more and self.after_cycle is not None:
                    self.after_cycle()
            if not more:
                break
            lateness_s.append(late)
            work_s.append(clock() - now)
            k += 1
            self.cycles_done = k
        wall_s = clock() - started
        return self._summary(k, wall_s, lateness_s, work_s, reanchors)

    def _summary(self, cycles: int, wall_s: float, lateness_s: array.array,
                 work_s: array.array, reanchors: int) -> CycleSummary:
        late = np.frombuffer(lateness_s, dtype=np.float32) if cycles else np.zeros(1)
        work = np.frombuffer(work_s, dtype=np.float32) if cycles else np.zeros(1)
        return CycleSummary(
            cycles=cycles,
            wall_s=wall_s,
            speed_requested=self.speed,
            speed_achieved=(cycles * CYCLE_S / wall_s) if wall_s > 0 else 0.0,
            lateness_median_ms=float(np.median(late)) * 1e3,
            lateness_p99_ms=float(np.percentile(late, 99)) * 1e3,
            lateness_max_ms=float(late.max()) * 1e3,
            overruns=int(np.count_nonzero(late >= self.period_s)),
            reanchors=reanchors,
            cycle_work_median_ms=float(np.median(work)) * 1e3,
            cycle_work_max_ms=float(work.max()) * 1e3,
        )
