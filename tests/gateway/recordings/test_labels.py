"""Label logs: reading the authors' files, encodings, errors, exact round trip."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.recordings import RecordingError, read_labels, write_labels


def test_reads_the_authors_example(tmp_path):
    path = tmp_path / "rec.log"
    path.write_text(
        "REALES\nAnomalía 1. Time: 00:10:00-00:20:00 h\nAnomalía 2. Time: 00:30:00-00:40:00 h\n",
        encoding="utf-8",
    )
    assert read_labels(path) == [(600.0, 1200.0), (1800.0, 2400.0)]


def test_latin1_unaccented_fractions_long_hours_and_blank_lines(tmp_path):
    path = tmp_path / "rec.log"
    text = (
        "REALES\r\n\r\nAnomalía 1. Time: 00:00:10.25-00:00:20.5 h\r\n"
        "Anomalia 2.Time:25:00:00 - 36:59:59\r\n   \r\n"
    )
    path.write_bytes(text.encode("latin-1"))
    assert read_labels(path) == [(10.25, 20.5), (90000.0, 133199.0)]


def test_no_intervals(tmp_path):
    path = tmp_path / "rec.log"
    path.write_text("REALES\n")
    assert read_labels(path) == []


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("Anomalía 1. Time: 00:20:00-00:10:00 h", "is not after its start"),
        ("Anomalía 1. Time: 00:10:00-00:10:00 h", "is not after its start"),
        ("Anomalía 1. Time: 00:61:00-01:10:00 h", "below 60"),
        ("Anomalía 1. Time: 00:10-00:20 h", "not a label line"),
        ("Anomaly 1. Time: 00:10:00-00:20:00 h", "not a label line"),
    ],
)
def test_errors_name_file_line_and_reason(tmp_path, line, reason):
    path = tmp_path / "rec.log"
    path.write_text(f"REALES\nAnomalía 1. Time: 00:00:01-00:00:02 h\n\n{line}\n")
    with pytest.raises(RecordingError) as caught:
        read_labels(path)
    error = caught.value
    assert error.line == 4 and reason in str(error)
    assert str(path) in str(error) and line in str(error)


def test_writer_writes_the_authors_layout(tmp_path):
    path = tmp_path / "rec.log"
    write_labels(path, [(600, 1200), (1800.5, 90000)])
    assert path.read_text(encoding="utf-8").splitlines() == [
        "REALES",
        "Anomalía 1. Time: 00:10:00-00:20:00 h",
        "Anomalía 2. Time: 00:30:00.5-25:00:00 h",
    ]


def test_writer_refuses_bad_intervals(tmp_path):
    for interval in [(5.0, 5.0), (-1.0, 2.0), (1.0, math.inf), (3.0, 2.0)]:
        with pytest.raises(ValueError, match="0 <= start_s < end_s"):
            write_labels(tmp_path / "rec.log", [interval])
    assert not (tmp_path / "rec.log").exists()


seconds = st.floats(0, 1e7, allow_nan=False, allow_infinity=False)


@settings(max_examples=100, deadline=None)
@given(pairs=st.lists(st.tuples(seconds, seconds).filter(lambda p: p[0] != p[1]), max_size=8))
def test_round_trip_is_exact(tmp_path_factory, pairs):
    intervals = [(min(p), max(p)) for p in pairs]
    path = tmp_path_factory.mktemp("labels") / "rec.log"
    write_labels(path, intervals)
    assert read_labels(path) == intervals


def test_an_overlong_label_line_is_refused_after_a_bounded_read(tmp_path):
    path = tmp_path / "rec.log"
    path.write_bytes(b"REALES\n" + b"A" * (1 << 20))
    with pytest.raises(RecordingError) as caught:
        read_labels(path)
    assert caught.value.line == 2 and "longer than 65536 bytes" in str(caught.value)
