"""Reader of recording files: ``read_recording`` and the ``Recording`` it returns.

The file is read in blocks of whole lines (a few MB each). Each block is
parsed with numpy (``_fast``); the few lines that parser is not sure of are
parsed one by one (``_lines``), which also makes every error message. The
output arrays are sized once from the file size and the first block's bytes
per line, so memory stays near one copy of them plus one block, whatever the
size of the text.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import _lines, cache
from ._fast import PAD, parse_block
from .errors import RecordingError, RecordingWarning

__all__ = ["Recording", "read_recording"]

_BLOCK_BYTES = 4 << 20


@dataclass(frozen=True, eq=False)
class Recording:
    """One recording: times and the four motor torques, plus its header values.

    ``time_s`` (n,) float64 holds each record's ``starttime``; ``torque``
    (n, 4) float64 the ``Data`` torques of motors 1..4 in N·m, exactly
    ``float()`` of the text. Both arrays are read-only. ``duration_s`` is the
    ``Tiempo`` header, ``calibration_s`` the ``Calibracion`` header,
    ``sync_s`` the ``Sync`` header (0 when absent), ``start_datetime`` the
    first record's ``starttimeE`` (None when absent). ``sha256`` is the hex
    digest of the file's bytes (the cache key).
    """

    path: Path
    time_s: np.ndarray
    torque: np.ndarray
    calibration_s: float
    duration_s: float
    sync_s: float
    start_datetime: dt.datetime | None
    sha256: str

    @property
    def samples(self) -> int:
        return int(self.time_s.shape[0])


def read_recording(path: str | Path, *, use_cache: bool = True) -> Recording:
    """Read a recording file (docs/INTERFACES.md section 1).

    With ``use_cache`` a parsed copy cached for the same file content is
    returned without parsing; ``use_cache=False`` (the CLI's ``--no-cache``)
    always parses the text. Either way a fresh parse is stored in the cache
    (see ``gateway.recordings.cache``).

    Raises RecordingError (a ValueError) naming the file, the line and the
    reason for: a malformed record, a missing ``starttime`` or ``Data``
    field, times that are not strictly increasing, a header value that is
    not a number, a missing ``Tiempo`` or ``Calibracion`` header, or no
    records. A malformed LAST line (a file cut mid-write) is dropped with a
    RecordingWarning instead. OSError if the file cannot be read.
    """
    path = Path(path)
    if use_cache:
        digest = cache.content_digest(path)
        cached = cache.load(digest)
        if cached is not None:
            return _recording(path, digest, cached)
    hasher = hashlib.sha256()
    values = _parse(path, hasher)
    digest = hasher.hexdigest()  # of the bytes parsed, even if the file changed meanwhile
    cache.store(digest, values)
    return _recording(path, digest, values)


def _recording(path: Path, digest: str, values: cache.CachedValues) -> Recording:
    for array in (values.time_s, values.torque):
        array.flags.writeable = False
    start = values.start_datetime
    return Recording(
        path=path,
        time_s=values.time_s,
        torque=values.torque,
        calibration_s=values.calibration_s,
        duration_s=values.duration_s,
        sync_s=values.sync_s,
        start_datetime=None if start is None else dt.datetime.fromisoformat(start),
        sha256=digest,
    )


def _parse(path: Path, hasher) -> cache.CachedValues:
    with open(path, "rb") as handle:
        header, first_record, line_number = _read_header(path, handle, hasher)
        start = _lines.start_datetime(path, line_number, _lines.decode(first_record))
        file_bytes = os.fstat(handle.fileno()).st_size
        output = _Output()
        last_time = (-np.inf, 0)  # (time_s, line) of the previous block's last record
        for block in _blocks(path, handle, first_record, line_number, hasher):
            time_s, torque, record_line = _parse_block(path, block)
            _check_increasing(path, block, time_s, record_line, last_time)
            if time_s.shape[0]:
                # Size the output once from the first block's bytes per line.
                output.append(time_s, torque, expected=file_bytes * time_s.shape[0]
                              // max(block.length, 1))
                last_time = (float(time_s[-1]), int(record_line[-1]))
    if not output.count:
        raise RecordingError(path, None, "no records (no line with starttime and Data)")
    time_s, torque = output.arrays()
    return cache.CachedValues(
        time_s=time_s,
        torque=torque,
        calibration_s=header["calibration_s"],
        duration_s=header["duration_s"],
        sync_s=header.get("sync_s", 0.0),
        start_datetime=None if start is None else start.isoformat(),
    )


class _Output:
    """The output arrays, allocated once for the expected count (grown if need be), so
    that peak memory stays near one copy of them rather than two."""

    def __init__(self) -> None:
        self.count = 0
        self.time_s = np.empty(0)
        self.torque = np.empty((0, 4))

    def append(self, time_s: np.ndarray, torque: np.ndarray, expected: int) -> None:
        needed = self.count + time_s.shape[0]
        if needed > self.time_s.shape[0]:
            capacity = max(needed, self.count + (self.count >> 3), int(expected * 1.02) + 64)
            self.time_s = _grown(self.time_s, self.count, (capacity,))
            self.torque = _grown(self.torque, self.count, (capacity, 4))
        self.time_s[self.count : needed] = time_s
        self.torque[self.count : needed] = torque
        self.count = needed

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self.count == self.time_s.shape[0]:
            return self.time_s, self.torque
        return self.time_s[: self.count], self.torque[: self.count]  # views: <= 2% slack


def _grown(array: np.ndarray, used: int, shape: tuple[int, ...]) -> np.ndarray:
    bigger = np.empty(shape)
    bigger[:used] = array[:used]
    return bigger


def _read_header(path: Path, handle: io.BufferedReader, hasher
                 ) -> tuple[dict[str, float], bytes, int]:
    """Header values, the first record line (bytes) and its line number."""
    header: dict[str, float] = {}
    seen_on: dict[str, int] = {}
    line_number = 0
    first_record = b""
    for line_number, raw in _lines.bounded_lines(path, handle, hasher):  # noqa: B007
        if _lines.is_record_line(raw):
            first_record = raw
            break
        text = _lines.decode(raw)
        if not text.strip():
            continue
        key, field, value = _lines.parse_header_line(path, line_number, text)
        if field is None:
            if _lines.header_key(text) not in _lines.IGNORED_HEADERS:
                warnings.warn(
                    f"{path}, line {line_number}: unknown header {key!r} ignored",
                    RecordingWarning,
                    stacklevel=4,
                )
            continue
        if field in header:
            raise RecordingError(
                path, line_number, f"header '{key}' given twice (first on line {seen_on[field]})",
                text,
            )
        assert value is not None  # a header that names a field always has its seconds
        header[field], seen_on[field] = value, line_number
    for field, key in (("duration_s", "Tiempo"), ("calibration_s", "Calibracion")):
        if field not in header:
            raise RecordingError(path, None, f"missing header '{key}' (needed before the records)")
    return header, first_record, line_number


@dataclass
class _Block:
    """Whole lines ``buffer[:length]`` (each ending in ``\\n``) read from the file; the
    buffer goes on for at least ``_fast.PAD`` more bytes. Valid until the next block."""

    buffer: np.ndarray
    length: int
    first_line: int  # line number of the block's first line
    final: bool  # the file ends with this block
    line_end: np.ndarray | None = None  # offsets of the '\\n's, once parsed

    def line_bytes(self, line_start: int, line_end: int) -> bytes:
        return self.buffer[line_start:line_end].tobytes()


def _blocks(path: Path, handle: io.BufferedReader, first_record: bytes, line_number: int, hasher):
    """Yield the records as ``_Block``s, from ``first_record`` (on line ``line_number``) on.

    One buffer is reused (read into, no copies of the text); a line longer
    than it grows it up to ``MAX_LINE_BYTES``, and is refused beyond that
    and the buffer's size. A final line without ``\\n`` gets one.
    """
    capacity = max(_BLOCK_BYTES, 2 * len(first_record))
    buffer = np.zeros(capacity + PAD + 1, dtype=np.uint8)
    filled = len(first_record)
    buffer[:filled] = np.frombuffer(first_record, dtype=np.uint8)
    while True:
        view = buffer.data  # a memoryview of the array
        while filled < capacity:
            got = handle.readinto(view[filled:capacity])
            if not got:
                break
            hasher.update(view[filled : filled + got])
            filled += got
        if filled < capacity or not handle.peek(1):  # end of file
            if filled and buffer[filled - 1] != ord("\n"):
                buffer[filled] = ord("\n")
                filled += 1
            if filled:
                yield _Block(buffer, filled, line_number, True)
            return
        cut = _after_last_newline(buffer, filled)
        if cut == 0:  # one line longer than the buffer
            if capacity >= _lines.MAX_LINE_BYTES:  # no record is this long
                raise RecordingError(path, line_number, f"line longer than {capacity} bytes "
                                     "(not a text file?)")
            capacity *= 2
            buffer = np.concatenate((buffer, np.zeros(capacity - buffer.shape[0] + PAD + 1,
                                                      dtype=np.uint8)))
            continue
        block = _Block(buffer, cut, line_number, False)
        yield block
        assert block.line_end is not None  # the consumer parsed the block
        line_number += block.line_end.shape[0]
        buffer[: filled - cut] = buffer[cut:filled].copy()
        filled -= cut


def _after_last_newline(buffer: np.ndarray, filled: int) -> int:
    """Offset just after the last ``\\n`` in ``buffer[:filled]``; 0 when there is none."""
    end = filled
    while end > 0:
        begin = max(end - 65536, 0)
        found = np.flatnonzero(buffer[begin:end] == ord("\n"))
        if found.shape[0]:
            return begin + int(found[-1]) + 1
        end = begin
    return 0


def _parse_block(path: Path, block: _Block) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, torques and line numbers of the records in ``block``."""
    values = parse_block(block.buffer, block.length)
    block.line_end = values.line_end
    keep = values.parsed.copy()
    time_s, torque = values.time_s, values.torque
    starts = np.concatenate(([0], values.line_end[:-1] + 1))

    def raw_line(index: int | np.integer) -> bytes:
        return block.line_bytes(starts[index], values.line_end[index])

    last_content = values.line_end.shape[0] - 1  # the file's last non-blank line, if final
    while block.final and last_content > 0 and not raw_line(last_content).strip():
        last_content -= 1
    for index in np.flatnonzero(~values.parsed):
        raw = raw_line(index)
        if not raw.strip():
            continue
        text = _lines.decode(raw)
        try:
            record = _lines.parse_record_line(path, block.first_line + int(index), text)
        except RecordingError as error:
            if not (block.final and index == last_content):
                raise
            warnings.warn(
                f"{path}, line {error.line}: dropped the last line, which looks cut off "
                f"({error.reason}): {text!r}",
                RecordingWarning,
                stacklevel=5,
            )
            continue
        time_s[index], torque[index] = record[0], record[1:]
        keep[index] = True
    rows = np.flatnonzero(keep)
    return time_s[rows], torque[rows], rows + block.first_line


def _check_increasing(
    path: Path,
    block: _Block,
    time_s: np.ndarray,
    record_line: np.ndarray,
    previous: tuple[float, int],
) -> None:
    """Raise RecordingError at the first record whose time is not after the one before."""
    if not time_s.shape[0]:
        return
    step = np.diff(time_s, prepend=previous[0])
    if np.all(step > 0):
        return
    bad = int(np.flatnonzero(~(step > 0))[0])
    before_time, before_line = (
        previous if bad == 0 else (float(time_s[bad - 1]), int(record_line[bad - 1]))
    )
    line = int(record_line[bad])
    index = line - block.first_line
    assert block.line_end is not None  # parsed before its times are checked
    start = 0 if index == 0 else int(block.line_end[index - 1]) + 1
    text = _lines.decode(block.line_bytes(start, int(block.line_end[index])))
    raise RecordingError(
        path,
        line,
        f"starttime {float(time_s[bad])!r} s is not after {before_time!r} s on line "
        f"{before_line} (times must be strictly increasing)",
        text,
    )
