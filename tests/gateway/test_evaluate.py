"""``cdpr-gateway evaluate`` end to end: a real simulated recording written by
``cdpr-plc-mock simulate``, the real CLI in a subprocess."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
SCORING_KEYS = {"tp_pct", "tn_pct", "event_recall_pct", "false_alarms_per_hour", "events"}


def gateway(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "cdpr-gateway"), *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "rec.csv"
    subprocess.run([str(BIN / "cdpr-plc-mock"), "simulate", "--scenario", "paper-09",
                    "--hours", "0.1", "--seed", "3", "--out", str(out)],
                   check=True, capture_output=True, timeout=120)
    return out


def test_json_has_the_interface_schema_for_all_methods(recording, tmp_path):
    done = gateway("evaluate", str(recording), "--method", "all", "--json", "-",
                   "--set", "refit_holdoff_s=20")
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert set(doc) == {"recording", "samples", "duration_s", "calibration_s", "methods"}
    assert doc["samples"] == 36000 and doc["duration_s"] == 360.0 and doc["calibration_s"] == 10.0
    assert list(doc["methods"]) == ["adaptive", "paper", "no-update", "power"]
    for method, entry in doc["methods"].items():
        assert set(entry) == SCORING_KEYS | {"refits", "wall_s", "anomaly_intervals"}, method
        assert all(len(pair) == 2 and pair[0] <= pair[1] for pair in entry["anomaly_intervals"])
        for event in entry["events"]:
            assert set(event) == {"start_s", "end_s", "detected", "latency_s"}
    adaptive = doc["methods"]["adaptive"]
    assert adaptive["event_recall_pct"] == 100.0 and adaptive["tp_pct"] > 95.0
    assert doc["methods"]["power"]["tp_pct"] < 50.0


def test_without_labels_scoring_keys_are_omitted(recording, tmp_path):
    alone = tmp_path / "alone.csv"
    shutil.copy(recording, alone)
    done = gateway("evaluate", str(alone), "--json", "-")
    assert done.returncode == 0, done.stderr
    entry = json.loads(done.stdout)["methods"]["adaptive"]
    assert set(entry) == {"refits", "wall_s", "anomaly_intervals"}
    assert entry["anomaly_intervals"]  # the wind is still flagged


def test_table_set_and_plot(recording, tmp_path):
    png = tmp_path / "out.png"
    report = tmp_path / "out.json"
    done = gateway("evaluate", str(recording), "--labels", str(recording.with_suffix(".log")),
                   "--method", "paper", "--method", "power", "--set", "S=50", "--set",
                   "gamma=0.2", "--plot", str(png), "--json", str(report), "--no-cache")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "TP %" in lines[1] and "refits" in lines[1]
    assert lines[3].startswith("paper") and lines[4].startswith("power")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert set(json.loads(report.read_text())["methods"]) == {"paper", "power"}


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("Q=3", "unknown detector parameter 'Q'"),
        ("S=abc", "S needs a int value"),
        ("gamma=1.5", "gamma must be < 1"),
        ("calibration_s=inf", "calibration_s must be finite"),
        ("guard_s=1e308", "guard_s must be <= 3600"),
        ("random_state=-1", "random_state must be >= 0"),
        ("M", "expected NAME=VALUE"),
    ],
)
def test_bad_set_is_a_clear_usage_error(recording, assignment, message):
    done = gateway("evaluate", str(recording), "--set", assignment)
    assert done.returncode == 2
    assert message in done.stderr


def test_help_lists_every_parameter():
    from gateway.detector import PARAMETERS

    done = gateway("evaluate", "--help")
    assert done.returncode == 0
    flat = " ".join(done.stdout.split())
    for name in PARAMETERS:
        assert name in flat, name
    assert "REC.log beside REC.csv" in flat


def test_unreadable_recording_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("not a recording\n")
    done = gateway("evaluate", str(bad))
    assert done.returncode == 1
    assert "bad.csv" in done.stderr


def test_a_calibration_longer_than_the_records_is_one_line_error(recording):
    done = gateway("evaluate", str(recording), "--set", "calibration_s=3000")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert str(recording) in done.stderr
    assert "calibration_s=3000.0 s is longer than the recording's records" in done.stderr
