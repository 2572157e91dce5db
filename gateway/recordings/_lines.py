"""Line-by-line (pure Python) parsing of recording headers and records.

This is the definition of what a valid line is. The vectorised parser in
``_fast`` handles the common, canonical lines; every line it is unsure of
comes here, so the two always agree, and every error message is made here.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from pathlib import Path
from typing import BinaryIO

from .errors import RecordingError

__all__ = ["MAX_LINE_BYTES", "bounded_lines", "decode", "is_record_line", "parse_header_line",
           "parse_record_line", "start_datetime"]

NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_STARTTIME_KEY = re.compile(r"(?<!\w)starttime(?!\w)")
_DATA_KEY = re.compile(r"(?<!\w)Data(?!\w)")
_STARTTIME = re.compile(rf"(?<!\w)starttime\s*:\s*({NUMBER})\s*s(?!\w)")
_DATA = re.compile(
    rf"(?<!\w)Data\s*:\s*\(\s*({NUMBER})\s*,\s*({NUMBER})\s*,\s*({NUMBER})\s*,\s*({NUMBER})\s*\)"
)
_STARTTIME_E = re.compile(r"(?<!\w)starttimeE\s*:\s*([^,]*?)\s*(?:,|$)")
_HEADER = re.compile(r"^\s*([A-Za-zÀ-ÿ_][\wÀ-ÿ ]*?)\s*:\s*(.*?)\s*$")
_HEADER_NUMBER = re.compile(rf"^({NUMBER})\s*s?$")

# header key (case-folded, accents dropped) -> Recording field
NUMERIC_HEADERS = {"tiempo": "duration_s", "calibracion": "calibration_s", "sync": "sync_s"}
IGNORED_HEADERS = {"label", "undetected"}


#: The longest header, label or record line read (a record is about 200 bytes).
MAX_LINE_BYTES = 64 << 10


def bounded_lines(path: Path, handle: BinaryIO, hasher=None):
    """Yield ``(line_number, raw)`` for each line of ``handle`` (from its position on,
    numbered from 1), reading at most :data:`MAX_LINE_BYTES` + 1 bytes per line, so a
    file without line ends costs one bounded read, not the whole file in memory.

    Raises RecordingError for a line longer than :data:`MAX_LINE_BYTES`.
    """
    number = 0
    while raw := handle.readline(MAX_LINE_BYTES + 1):
        number += 1
        if hasher is not None:
            hasher.update(raw)
        if len(raw) > MAX_LINE_BYTES:
            raise RecordingError(
                path, number, f"line longer than {MAX_LINE_BYTES} bytes (not a text file?)"
            )
        yield number, raw


def decode(raw: bytes) -> str:
    """Text of one line: UTF-8 if it is valid UTF-8, else Latin-1; no line end, no BOM."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.lstrip("\ufeff").rstrip("\r\n")


def is_record_line(raw: bytes) -> bool:
    """True for the first line of the record section (headers come before it)."""
    stripped = raw.strip()
    return stripped.startswith(b"#") or b"starttime" in stripped or b"Data" in stripped


def header_key(text: str) -> str | None:
    """Normalised key of a ``Key: value`` line, or None when it is not one."""
    match = _HEADER.match(text)
    if match is None:
        return None
    return match.group(1).strip().casefold().replace("ó", "o")


def parse_header_line(path: Path, line: int, text: str) -> tuple[str, str | None, float | None]:
    """``(key as written, Recording field or None, seconds or None)`` of a header line.

    The field is None for headers the reader ignores (Label, Undetected, and
    unknown keys, which the caller warns about). Raises RecordingError for a
    line that is not ``Key: value`` or a numeric header whose value is not a
    number of seconds.
    """
    match = _HEADER.match(text)
    if match is None:
        raise RecordingError(path, line, "not a header line ('Key: value') nor a record", text)
    key, value_text = match.group(1).strip(), match.group(2)
    normalised = header_key(text)
    field = NUMERIC_HEADERS.get(normalised) if normalised is not None else None
    if field is None:
        return key, None, None
    number = _HEADER_NUMBER.match(value_text)
    value = float(number.group(1)) if number else math.nan
    if not math.isfinite(value):
        raise RecordingError(
            path, line, f"header '{key}' must be a number of seconds, got {value_text!r}", text
        )
    return key, field, value


def parse_record_line(path: Path, line: int, text: str) -> tuple[float, float, float, float, float]:
    """``(time_s, torque_1, ..., torque_4)`` of one record line.

    Raises RecordingError naming what is missing or malformed.
    """
    if not text.strip().startswith("#") and header_key(text) in NUMERIC_HEADERS:
        raise RecordingError(path, line, "header line after the first record", text)
    time_s = _one_field(path, line, text, "starttime", _STARTTIME_KEY, _STARTTIME,
                        "'starttime: <seconds>s'")
    torque = _one_field(path, line, text, "Data", _DATA_KEY, _DATA,
                        "'Data: (t1, t2, t3, t4)' with 4 numbers")
    t1, t2, t3, t4 = (float(v) for v in torque)  # _DATA matched exactly 4 numbers
    values = (float(time_s[0]), t1, t2, t3, t4)
    if not all(math.isfinite(v) for v in values):
        raise RecordingError(path, line, "a value is out of the float range", text)
    return values


def _one_field(path, line, text, name, key_pattern, field_pattern, expected) -> tuple[str, ...]:
    keys = len(key_pattern.findall(text))
    if keys == 0:
        raise RecordingError(path, line, f"missing {name} field", text)
    if keys > 1:
        raise RecordingError(path, line, f"{name} field appears {keys} times", text)
    match = field_pattern.search(text)
    if match is None:
        raise RecordingError(path, line, f"malformed {name} field: expected {expected}", text)
    return match.groups()


def start_datetime(path: Path, line: int, text: str) -> dt.datetime | None:
    """Clock time of a record's ``starttimeE`` field, None when the line has none."""
    match = _STARTTIME_E.search(text)
    if match is None:
        return None
    try:
        return dt.datetime.fromisoformat(match.group(1))
    except ValueError:
        raise RecordingError(
            path, line, f"starttimeE {match.group(1)!r} is not a date and time", text
        ) from None
