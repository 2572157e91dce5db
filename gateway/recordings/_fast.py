"""Vectorised (numpy) parsing of a block of record lines.

A block is bytes holding whole lines, each ending in a newline. Per line
this finds the ``starttime`` and ``Data`` keywords and reads the numbers in
the few bytes after each key with array operations, with no Python object
per line. Only one search touches every byte of the block (for newlines and
the keys' letters), so the long ``Position``/``Velocity`` tails cost almost
nothing. Most lines of a block share a few layouts; those are read by
template (``_by_templates``), the rest number token by number token
(``_by_tokens``).

It accepts only lines it is certain about: one ``starttime: <number>s`` and
one ``Data: (<n>, <n>, <n>, <n>)``, plain decimals of at most 15 digits, a
few spaces at most around the punctuation. Every other line is marked for
the line parser in ``_lines``, which defines the format and makes the errors.

Exactness: a decimal with at most 15 significant digits is ``m / 10**k`` with
``m`` and ``10**k`` exact in float64; IEEE division rounds the exact quotient
to nearest, which is what ``float()`` of the text does. So the values are
bit-identical to ``float(text)``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = ["PAD", "BlockValues", "parse_block"]

_MAX_DIGITS = 15  # 10**15 < 2**53: the mantissa is exact in float64
_MAX_TOKEN = 24  # longer number tokens go to the line parser
_MAX_GAP = 16  # bytes between a key and its number, or between numbers
_PEEK = 4  # whitespace bytes skipped when looking for 's' or ')'
_TIME_WINDOW = 32  # bytes after "starttime" that must hold ': <number>s'
_DATA_WINDOW = 64  # bytes after "Data" that must hold ': (<4 numbers>)'
PAD = max(_TIME_WINDOW, _DATA_WINDOW, _MAX_TOKEN) + 1  # readable bytes needed past a block


def _table(chars: bytes) -> np.ndarray:
    table = np.zeros(256, dtype=bool)
    table[list(chars)] = True
    return table


_SPACE = _table(b" \t\r\v\f")
_WORD = _table(
    b"abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_" + bytes(range(128, 256))
)
# Weights whose sum over a short gap (< 32 bytes) tells which punctuation it holds.
_GAP_WEIGHT = np.full(256, 1 << 15, dtype=np.uint32)
_GAP_WEIGHT[list(b" \t\r\v\f")] = 0
_GAP_WEIGHT[ord(",")] = 1
_GAP_WEIGHT[ord(":")] = 1 << 5
_GAP_WEIGHT[ord("(")] = 1 << 10
_COMMA, _COLON, _COLON_PAREN = 1, 1 << 5, (1 << 5) + (1 << 10)

# What follows each key in a canonical line (the subset of ``_lines``' grammar read
# here): plain decimals, whitespace but never a newline. For the templates.
_PLAIN = rb"([+-]?(?:\d+\.?\d*|\.\d+))"
_BLANK = rb"[ \t\r\v\f]*"
_TEMPLATE = {
    b"starttime": re.compile(_BLANK + rb":" + _BLANK + _PLAIN + _BLANK + rb"s[^\w\x80-\xff]"),
    b"Data": re.compile(
        _BLANK + rb":" + _BLANK + rb"\(" + _BLANK
        + (_BLANK + rb"," + _BLANK).join([_PLAIN] * 4)
        + _BLANK + rb"\)"
    ),
}
_MAX_TEMPLATES = 8  # layouts tried per field and block before the token reader takes over


@dataclass(frozen=True)
class BlockValues:
    """Per line of a block: whether it parsed, its time and torques, and its end offset."""

    line_end: np.ndarray  # (lines,) offset of each line's '\n'
    parsed: np.ndarray  # (lines,) bool: the values below are the line's
    time_s: np.ndarray  # (lines,) float64, NaN where not parsed
    torque: np.ndarray  # (lines, 4) float64, NaN where not parsed


def parse_block(buffer: np.ndarray, length: int) -> BlockValues:
    """Parse the canonical lines of ``buffer[:length]`` (whole lines, each ending in a
    newline). ``buffer`` must hold ``PAD`` more bytes (any values): windows near the
    end read them, and no check passes across a newline."""
    if buffer.shape[0] < length + PAD:
        raise ValueError("parse_block needs PAD readable bytes after the block")
    padded = buffer
    text = buffer[:length]
    # The one pass over every byte: newlines, the probe letters of the two keys ('r' of
    # "starttime", 'D' of "Data"; about three per line), and non-ASCII bytes: lines with
    # those go to the line parser, whose idea of a word character is Unicode's.
    marks = np.flatnonzero(
        (text == ord("\n")) | (text == ord("r")) | (text == ord("D")) | (text >= 128)
    )
    marked = text[marks]
    line_end = marks[marked == ord("\n")]
    lines = line_end.shape[0]

    time_key = _find_word(text, marks[marked == ord("r")], b"starttime", 3)
    time_line, time_values, time_ok = _field(padded, line_end, time_key, b"starttime",
                                             _TIME_WINDOW, numbers=1, closing=ord("s"))
    data_key = _find_word(text, marks[marked == ord("D")], b"Data", 0)
    data_line, data_values, data_ok = _field(padded, line_end, data_key, b"Data",
                                             _DATA_WINDOW, numbers=4, closing=ord(")"))
    parsed = np.zeros(lines, dtype=bool)
    time_s = np.full(lines, np.nan)
    torque = np.full((lines, 4), np.nan)
    once = (np.bincount(time_line, minlength=lines) == 1) & (
        np.bincount(data_line, minlength=lines) == 1
    )
    time_s[time_line[time_ok]] = time_values[time_ok, 0]
    torque[data_line[data_ok]] = data_values[data_ok]
    parsed[time_line[time_ok]] = True
    parsed &= once
    parsed[np.searchsorted(line_end, marks[marked >= 128])] = False
    parsed[data_line[~data_ok]] = False
    parsed[np.isnan(torque[:, 0])] = False
    return BlockValues(line_end, parsed, time_s, torque)


def _field(
    padded: np.ndarray,
    line_end: np.ndarray,
    key: np.ndarray,
    word: bytes,
    window: int,
    numbers: int,
    closing: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the field ``word`` at each offset ``key``: its line, its ``numbers`` values,
    and whether it is canonical (``word : [(] n , n ... <closing>``, whitespace allowed)."""
    key_line = np.searchsorted(line_end, key)
    rows = sliding_window_view(padded, window)[key + len(word)]  # the bytes after each key
    values, ok = _by_templates(rows, _TEMPLATE[word])
    rest = np.flatnonzero(~ok)
    if rest.shape[0]:
        values[rest], ok[rest] = _by_tokens(rows[rest], numbers, closing)
    return key_line, values, ok


def _by_templates(rows: np.ndarray, grammar: re.Pattern) -> tuple[np.ndarray, np.ndarray]:
    """Values of the rows that look exactly like an earlier row, digits aside.

    A block's lines nearly all share a few layouts (the writer's fixed point).
    The first unread row is parsed with ``grammar`` in Python; every row with
    the same bytes in its non-digit places and digits in its digit places has
    the same layout, and its numbers are sums of its digits times powers of ten
    (integers below 2**53: exact in any order), divided by the power of ten of
    their decimals (one correctly rounded division, as ``float()``).
    """
    numbers = grammar.groups
    values = np.full((rows.shape[0], numbers), np.nan)
    ok = np.zeros(rows.shape[0], dtype=bool)
    todo = np.arange(rows.shape[0])
    for _ in range(_MAX_TEMPLATES):
        if not todo.shape[0]:
            break
        template = _template(rows[todo[0]].tobytes(), grammar)
        if template is None:  # not canonical: leave that row to the token reader
            todo = todo[1:]
            continue
        layout, digit, powers, divisor = template
        span = layout.shape[0]
        candidate = rows[todo, :span]
        match = np.ones(todo.shape[0], dtype=bool)
        for column in range(span):  # column by column: much faster than .all(axis=1) here
            byte = candidate[:, column]
            match &= (byte - np.uint8(48) <= 9) if digit[column] else (byte == layout[column])
        matched = todo[match]
        rows_matched = candidate[match]
        mantissa = np.zeros((grammar.groups, matched.shape[0]))
        # A loop, not a matrix product: BLAS threads cost more than they save here.
        for column, number, power in zip(np.flatnonzero(digit), *powers, strict=True):
            mantissa[number] += (rows_matched[:, column] - np.uint8(48)) * power
        values[matched] = (mantissa / divisor[:, None]).T
        ok[matched] = True
        todo = todo[~match]
    return values, ok


def _template(row: bytes, grammar: re.Pattern):
    """``(layout bytes, digit mask, (number, power) of each digit, divisors)`` of a row that
    ``grammar`` matches with plain decimals of at most 15 digits; else None."""
    match = grammar.match(row)
    if match is None:
        return None
    span = match.end()
    layout = np.frombuffer(row[:span], dtype=np.uint8)
    digit = (layout - np.uint8(48)) <= 9
    numbers: list[int] = []  # per digit of the row, left to right: its number and power
    powers: list[float] = []
    divisor = np.ones(grammar.groups)
    for number in range(grammar.groups):
        token = match.group(number + 1)
        count = sum(char in b"0123456789" for char in token)
        if count > _MAX_DIGITS:
            return None
        numbers += [number] * count
        powers += [10.0**power for power in range(count - 1, -1, -1)]
        decimals = len(token) - token.index(b".") - 1 if b"." in token else 0
        divisor[number] = (-1.0 if token.startswith(b"-") else 1.0) * 10.0**decimals
    if len(numbers) != int(digit.sum()):  # a digit outside the numbers: not a template
        return None
    return layout, digit, (numbers, powers), divisor


def _by_tokens(rows: np.ndarray, numbers: int, closing: int) -> tuple[np.ndarray, np.ndarray]:
    """Values of the rows one number token at a time (any layout; slower)."""
    count, window = rows.shape
    # A 0 byte on both sides of each row, so every number token starts and ends inside it.
    framed = np.zeros((count, window + 2), dtype=np.uint8)
    framed[:, 1 : window + 1] = rows
    flat = framed.ravel()
    row_start = np.arange(count) * (window + 2) + 1

    numeric = ((flat - np.uint8(43)) <= np.uint8(14)) & (flat != ord(","))  # +-./ and digits
    edges = np.flatnonzero(np.diff(numeric.view(np.int8))) + 1
    token_start, token_end = edges[0::2], edges[1::2]
    found = token_start.shape[0]
    first = np.searchsorted(token_start, row_start)
    ok = first + numbers <= found
    first = np.where(ok, first, 0)
    if found < numbers:  # no row can be canonical; keep the indexing below in range
        return np.full((count, numbers), np.nan), np.zeros(count, dtype=bool)

    def token(j: int) -> tuple[np.ndarray, np.ndarray]:
        index = np.minimum(first + j, found - 1)
        return token_start[index], token_end[index]

    opening = _COLON_PAREN if closing == ord(")") else _COLON
    start, end = token(0)
    ok &= _gap_is(flat, row_start, start, opening)
    ok &= flat[_first_nonspace(flat, row_start)] == ord(":")
    starts, ends = [start], [end]
    for j in range(1, numbers):
        start, end = token(j)
        ok &= _gap_is(flat, ends[-1], start, _COMMA)
        starts.append(start)
        ends.append(end)
    after = _first_nonspace(flat, ends[-1])
    ok &= flat[after] == closing
    if closing == ord("s"):  # a unit, so not the start of a word ('0.17 sec' is not canonical)
        ok &= ~_WORD[flat[after + 1]]
    values = np.empty((count, numbers))
    for j in range(numbers):
        values[:, j], exact = _decimal_values(flat, starts[j], ends[j])
        ok &= exact
    return values, ok


def _find_word(text: np.ndarray, probes: np.ndarray, word: bytes, probe: int) -> np.ndarray:
    """Start offsets of ``word`` standing alone (no letter, digit or '_' on either side),
    given the offsets ``probes`` of every byte ``word[probe]`` in ``text``."""
    start = probes - probe
    start = start[(start >= 0) & (start + len(word) < text.shape[0])]
    keep = ~_WORD[text[start + len(word)]]  # first: drops "starttimeE" cheaply
    start = start[keep]
    keep = (start == 0) | ~_WORD[text[np.maximum(start - 1, 0)]]
    for offset, char in enumerate(word):
        if offset != probe:
            keep &= text[start + offset] == char
    return start[keep]


def _gap_is(text: np.ndarray, begin: np.ndarray, end: np.ndarray, weight: int) -> np.ndarray:
    """Whether each gap ``text[begin:end]`` is short and holds exactly the punctuation
    whose weights sum to ``weight`` (plus any whitespace)."""
    length = end - begin
    ok = (length >= 0) & (length <= _MAX_GAP)
    width = int(length[ok].max(initial=0))
    total = np.zeros(begin.shape[0], dtype=np.uint32)
    last = text.shape[0] - 1
    for column in range(width):
        char_weight = _GAP_WEIGHT[text[np.minimum(begin + column, last)]]
        total += np.where(column < length, char_weight, 0).astype(np.uint32)
    return ok & (total == weight)


def _first_nonspace(text: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Offset of the first non-whitespace byte within ``_PEEK`` bytes of each position
    (the last byte looked at when all are whitespace, so the caller's test fails)."""
    last = text.shape[0] - 2  # callers look one byte further
    found = np.minimum(position + _PEEK - 1, last)
    for offset in range(_PEEK - 1, -1, -1):
        at = np.minimum(position + offset, last)
        found = np.where(~_SPACE[text[at]], at, found)
    return found


def _decimal_values(
    text: np.ndarray, start: np.ndarray, end: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Values of the number tokens ``text[start:end]`` and whether each is a plain
    decimal (``[+-]digits[.digits]``, 1 to 15 digits) that was read exactly.

    The tokens of one field nearly always have the same number of decimals
    (the writer's fixed point), so they are first read assuming the decimals
    of the first token, with a few operations per digit; the others are read
    by the general (slower) Horner loop.
    """
    values = np.empty(start.shape[0])
    exact = np.zeros(start.shape[0], dtype=bool)
    if not start.shape[0]:
        return values, exact
    first = text[start[0] : end[0]].tobytes()
    decimals = len(first) - first.index(b".") - 1 if b"." in first else 0
    values, exact = _fixed_point_values(text, start, end, decimals)
    other = np.flatnonzero(~exact)
    if other.shape[0]:
        values[other], exact[other] = _horner_values(text, start[other], end[other])
    return values, exact


def _fixed_point_values(
    text: np.ndarray, start: np.ndarray, end: np.ndarray, decimals: int
) -> tuple[np.ndarray, np.ndarray]:
    """Like ``_decimal_values``, for tokens with exactly ``decimals`` decimals (a point
    ``decimals + 1`` bytes before the end; none when 0); ``exact`` is False for others."""
    last = text.shape[0] - 1
    lead = text[start]
    negative = lead == ord("-")
    signed = negative | (lead == ord("+"))
    point_at = end - decimals - 1
    integer_digits = point_at - start - signed
    if decimals:
        exact = text[point_at] == ord(".")
    else:
        exact = np.ones(start.shape[0], dtype=bool)
        integer_digits = integer_digits + 1  # no point: the last byte is a digit
    exact &= (integer_digits >= 0) & (integer_digits + decimals >= 1)
    exact &= integer_digits + decimals <= _MAX_DIGITS
    mantissa = np.zeros(start.shape[0], dtype=np.int64)
    for k in range(decimals):
        value = text[end - decimals + k] - np.uint8(48)
        exact &= value <= 9
        mantissa = mantissa * 10 + value
    integer = np.zeros(start.shape[0], dtype=np.int64)
    integer_end = point_at if decimals else end
    for k in range(int(integer_digits[exact].max(initial=0))):
        inside = k < integer_digits
        value = text[np.clip(integer_end - 1 - k, 0, last)] - np.uint8(48)
        exact &= ~inside | (value <= 9)
        integer += np.where(inside, value, 0).astype(np.int64) * 10**k
    mantissa += integer * 10**decimals
    values = mantissa.astype(np.float64) / 10.0**decimals
    return np.where(negative, -values, values), exact


def _horner_values(
    text: np.ndarray, start: np.ndarray, end: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``_decimal_values`` for any tokens: Horner's rule one column at a time."""
    length = end - start
    exact = (length >= 1) & (length <= _MAX_TOKEN)
    width = int(min(length.max(initial=0), _MAX_TOKEN))
    last = text.shape[0] - 1
    mantissa = np.zeros(start.shape[0], dtype=np.int64)
    digits = np.zeros(start.shape[0], dtype=np.int64)
    decimals = np.zeros(start.shape[0], dtype=np.int64)
    seen_point = np.zeros(start.shape[0], dtype=bool)
    negative = text[start] == ord("-")
    for column in range(width):
        inside = column < length
        char = text[np.minimum(start + column, last)]
        value = char - np.uint8(48)
        digit = inside & (value <= 9)
        mantissa = np.where(digit, mantissa * 10 + value, mantissa)
        digits += digit
        decimals += digit & seen_point
        if column:  # a sign only as the first character
            exact &= ~(inside & ((char == ord("+")) | (char == ord("-"))))
        point = inside & (char == ord("."))
        exact &= ~(point & seen_point)
        seen_point |= point
        exact &= ~(inside & (char == ord("/")))
    exact &= (digits >= 1) & (digits <= _MAX_DIGITS)
    values = mantissa.astype(np.float64) / 10.0 ** np.minimum(decimals, _MAX_DIGITS)
    return np.where(negative, -values, values), exact
