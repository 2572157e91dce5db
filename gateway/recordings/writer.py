"""Writers of recording files and label logs (the paper authors' text format).

Numbers are written in fixed point with a set number of decimals, formatted
with numpy on whole blocks of rows (no Python object per value), so a 12-hour
recording (4.32 million lines) is written in seconds.

Exactness: a value ``x`` written with ``d`` decimals is read back as exactly
``np.round(x, d)`` (the text is the decimal digits of ``rint(x * 10**d)``, and
``float()`` of that text is the double nearest to it, which is what
``np.round`` computes). So values that are already multiples of ``10**-d``
(the simulator quantises torques to 1e-4 N·m, like the authors' files) come
back bit for bit.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from decimal import Decimal
from pathlib import Path

import numpy as np

from gateway._atomic import atomic_write

__all__ = ["write_recording", "write_labels"]

_ROWS_PER_BLOCK = 100_000  # ~17 MB of text per block: fast, and memory stays small
_MAX_EXACT = 2.0**53  # integers above this are not exact in float64


def write_recording(
    path: str | Path,
    time_s: np.ndarray,
    torque: np.ndarray,
    calibration_s: float,
    *,
    duration_s: float | None = None,
    sync_s: float = 0.0,
    start_datetime: dt.datetime | None = None,
    position: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
    time_decimals: int = 2,
    torque_decimals: int = 4,
    motion_decimals: int = 3,
) -> None:
    """Write a recording file atomically (temporary file, then rename).

    ``time_s`` (n,) must be finite and strictly increasing once rounded to
    ``time_decimals`` (2: the 10 ms sample period of the authors' files).
    ``torque`` (n, 4) in N·m is written with ``torque_decimals`` (4, as the
    authors did); ``read_recording`` returns exactly
    ``np.round(torque, torque_decimals)`` and ``np.round(time_s, time_decimals)``.
    ``position``/``velocity`` (n, 4), when given, are written with
    ``motion_decimals``; when None the fields are left out. ``start_datetime``
    (naive, the clock time of the first sample, as ``read_recording`` returns
    it) fills each line's ``starttimeE`` (plus the line's time since the first
    sample, to the microsecond); when None that field is left out. ``duration_s`` (the
    ``Tiempo`` header) defaults to the last time plus one sample period,
    rounded to whole seconds.

    Raises ValueError for wrong shapes, non-finite values, times that are
    not strictly increasing after rounding, or values too large to write
    exactly.
    """
    time_s = np.asarray(time_s, dtype=np.float64)
    torque = np.asarray(torque, dtype=np.float64)
    n = time_s.shape[0] if time_s.ndim == 1 else -1
    if n < 1:
        raise ValueError(f"time_s must be a non-empty 1-D array, got shape {time_s.shape}")
    given = {"Position": position, "Velocity": velocity}
    for name, values in {"torque": torque, **given}.items():
        if values is not None and np.shape(values) != (n, 4):
            raise ValueError(f"{name} must have shape ({n}, 4), got {np.shape(values)}")
    motion = {k: np.asarray(v, dtype=np.float64) for k, v in given.items() if v is not None}
    for name, values in {"time_s": time_s, "torque": torque, **motion}.items():
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name} holds non-finite values (NaN or inf)")
    written_time_s = np.round(time_s, time_decimals)
    if n > 1 and not np.all(np.diff(written_time_s) > 0):
        bad = int(np.flatnonzero(np.diff(written_time_s) <= 0)[0]) + 1
        raise ValueError(
            f"time_s must be strictly increasing after rounding to {time_decimals} decimals; "
            f"row {bad} ({time_s[bad]!r}) does not follow row {bad - 1} ({time_s[bad - 1]!r})"
        )
    if duration_s is None:
        period_s = float(written_time_s[-1] - written_time_s[-2]) if n > 1 else 0.0
        duration_s = float(round(written_time_s[-1] + period_s))
    if start_datetime is not None:
        if start_datetime.tzinfo is not None:
            raise ValueError("start_datetime must be naive (local clock time, as in the files)")
        start_us = np.datetime64(start_datetime.replace(tzinfo=None), "us")

    header = (
        f"Tiempo: {_number_text(duration_s)} s\n"
        f"Calibracion: {_number_text(calibration_s)} s\n"
        f"Sync: {_number_text(sync_s)} s\n"
    )
    with atomic_write(path) as handle:
        handle.write(header.encode("ascii"))
        for first in range(0, n, _ROWS_PER_BLOCK):
            rows = slice(first, min(first + _ROWS_PER_BLOCK, n))
            count = rows.stop - rows.start
            pieces = [_literal("#", count), _fixed_point(np.arange(rows.start, rows.stop), 0)]
            if start_datetime is not None:
                offset_s = written_time_s[rows] - written_time_s[0]
                offset_us = np.rint(offset_s * 1e6).astype("timedelta64[us]")
                pieces += [_literal(", starttimeE: ", count), _datetimes(start_us + offset_us)]
            pieces += [
                _literal(", starttime: ", count),
                _fixed_point(time_s[rows], time_decimals),
                _literal("s, Data: ", count),
                *_tuple(torque[rows], torque_decimals),
            ]
            for name, values in motion.items():
                pieces += [_literal(f", {name}: ", count), *_tuple(values[rows], motion_decimals)]
            pieces.append(_literal("\n", count))
            block = np.concatenate(pieces, axis=1).ravel()
            handle.write(block[block != 0].tobytes())  # 0 bytes pad the variable widths


def write_labels(path: str | Path, intervals: Sequence[tuple[float, float]]) -> None:
    """Write a label log (UTF-8) atomically, one ``Anomalía k. Time: ...`` line per interval.

    ``intervals`` are ``(start_s, end_s)`` pairs in recording seconds with
    ``0 <= start_s < end_s``. Times are written ``HH:MM:SS`` with as many
    fractional digits as the float needs, so ``read_labels`` returns exactly
    the floats given. Raises ValueError for negative, non-finite or empty
    intervals.
    """
    lines = ["REALES"]
    for number, (start_s, end_s) in enumerate(intervals, start=1):
        start_s, end_s = float(start_s), float(end_s)
        if not (math.isfinite(start_s) and math.isfinite(end_s) and 0 <= start_s < end_s):
            raise ValueError(
                f"interval {number} ({start_s!r}, {end_s!r}) must satisfy 0 <= start_s < end_s"
            )
        lines.append(f"Anomalía {number}. Time: {_clock_text(start_s)}-{_clock_text(end_s)} h")
    with atomic_write(path) as handle:
        handle.write(("\n".join(lines) + "\n").encode("utf-8"))


def _number_text(value: float) -> str:
    """Shortest text that ``float()`` reads back as ``value`` (integers without '.0')."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"header values must be finite, got {value!r}")
    return str(int(value)) if value.is_integer() and abs(value) < _MAX_EXACT else repr(value)


def _clock_text(seconds: float) -> str:
    """``HH:MM:SS[.fff]`` whose digits are those of ``repr(seconds)``, hence exact."""
    whole, _, fraction = format(Decimal(repr(seconds)), "f").partition(".")
    whole_s = int(whole)
    hours, rest = divmod(whole_s, 3600)
    minutes, secs = divmod(rest, 60)
    text = f"{hours:02d}:{minutes:02d}:{secs:02d}"
    fraction = fraction.rstrip("0")
    return f"{text}.{fraction}" if fraction else text


def _literal(text: str, count: int) -> np.ndarray:
    return np.broadcast_to(np.frombuffer(text.encode("ascii"), dtype=np.uint8), (count, len(text)))


def _tuple(values: np.ndarray, decimals: int) -> list[np.ndarray]:
    """Columns of ``(a, b, c, d)`` for an (m, 4) block."""
    count = values.shape[0]
    pieces = [_literal("(", count)]
    for column in range(values.shape[1]):
        if column:
            pieces.append(_literal(", ", count))
        pieces.append(_fixed_point(values[:, column], decimals))
    pieces.append(_literal(")", count))
    return pieces


def _fixed_point(values: np.ndarray, decimals: int) -> np.ndarray:
    """ASCII of each value with ``decimals`` fixed decimals, as an (m, width) uint8 array.

    Each row is right-aligned and left-padded with 0 bytes, which the caller
    deletes after joining the columns; this keeps the formatting vectorised.
    """
    scaled = np.rint(np.asarray(values, dtype=np.float64) * 10.0**decimals)
    if scaled.size and np.max(np.abs(scaled)) >= _MAX_EXACT:
        raise ValueError(f"values too large to write exactly with {decimals} decimals")
    units = scaled.astype(np.int64)  # exact: |scaled| < 2**53
    negative = units < 0
    magnitude = np.abs(units)
    largest = int(magnitude.max()) if magnitude.size else 0
    digits = max(len(str(largest)), decimals + 1)  # at least one digit before the point
    point = 1 if decimals else 0
    out = np.zeros((units.shape[0], 1 + digits + point), dtype=np.uint8)
    remaining = magnitude.copy()
    column = out.shape[1] - 1
    for power in range(digits):
        if power == decimals and decimals:
            out[:, column] = ord(".")
            column -= 1
        digit = (remaining % 10).astype(np.uint8) + ord("0")
        remaining //= 10
        if power > decimals:  # a leading zero of the integer part is padding
            digit = np.where(magnitude >= 10**power, digit, 0).astype(np.uint8)
        out[:, column] = digit
        column -= 1
    out[:, 0] = np.where(negative, ord("-"), 0)
    return out


def _datetimes(stamps: np.ndarray) -> np.ndarray:
    """``YYYY-MM-DD HH:MM:SS.ffffff`` of datetime64[us] stamps, as an (m, 26) uint8 array."""
    text = np.datetime_as_string(stamps, unit="us").astype("S26")
    out = text.view(np.uint8).reshape(-1, 26).copy()
    out[:, 10] = ord(" ")  # ISO 'T' -> the authors' space
    return out
