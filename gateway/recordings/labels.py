"""Reader of label logs: the true anomaly intervals of a recording.

::

    REALES
    Anomalía 1. Time: 00:10:00-00:20:00 h
    Anomalía 2. Time: 00:30:00-00:40:00 h

Each line UTF-8 or Latin-1 (at most 64 KiB), "Anomalía" or "Anomalia", ``HH:MM:SS`` with optional
fractional seconds and hours past 23. The seconds are computed from the
decimal digits in one ``float()`` (``"HH:MM:SS.ff"`` -> ``float("<total>.ff")``),
so they are exact and ``write_labels`` round-trips any float.
"""

from __future__ import annotations

import re
from pathlib import Path

from ._lines import bounded_lines, decode
from .errors import RecordingError

__all__ = ["read_labels"]

_CLOCK = r"(\d+):(\d{1,2}):(\d{1,2})(?:\.(\d+))?"
_LABEL = re.compile(
    rf"^\s*Anomal[ií]a\s*(\d+)\s*\.?\s*Time\s*:\s*{_CLOCK}\s*-\s*{_CLOCK}\s*h?\s*$",
    re.IGNORECASE,
)
_TITLE = re.compile(r"^\s*REALES\s*$", re.IGNORECASE)
_EXPECTED = "expected 'Anomalía <n>. Time: HH:MM:SS-HH:MM:SS h'"


def read_labels(path: str | Path) -> list[tuple[float, float]]:
    """The ``(start_s, end_s)`` anomaly intervals of a label log, in file order.

    Raises RecordingError (file, line, reason) for a line that is neither the
    ``REALES`` title, blank, nor an anomaly line, for minutes or seconds of
    60 or more, and for an interval whose end is not after its start.
    OSError if the file cannot be read.
    """
    path = Path(path)
    with open(path, "rb") as handle:
        return [interval for number, raw in bounded_lines(path, handle)
                if (interval := _interval(path, number, decode(raw))) is not None]


def _interval(path: Path, number: int, line: str) -> tuple[float, float] | None:
    """The interval of one label line; None for a blank line or the title."""
    if not line.strip() or _TITLE.match(line):
        return None
    match = _LABEL.match(line)
    if match is None:
        raise RecordingError(path, number, f"not a label line: {_EXPECTED}", line)
    start_s = _seconds(path, number, line, *match.group(2, 3, 4, 5))
    end_s = _seconds(path, number, line, *match.group(6, 7, 8, 9))
    if not end_s > start_s:
        raise RecordingError(
            path, number, f"interval end {end_s!r} s is not after its start {start_s!r} s", line
        )
    return start_s, end_s


def _seconds(
    path: Path, number: int, line: str, hours: str, minutes: str, seconds: str, fraction: str | None
) -> float:
    if int(minutes) >= 60 or int(seconds) >= 60:
        raise RecordingError(
            path, number, f"minutes and seconds must be below 60 in {hours}:{minutes}:{seconds}",
            line,
        )
    whole_s = int(hours) * 3600 + int(minutes) * 60 + int(seconds)
    return float(f"{whole_s}.{fraction or '0'}")
