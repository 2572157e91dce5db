"""Property tests: writer/reader round trip, and the vectorised parser agrees with the
line parser (which defines the format) on any mix of spellings and spacing."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gateway.recordings import _fast, _lines, read_recording, write_recording

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def recordings(draw):
    n = draw(st.integers(1, 300))
    steps = draw(arrays(np.int64, n, elements=st.integers(1, 500)))
    time_s = (np.cumsum(steps) - draw(st.integers(0, 3))) / 100  # 10 ms multiples
    torque = draw(arrays(np.float64, (n, 4),
                         elements=st.floats(-1e6, 1e6, allow_nan=False, allow_subnormal=False)))
    decimals = draw(st.integers(0, 6))
    return time_s, np.round(torque, decimals), decimals


@SETTINGS
@given(recording=recordings(), with_extras=st.booleans())
def test_round_trip_of_random_arrays_is_exact(tmp_path_factory, recording, with_extras):
    time_s, torque, decimals = recording
    path = tmp_path_factory.mktemp("rt") / "rec.csv"
    extras = {}
    if with_extras:
        extras = {"start_datetime": dt.datetime(2026, 1, 2, 3, 4, 5, 678000),
                  "position": torque[:, ::-1], "velocity": -torque}
    write_recording(path, time_s, torque, 10.0, torque_decimals=decimals, **extras)
    result = read_recording(path, use_cache=False)
    assert np.array_equal(result.time_s, time_s)
    assert np.array_equal(result.torque, torque)
    assert result.start_datetime == extras.get("start_datetime")


# Spellings of one number the format allows, and spacing around the punctuation.
digits = st.text("0123456789", min_size=1, max_size=9)
numbers = st.one_of(
    st.builds(lambda sign, a, b: f"{sign}{a}.{b}", st.sampled_from(["", "-", "+"]), digits,
              digits),
    st.builds(lambda sign, a: f"{sign}{a}", st.sampled_from(["", "-"]), digits),
    st.builds(lambda a: f".{a}", digits),
    st.builds(lambda a: f"{a}.", digits),
    st.builds(lambda a, e: f"{a}e{e}", digits, st.integers(-30, 30)),
    st.sampled_from(["1.2.3", "1-2", "--1", "nan", "", "0x1", "1/2", "12345678901234567"]),
)
space = st.sampled_from(["", " ", "  ", "\t", "      "])


@st.composite
def record_lines(draw):
    s = [draw(space) for _ in range(12)]
    data = s[4].join(f"{s[2]}{draw(numbers)}{s[3]}," for _ in range(3)) + draw(numbers)
    line = (
        f"#{draw(st.integers(0, 99))},{s[0]}starttime{s[1]}:{s[5]}{draw(numbers)}"
        f"{s[6]}s,{s[7]}Data{s[8]}:{s[9]}({s[10]}{data}{s[11]})"
    )
    if draw(st.booleans()):
        line += ", Position: (1180.702, 1180.701, 1180.702, 1180.701)"
    if draw(st.integers(0, 9)) == 0:
        line = line.replace("Data", draw(st.sampled_from(["data", "XData", "Data_"])))
    if draw(st.integers(0, 9)) == 0:  # non-ASCII next to a key: Unicode word or not
        key = draw(st.sampled_from(["Data", "starttime"]))
        line = line.replace(key, draw(st.sampled_from(["é", "·", "ñ"])) + key, 1)
    return line


def fast_parse(lines: list[str]):
    block = ("\n".join(lines) + "\n").encode("latin-1")
    buffer = np.zeros(len(block) + _fast.PAD, dtype=np.uint8)
    buffer[: len(block)] = np.frombuffer(block, dtype=np.uint8)
    return _fast.parse_block(buffer, len(block))


@settings(max_examples=150, deadline=None)
@given(lines=st.lists(record_lines(), min_size=1, max_size=40))
def test_vectorised_parser_agrees_with_the_line_parser(lines):
    """Whatever the vectorised parser accepts, the line parser accepts with the very
    same floats; what it declines goes to the line parser anyway."""
    values = fast_parse(lines)
    assert values.parsed.shape == (len(lines),)
    for index in np.flatnonzero(values.parsed):
        expected = _lines.parse_record_line(Path("x"), 1, lines[index])
        got = (values.time_s[index], *values.torque[index])
        assert np.array_equal(np.array(got), np.array(expected)), lines[index]


@given(times=st.lists(st.integers(0, 10**7), min_size=1, max_size=30),
       torques=st.lists(st.integers(-10**8, 10**8), min_size=4, max_size=4),
       decimals=st.integers(0, 6))
@settings(max_examples=80, deadline=None)
def test_vectorised_parser_reads_every_fixed_point_line(times, torques, decimals):
    """Lines as the writer makes them are all read by the vectorised parser."""
    text = [f"{value / 10**decimals:.{decimals}f}" for value in torques]
    lines = [f"#{j}, starttime: {t / 100:.2f}s, Data: ({', '.join(text)})"
             for j, t in enumerate(times)]
    values = fast_parse(lines)
    assert values.parsed.all()
    assert np.array_equal(values.torque, np.tile([float(x) for x in text], (len(lines), 1)))
    assert values.time_s.tolist() == [float(f"{t / 100:.2f}") for t in times]
