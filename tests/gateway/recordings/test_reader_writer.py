"""Recording files: writer/reader round trips, exactness, format tolerance, errors, cache."""

from __future__ import annotations

import datetime as dt
import logging
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

import gateway.recordings as recordings
from gateway.recordings import (
    Recording,
    RecordingError,
    RecordingWarning,
    read_recording,
    write_recording,
)
from gateway.recordings import cache as recording_cache
from gateway.recordings import reader as recording_reader

HEADER = "Tiempo: 3600 s\nCalibracion: 10 s\nSync: 0.00 s\n"
LINE = (
    "#{j}, starttimeE: 2025-03-14 08:00:00.170000, starttime: {t}s, "
    "Data: (0.7155, 0.5009, 0.6822, 0.5653), Position: (1180.702, 1180.701, 1180.702, "
    "1180.701), Velocity: (0.001, 0.007, -0.001, -0.015)"
)


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch) -> Path:
    """Every test gets its own empty cache."""
    directory = tmp_path / "cache"
    monkeypatch.setenv("CDPR_CACHE_DIR", str(directory))
    return directory


def write_text(path: Path, text: str, encoding: str = "utf-8") -> Path:
    path.write_bytes(text.encode(encoding))
    return path


def records(count: int, start: int = 0) -> str:
    return "".join(LINE.format(j=j, t=f"{j / 100:.2f}") + "\n" for j in range(start, count))


def synthetic(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return np.arange(n) / 100, np.round(rng.normal(0.6, 0.2, (n, 4)), 4)


# --- public surface -----------------------------------------------------------------


def test_public_surface_is_exactly_all():
    public = {name for name in dir(recordings) if not name.startswith("_")}
    modules = {"errors", "labels", "reader", "writer", "cache", "annotations"}
    assert public - modules == set(recordings.__all__)
    for name in recordings.__all__:
        assert getattr(recordings, name) is not None


# --- round trips --------------------------------------------------------------------


def test_round_trip_is_exact_with_all_fields(tmp_path):
    time_s, torque = synthetic(5000)
    rng = np.random.default_rng(1)
    position = rng.normal(1180, 1, (5000, 4))
    velocity = rng.normal(0, 0.01, (5000, 4))
    start = dt.datetime(2025, 3, 14, 8, 0, 0)
    path = tmp_path / "rec.csv"
    write_recording(path, time_s, torque, 10.0, sync_s=-1.25, start_datetime=start,
                    position=position, velocity=velocity)
    recording = read_recording(path)
    assert isinstance(recording, Recording)
    assert recording.time_s.dtype == np.float64 and recording.torque.dtype == np.float64
    assert np.array_equal(recording.time_s, time_s)
    assert np.array_equal(recording.torque, torque)
    assert recording.calibration_s == 10.0
    assert recording.duration_s == 50.0  # last time + one period
    assert recording.sync_s == -1.25
    assert recording.start_datetime == start
    assert recording.samples == 5000
    assert recording.path == path


def test_round_trip_without_optional_fields(tmp_path):
    time_s, torque = synthetic(50)
    path = tmp_path / "rec.csv"
    write_recording(path, time_s, torque, 2.5, duration_s=3600)
    text = path.read_text()
    assert "starttimeE" not in text and "Position" not in text and "Velocity" not in text
    recording = read_recording(path)
    assert np.array_equal(recording.torque, torque)
    assert recording.start_datetime is None
    assert recording.duration_s == 3600.0 and recording.calibration_s == 2.5


def test_writer_writes_the_authors_layout(tmp_path):
    path = tmp_path / "rec.csv"
    write_recording(path, [0.17], [[0.7155, 0.5009, 0.6822, 0.5653]], 10,
                    duration_s=43200, start_datetime=dt.datetime(2025, 3, 14, 8, 0, 0, 170000),
                    position=[[1180.702, 1180.701, 1180.702, 1180.701]],
                    velocity=[[0.001, 0.007, -0.001, -0.015]])
    assert path.read_text().splitlines() == [
        "Tiempo: 43200 s",
        "Calibracion: 10 s",
        "Sync: 0 s",
        "#0, starttimeE: 2025-03-14 08:00:00.170000, starttime: 0.17s, Data: (0.7155, "
        "0.5009, 0.6822, 0.5653), Position: (1180.702, 1180.701, 1180.702, 1180.701), "
        "Velocity: (0.001, 0.007, -0.001, -0.015)",
    ]


def test_writer_rounds_to_its_decimals_and_reader_returns_exactly_that(tmp_path):
    rng = np.random.default_rng(2)
    torque = rng.normal(0, 30, (2000, 4))  # negatives, several integer digits
    time_s = np.arange(2000) / 100 + 1e-9
    path = tmp_path / "rec.csv"
    write_recording(path, time_s, torque, 10)
    recording = read_recording(path)
    assert np.array_equal(recording.torque, np.round(torque, 4))
    assert np.array_equal(recording.time_s, np.round(time_s, 2))


def test_writer_refuses_bad_input_and_leaves_the_old_file(tmp_path):
    path = tmp_path / "rec.csv"
    write_text(path, "old contents\n")
    time_s, torque = synthetic(10)
    with pytest.raises(ValueError, match="strictly increasing"):
        write_recording(path, np.r_[0.0, 0.001, time_s[2:]], torque, 10)  # 0.001 -> 0.00
    with pytest.raises(ValueError, match="shape"):
        write_recording(path, time_s, torque[:, :3], 10)
    with pytest.raises(ValueError, match="non-finite"):
        write_recording(path, time_s, np.where(torque > 0.6, np.nan, torque), 10)
    with pytest.raises(ValueError, match="too large"):  # fails while writing
        write_recording(path, time_s, torque * 1e15, 10)
    assert path.read_text() == "old contents\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv"]  # no temp file left


def test_values_equal_float_of_the_text(tmp_path):
    """Every number spelling the format allows reads as float() of its text."""
    spellings = [
        "0.7155", "-0.7155", "+0.5", ".5", "5.", "12", "-0", "0.0000000001",
        "123456789012345", "1234567.89012345", "0.1234567890123456789", "9007199254740993",
        "1e-3", "-2.5E+2", "3.14159265358979", "1180.702", "0000.1",
    ]
    lines = []
    for j, number in enumerate(spellings):
        data = ", ".join([number, spellings[-1 - j], number, "0.1"])
        lines.append(f"#{j}, starttime: {j * 0.37 + 0.001!r}s, Data: ({data})")
    path = write_text(tmp_path / "rec.csv", HEADER + "\n".join(lines) + "\n")
    recording = read_recording(path)
    for j, number in enumerate(spellings):
        assert recording.torque[j].tolist() == [float(number), float(spellings[-1 - j]),
                                                float(number), 0.1]
        assert recording.time_s[j] == float(repr(j * 0.37 + 0.001))


@pytest.mark.parametrize(
    "line",
    [
        "#3, starttime: 0.03s, Data: (1.25, -2.5, 3.75, 4)",
        "#3,starttime:0.03s,Data:(1.25,-2.5,3.75,4)",
        "#3 ,\tstarttime :  0.03 s , Data : ( 1.25 , -2.5 ,3.75,  4 )  ",
        "  #3, Data: (1.25, -2.5, 3.75, 4), starttime: 0.03s",
        "starttime: 0.03s, Data: (1.25, -2.5, 3.75, 4)",
        "#3, starttime:          0.03s, Data:        (1.25,        -2.5, 3.75, 4)",
        "#3, starttime: 0.03s, Data: (1.25, -2.5, 3.75, 4)\r",
    ],
)
def test_tolerates_whitespace_and_field_order(tmp_path, line):
    path = write_text(tmp_path / "rec.csv", HEADER + line + "\n")
    recording = read_recording(path)
    assert recording.time_s.tolist() == [0.03]
    assert recording.torque.tolist() == [[1.25, -2.5, 3.75, 4.0]]


def test_headers_in_any_order_optional_ones_ignored(tmp_path):
    text = (
        "Label: 1,0,1\nUndetected: 0, 0\n\nSync: -0.5 s\nCalibracion: 12.5 s\n"
        "Tiempo: 43200 s\n" + records(3)
    )
    recording = read_recording(write_text(tmp_path / "rec.csv", text))
    assert (recording.duration_s, recording.calibration_s, recording.sync_s) == (
        43200.0, 12.5, -0.5)
    assert recording.start_datetime == dt.datetime(2025, 3, 14, 8, 0, 0, 170000)


def test_sync_defaults_to_zero_and_unknown_header_warns(tmp_path):
    text = "Calibracion: 10 s\nOperator: Ana\nTiempo: 60 s\n" + records(3)
    with pytest.warns(RecordingWarning, match="unknown header 'Operator'"):
        recording = read_recording(write_text(tmp_path / "rec.csv", text))
    assert recording.sync_s == 0.0


def test_latin1_and_crlf_files(tmp_path):
    text = "Tiempo: 60 s\r\nCalibración: 10 s\r\nLabel: sí\r\n" + records(4).replace(
        "\n", "\r\n")
    recording = read_recording(write_text(tmp_path / "rec.csv", text, "latin-1"))
    assert recording.calibration_s == 10.0
    assert recording.time_s.tolist() == [0.0, 0.01, 0.02, 0.03]


def test_blank_lines_between_records_are_skipped(tmp_path):
    text = HEADER + records(2) + "\n   \n" + records(4, start=2) + "\n\n"
    assert read_recording(write_text(tmp_path / "rec.csv", text)).samples == 4


def test_blocks_and_long_lines_do_not_change_the_result(tmp_path, monkeypatch):
    """Lines cut by block boundaries, and a line longer than a block, parse the same."""
    time_s, torque = synthetic(3000, seed=3)
    path = tmp_path / "rec.csv"
    write_recording(path, time_s, torque, 10, start_datetime=dt.datetime(2025, 1, 1))
    with open(path, "a") as handle:
        handle.write("#3000, starttime: 30.00s, Data: (1, 2, 3, 4), Note: " + "x" * 5000 + "\n")
    whole = read_recording(path, use_cache=False)
    monkeypatch.setattr(recording_reader, "_BLOCK_BYTES", 1000)
    small = read_recording(path, use_cache=False)
    assert np.array_equal(whole.time_s, small.time_s) and whole.samples == 3001
    assert np.array_equal(whole.torque, small.torque)
    assert np.array_equal(small.torque[:3000], torque)


def test_recording_arrays_are_read_only(tmp_path):
    path = tmp_path / "rec.csv"
    write_recording(path, *synthetic(10), 1.0)
    for recording in (read_recording(path), read_recording(path)):  # parsed, then cached
        with pytest.raises(ValueError):
            recording.torque[0, 0] = 1.0
        with pytest.raises(ValueError):
            recording.time_s[0] = 1.0


# --- errors -------------------------------------------------------------------------


def error_of(path: Path) -> RecordingError:
    with pytest.raises(RecordingError) as caught:
        read_recording(path)
    error = caught.value
    assert isinstance(error, ValueError)
    assert error.path == path and str(path) in str(error)
    return error


def test_malformed_record_in_the_middle_names_line_and_shows_it(tmp_path):
    bad = "#2, starttime: 0.02s, Data: (0.7155, 0.5009, 0.6822)"
    text = HEADER + records(2) + bad + "\n" + records(5, start=3)
    error = error_of(write_text(tmp_path / "rec.csv", text))
    assert error.line == 6
    assert "line 6" in str(error) and bad in str(error)
    assert "malformed Data field" in str(error) and "4 numbers" in str(error)


@pytest.mark.parametrize(
    ("record", "reason"),
    [
        ("#2, starttime: 0.02s, Data: (0.7, 0.5, 0.6, abc)", "malformed Data field"),
        ("#2, starttime: 0.02s, Data: (0.7, 0.5, 0.6, 1e999)", "out of the float range"),
        ("#2, starttime: 0.02s, Data: (0.7, 0.5, 0.6, nan)", "malformed Data field"),
        ("#2, starttime: 0.02s, Position: (0.7, 0.5, 0.6, 0.1)", "missing Data field"),
        ("#2, starttime: 0.02s, Data: (1, 2, 3, 4), Data: (1, 2, 3, 4)", "Data field appears 2"),
        ("#2, starttime: 0.02, Data: (1, 2, 3, 4)", "malformed starttime field"),
        ("#2, Data: (1, 2, 3, 4)", "missing starttime field"),
        ("#2, starttime: 0.02s, Data: (1 2, 3, 4, 5)", "malformed Data field"),
        ("#2, starttime: 0.02s, Data: (1.2.3, 3, 4, 5)", "malformed Data field"),
        ("Tiempo: 3600 s", "header line after the first record"),
        ("garbage", "missing starttime field"),
    ],
)
def test_each_bad_record_gets_its_reason(tmp_path, record, reason):
    text = HEADER + records(2) + record + "\n" + records(4, start=3)
    error = error_of(write_text(tmp_path / "rec.csv", text))
    assert error.line == 6 and reason in error.reason and record in str(error)


def test_non_increasing_time_names_both_lines(tmp_path):
    text = HEADER + records(3) + LINE.format(j=3, t="0.01") + "\n" + records(6, start=4)
    error = error_of(write_text(tmp_path / "rec.csv", text))
    assert error.line == 7
    assert "not after 0.02 s on line 6" in str(error) and "strictly increasing" in str(error)


def test_non_increasing_time_across_blocks(tmp_path, monkeypatch):
    monkeypatch.setattr(recording_reader, "_BLOCK_BYTES", 1000)
    text = HEADER + records(40) + LINE.format(j=40, t="0.39") + "\n"
    error = error_of(write_text(tmp_path / "rec.csv", text))
    assert error.line == 44 and "not after 0.39 s on line 43" in str(error)


@pytest.mark.parametrize(
    ("header", "reason", "line"),
    [
        ("Tiempo: soon s\nCalibracion: 10 s\n", "header 'Tiempo' must be a number", 1),
        ("Tiempo: 60 s\nCalibracion: 10 s\nSync: ? s\n", "header 'Sync' must be a number", 3),
        ("Calibracion: 10 s\n", "missing header 'Tiempo'", None),
        ("Tiempo: 60 s\n", "missing header 'Calibracion'", None),
        ("Tiempo: 60 s\nTiempo: 61 s\nCalibracion: 10 s\n", "given twice (first on line 1)", 2),
        ("Tiempo: 60 s\nthis is not a header\nCalibracion: 10 s\n", "not a header line", 2),
    ],
)
def test_header_errors(tmp_path, header, reason, line):
    error = error_of(write_text(tmp_path / "rec.csv", header + records(3)))
    assert reason in str(error) and error.line == line


def test_a_file_without_line_ends_is_one_bounded_error(tmp_path):
    # 2 GB of NULs (a sparse file: no disk space) must not become a 2-GiB line in memory.
    path = tmp_path / "nul.csv"
    with open(path, "wb") as handle:
        handle.truncate(2 << 30)
    error = error_of(path)
    assert error.line == 1 and "longer than 65536 bytes" in str(error)
    assert "\n" not in str(error)


def test_an_overlong_record_line_is_refused(tmp_path):
    long_line = "#0, starttime: 0.00s, Data: (" + "1" * (8 << 20) + ", 1, 1, 1)\n"
    error = error_of(write_text(tmp_path / "rec.csv", HEADER + records(3) + long_line))
    assert "longer than" in str(error) and error.line == 7


def test_no_records(tmp_path):
    error = error_of(write_text(tmp_path / "rec.csv", HEADER + "\n"))
    assert "no records" in str(error) and error.line is None


def test_error_survives_pickling(tmp_path):
    import pickle

    error = error_of(write_text(tmp_path / "rec.csv", HEADER))
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.path, copy.line, copy.reason, str(copy)) == (
        error.path, error.line, error.reason, str(error))


@pytest.mark.parametrize(
    "tail",
    [
        "#3, starttime: 0.03s, Data: (0.7155, 0.5009, 0.68",
        "#3, starttime: 0.03s, Data: (0.7155, 0.5009, 0.6822, 0.5653",
        "#3, starttime: 0.0",
        "#3, starttime: 0.03s, Data: (0.7155, 0.5009, 0.6822)\n\n",
    ],
)
def test_truncated_last_line_is_dropped_with_a_warning(tmp_path, tail):
    path = write_text(tmp_path / "rec.csv", HEADER + records(3) + tail)
    with pytest.warns(RecordingWarning, match=r"line 7: dropped the last line") as caught:
        recording = read_recording(path)
    assert str(path) in str(caught[0].message)
    assert recording.samples == 3 and recording.time_s[-1] == 0.02


def test_complete_file_reads_without_warnings(tmp_path):
    path = tmp_path / "rec.csv"
    write_recording(path, *synthetic(100), 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_recording(path)


# --- cache --------------------------------------------------------------------------


def count_parses(monkeypatch) -> list[Path]:
    parsed: list[Path] = []
    real = recording_reader._parse

    def counting(path, hasher):
        parsed.append(path)
        return real(path, hasher)

    monkeypatch.setattr(recording_reader, "_parse", counting)
    return parsed


def test_cache_hit_is_keyed_by_content_not_name(tmp_path, cache_dir, monkeypatch):
    parsed = count_parses(monkeypatch)
    path = tmp_path / "rec.csv"
    write_recording(path, *synthetic(200), 10)
    first = read_recording(path)
    entries = list(cache_dir.iterdir())
    assert len(entries) == 1 and first.sha256 in entries[0].name
    copy = tmp_path / "copy.csv"
    shutil.copy(path, copy)
    os.utime(copy, (0, 0))
    second = read_recording(copy)
    assert parsed == [path]  # the copy came from the cache
    assert second.path == copy
    assert np.array_equal(second.torque, first.torque)
    assert np.array_equal(second.time_s, first.time_s)
    assert (second.calibration_s, second.duration_s, second.sync_s, second.start_datetime) == (
        first.calibration_s, first.duration_s, first.sync_s, first.start_datetime)
    with open(copy, "r+b") as handle:  # same size and name, one digit changed
        handle.seek(-4, os.SEEK_END)
        digit = handle.read(1)
        handle.seek(-4, os.SEEK_END)
        handle.write(b"9" if digit != b"9" else b"8")
    changed = read_recording(copy)
    assert parsed == [path, copy]
    assert not np.array_equal(changed.torque, first.torque)


def test_no_cache_parses_the_text_again(tmp_path, monkeypatch):
    parsed = count_parses(monkeypatch)
    path = tmp_path / "rec.csv"
    write_recording(path, *synthetic(20), 10)
    read_recording(path)
    read_recording(path, use_cache=False)
    assert parsed == [path, path]


def test_corrupt_cache_entry_is_rebuilt_with_a_warning(tmp_path, cache_dir, monkeypatch, caplog):
    path = tmp_path / "rec.csv"
    write_recording(path, *synthetic(20), 10)
    expected = read_recording(path)
    entry = recording_cache.entry_path(expected.sha256)
    for damage in (b"not a zip file", entry.read_bytes()[:200]):
        entry.write_bytes(damage)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="gateway.recordings"):
            recording = read_recording(path)
        assert "ignoring unreadable cache entry" in caplog.text and str(entry) in caplog.text
        assert np.array_equal(recording.torque, expected.torque)
        assert recording_cache.load(expected.sha256) is not None  # rebuilt


def test_cache_entry_with_wrong_shapes_is_ignored(tmp_path, caplog):
    path = tmp_path / "rec.csv"
    write_recording(path, *synthetic(20), 10)
    expected = read_recording(path)
    entry = recording_cache.entry_path(expected.sha256)
    with open(entry, "wb") as handle:
        np.savez(handle, time_s=np.zeros(3), torque=np.zeros((3, 2)), meta="{}")
    with caplog.at_level(logging.WARNING, logger="gateway.recordings"):
        recording = read_recording(path)
    assert "ignoring" in caplog.text
    assert np.array_equal(recording.torque, expected.torque)


def test_unwritable_cache_still_returns_the_data(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the cache directory should be")
    monkeypatch.setenv("CDPR_CACHE_DIR", str(blocker / "cache"))
    path = tmp_path / "rec.csv"
    time_s, torque = synthetic(20)
    write_recording(path, time_s, torque, 10)
    with caplog.at_level(logging.WARNING, logger="gateway.recordings"):
        recording = read_recording(path)
    assert "cannot write recording cache" in caplog.text
    assert np.array_equal(recording.torque, torque)


def test_cache_dir_default(monkeypatch):
    monkeypatch.delenv("CDPR_CACHE_DIR")
    assert recording_cache.cache_dir() == Path.home() / ".cache" / "cdpr-gateway"


def test_last_line_without_newline_and_a_bom(tmp_path):
    text = "\ufeff" + HEADER + records(3).rstrip("\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        recording = read_recording(write_text(tmp_path / "rec.csv", text))
    assert recording.time_s.tolist() == [0.0, 0.01, 0.02]


def test_empty_file(tmp_path):
    error = error_of(write_text(tmp_path / "rec.csv", ""))
    assert "missing header 'Tiempo'" in str(error)
