"""Scoring of anomaly flags against true anomaly intervals (the paper's protocol).

This module owns the one scoring function that the CLI, the tests and the
benchmarks use. It is pure numpy and has no side effects.

Protocol (paper, section 5; docs/INTERFACES.md section 2):

* TP % is the share of true anomaly time that is flagged.
* TN % is the share of normal time that is not flagged.
* The calibration period and a guard of ``guard_s`` (30 s) after the end of
  each anomaly count for neither, because the platform is still settling.
* An event is detected when any sample inside it is flagged; its latency is
  the time from its start to the first flagged sample at or after the start.
* A false alarm is a rising edge of the flag in scored normal time; the rate
  is per hour of scored normal time.

Intervals are half-open, ``start_s <= t < end_s``, in recording seconds. Every
sample stands for the same time (the recording's 10 ms period), so shares of
samples are shares of time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["EventScore", "Score", "flag_intervals", "score_flags", "GUARD_S"]

GUARD_S = 30.0


@dataclass(frozen=True)
class EventScore:
    """One true anomaly interval and how the flags met it."""

    start_s: float
    end_s: float
    detected: bool
    latency_s: float | None  # None when not detected


@dataclass(frozen=True)
class Score:
    """Scores of one flag sequence. Percentages are None when undefined
    (no anomaly time for TP, no scored normal time for TN, no events)."""

    tp_pct: float | None
    tn_pct: float | None
    event_recall_pct: float | None
    false_alarms_per_hour: float | None
    events: tuple[EventScore, ...]

    def as_dict(self) -> dict:
        return {
            "tp_pct": self.tp_pct,
            "tn_pct": self.tn_pct,
            "event_recall_pct": self.event_recall_pct,
            "false_alarms_per_hour": self.false_alarms_per_hour,
            "events": [
                {
                    "start_s": e.start_s,
                    "end_s": e.end_s,
                    "detected": e.detected,
                    "latency_s": e.latency_s,
                }
                for e in self.events
            ],
        }


def _in_intervals(time_s: np.ndarray, intervals: Sequence[tuple[float, float]]) -> np.ndarray:
    """Boolean mask of samples inside any half-open interval [start, end)."""
    mask = np.zeros(time_s.shape, dtype=bool)
    for start_s, end_s in intervals:
        lo, hi = np.searchsorted(time_s, [start_s, end_s], side="left")
        mask[lo:hi] = True
    return mask


def flag_intervals(time_s: np.ndarray, flags: np.ndarray) -> list[tuple[float, float]]:
    """Closed intervals [first flagged sample time, last flagged sample time]
    of each run of raised flags, sample-exact."""
    flags = np.asarray(flags, dtype=bool)
    if flags.size == 0:
        return []
    edges = np.diff(flags.astype(np.int8), prepend=0, append=0)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return [(float(time_s[a]), float(time_s[b])) for a, b in zip(starts, ends, strict=True)]


def score_flags(
    time_s: np.ndarray,
    flags: np.ndarray,
    labels: Sequence[tuple[float, float]],
    calibration_s: float,
    guard_s: float = GUARD_S,
) -> Score:
    """Score anomaly ``flags`` (bool, one per sample) against true ``labels``.

    ``time_s`` must be increasing and the same length as ``flags``. Raises
    ValueError when the shapes disagree or a label interval is inverted.
    """
    time_s = np.asarray(time_s, dtype=np.float64)
    flags = np.asarray(flags, dtype=bool)
    if time_s.shape != flags.shape or time_s.ndim != 1:
        raise ValueError(
            f"time_s and flags must be 1-D and equally long, got {time_s.shape} and {flags.shape}"
        )
    labels = sorted((float(a), float(b)) for a, b in labels)
    for start_s, end_s in labels:
        if not end_s > start_s:
            raise ValueError(f"label interval ({start_s}, {end_s}) does not end after it starts")

    scored = time_s >= calibration_s
    anomalous = _in_intervals(time_s, labels)
    guard = _in_intervals(time_s, [(end, end + guard_s) for _, end in labels]) & ~anomalous
    positives = scored & anomalous
    negatives = scored & ~anomalous & ~guard

    n_pos = int(positives.sum())
    n_neg = int(negatives.sum())
    tp_pct = 100.0 * int((flags & positives).sum()) / n_pos if n_pos else None
    tn_pct = 100.0 * int((~flags & negatives).sum()) / n_neg if n_neg else None

    rising = flags & ~np.concatenate(([False], flags[:-1]))
    if n_neg:
        period_s = float(np.median(np.diff(time_s))) if time_s.size > 1 else 0.0
        normal_hours = n_neg * period_s / 3600.0
        false_alarms = int((rising & negatives).sum())
        false_alarms_per_hour = false_alarms / normal_hours if normal_hours > 0 else None
    else:
        false_alarms_per_hour = None

    events = []
    flagged_idx = np.flatnonzero(flags)
    for start_s, end_s in labels:
        lo, hi = np.searchsorted(time_s, [start_s, end_s], side="left")
        first = np.searchsorted(flagged_idx, lo, side="left")
        if first < flagged_idx.size and flagged_idx[first] < hi:
            latency_s = float(time_s[flagged_idx[first]] - start_s)
            events.append(EventScore(start_s, end_s, True, latency_s))
        else:
            events.append(EventScore(start_s, end_s, False, None))
    recall = 100.0 * sum(e.detected for e in events) / len(events) if events else None

    return Score(tp_pct, tn_pct, recall, false_alarms_per_hour, tuple(events))
