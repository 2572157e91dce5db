"""Property tests of the two file readers the gateway trusts: config and recordings.

- ``load_config``: random TOML documents (known and unknown keys, values of
  every TOML type, non-finite floats) and random byte mutations of the
  shipped config/gateway.toml give a valid config or a ConfigError naming
  the file, never another exception.
- ``read_recording``: random mutations of a valid recording give either a
  RecordingError naming the file (and the line, when the fault is on one) or
  a parse that says exactly what the text says: every row equals the value
  an independent strict parse of the same line gives. Never silent wrong data.
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.config import ConfigError, GatewayConfig, load_config
from gateway.recordings import RecordingError, RecordingWarning, read_recording, write_recording

REPO = Path(__file__).resolve().parents[2]
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


# --------------------------------------------------------------------------- config

def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"


KEYS = {
    "opcua": ["endpoint", "application_uri", "allow_insecure_read", "security_policies",
              "certificate", "private_key", "trusted_dir", "max_sessions", "max_subscriptions",
              "session_timeout_s", "bogus"],
    "detector": ["method", "M", "S", "gamma", "K_max", "calibration_s", "other"],
    "robots": ["name", "source", "ip", "ams_net_id", "ams_port", "opcua_endpoint",
               "poll_interval_s", "write_interval_s", "typo"],
    "runtime": ["log_level"], "metrics": ["enabled", "host", "port"],
    "models": ["directory"], "extra": ["x"],
}
scalars = st.one_of(
    st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(),
    st.text(st.characters(codec="utf-8", exclude_categories=["Cs", "Cc"]), max_size=30),
    st.sampled_from(["opc.tcp://127.0.0.1:4840/x", "127.0.0.1", "127.0.0.1.1.1", "adaptive",
                     "ads", "opcua", "INFO", "Basic256Sha256", "cdpr1", "pki/x.der"]))
values = st.one_of(scalars, st.lists(scalars, max_size=3))


@st.composite
def toml_documents(draw) -> str:
    lines = []
    for section in draw(st.lists(st.sampled_from(sorted(KEYS)), unique=True, max_size=7)):
        header = f"[[{section}]]" if section == "robots" else f"[{section}]"
        for _ in range(draw(st.integers(1, 2)) if section == "robots" else 1):
            lines.append(header)
            for key in draw(st.lists(st.sampled_from(KEYS[section]), unique=True, max_size=5)):
                lines.append(f"{key} = {_toml_value(draw(values))}")
    return "\n".join(lines) + "\n"


def _load(path: Path) -> None:
    try:
        config = load_config(path)
    except ConfigError as error:
        assert str(path) in str(error)
        assert error.file == path
    else:
        assert isinstance(config, GatewayConfig)
        assert config.robots and all(r.ams_net_id for r in config.robots)


@SETTINGS
@given(document=toml_documents())
def test_random_toml_gives_a_config_or_a_config_error(tmp_path_factory, document) -> None:
    path = tmp_path_factory.mktemp("cfg") / "gateway.toml"
    path.write_text(document, encoding="utf-8")
    _load(path)


@SETTINGS
@given(data=st.data())
def test_mutated_production_config_gives_a_config_or_a_config_error(tmp_path_factory,
                                                                    data) -> None:
    raw = bytearray((REPO / "config" / "gateway.toml").read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        position = data.draw(st.integers(0, len(raw) - 1))
        action = data.draw(st.sampled_from(["replace", "delete", "insert", "truncate"]))
        byte = data.draw(st.integers(0, 255))
        if action == "replace":
            raw[position] = byte
        elif action == "delete":
            del raw[position]
        elif action == "insert":
            raw.insert(position, byte)
        else:
            del raw[position:]
            break
    path = tmp_path_factory.mktemp("cfgm") / "gateway.toml"
    path.write_bytes(bytes(raw))
    _load(path)


# --------------------------------------------------------------------------- recordings

STRICT_RECORD = re.compile(
    r"^#(\d+), starttimeE: [0-9: .-]+, starttime: ([0-9.]+)s, "
    r"Data: \((-?[0-9.]+), (-?[0-9.]+), (-?[0-9.]+), (-?[0-9.]+)\)(, Position: .*)?$")


@pytest.fixture(scope="module")
def valid_recording(tmp_path_factory) -> bytes:
    rng = np.random.default_rng(5)
    n = 60
    time_s = np.arange(n) / 100.0
    torque = np.round(np.array([0.72, 0.50, 0.68, 0.57]) + rng.normal(0, 0.01, (n, 4)), 4)
    path = tmp_path_factory.mktemp("valid") / "rec.csv"
    import datetime as dt
    write_recording(path, time_s, torque, 0.2, start_datetime=dt.datetime(2025, 3, 14, 8),
                    position=torque * 0 + 1180.7, velocity=torque * 0)
    return path.read_bytes()


def _strict_rows(text: str) -> dict[float, tuple[float, ...]]:
    """time -> torques, for every line that is unambiguously a record (independent parse)."""
    rows = {}
    for line in text.splitlines():
        match = STRICT_RECORD.match(line.strip())
        if match:
            rows[float(match[2])] = tuple(float(match[i]) for i in range(3, 7))
    return rows


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("CDPR_CACHE_DIR", str(tmp_path / "cache"))


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_recording_is_refused_by_line_or_read_exactly(tmp_path_factory, valid_recording,
                                                              data) -> None:
    raw = bytearray(valid_recording)
    for _ in range(data.draw(st.integers(1, 3))):
        action = data.draw(st.sampled_from(
            ["digit", "digit", "replace", "delete", "insert", "truncate", "duplicate_line",
             "swap_lines", "drop_line"]))
        if action == "digit":
            positions = [i for i, b in enumerate(raw) if 48 <= b <= 57]
            if positions:  # an earlier truncation may have left no digit
                raw[data.draw(st.sampled_from(positions))] = data.draw(st.integers(48, 57))
        elif action in ("replace", "delete", "insert", "truncate"):
            position = data.draw(st.integers(0, max(0, len(raw) - 1)))
            byte = data.draw(st.integers(0, 255))
            if action == "replace" and raw:
                raw[position] = byte
            elif action == "delete" and raw:
                del raw[position]
            elif action == "insert":
                raw.insert(position, byte)
            else:
                del raw[position:]
        else:
            lines = bytes(raw).split(b"\n")
            i = data.draw(st.integers(0, len(lines) - 1))
            j = data.draw(st.integers(0, len(lines) - 1))
            if action == "duplicate_line":
                lines.insert(i, lines[i])
            elif action == "swap_lines":
                lines[i], lines[j] = lines[j], lines[i]
            else:
                del lines[i]
            raw = bytearray(b"\n".join(lines))
    path = tmp_path_factory.mktemp("mut") / "rec.csv"
    path.write_bytes(bytes(raw))
    n_lines = bytes(raw).count(b"\n") + 1
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecordingWarning)
            recording = read_recording(path, use_cache=False)
    except RecordingError as error:
        assert error.path == path
        assert error.line is None or 1 <= error.line <= n_lines
        assert str(path) in str(error)
        return
    text = bytes(raw).decode("utf-8", "replace")
    strict = _strict_rows(text)
    times = list(recording.time_s)
    assert np.all(np.diff(recording.time_s) > 0)
    assert len(times) <= text.count("Data")
    for time_s, row in zip(times, recording.torque, strict=True):
        expected = strict.get(round(float(time_s), 6))
        if expected is None:
            expected = next((v for t, v in strict.items() if abs(t - time_s) < 1e-9), None)
        if expected is not None:  # the line is unambiguous: its numbers exactly
            assert tuple(float(v) for v in row) == pytest.approx(expected, rel=1e-6, abs=1e-9)
    # every unambiguous record line was read (none silently dropped, except a cut last line)
    read_times = {round(float(t), 6) for t in times}
    missing = [t for t in strict if round(t, 6) not in read_times]
    assert len(missing) <= 1, missing


def test_the_strict_oracle_reads_the_unmutated_file(tmp_path, valid_recording) -> None:
    """Control: the independent parse sees every record of the valid file, as the reader does."""
    path = tmp_path / "rec.csv"
    path.write_bytes(valid_recording)
    recording = read_recording(path, use_cache=False)
    strict = _strict_rows(valid_recording.decode())
    assert len(strict) == len(recording.time_s) == 60
    assert np.allclose(np.array(list(strict.values())), recording.torque, rtol=1e-6)
