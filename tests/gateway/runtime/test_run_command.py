"""``cdpr-gateway run``: refused configs name the file, the key and the reason (subprocess)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "from gateway.cli import main; main()", "run",
                           *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(("text", "key", "reason"), [
    ("[[robots]]\nname = 'cdpr1'\nams_port = 70000\n", "robots[0].ams_port", "less than or equal"),
    ("[detector]\nmethod = 'adaptive'\nwindow = 5\n", "detector.window", "unknown key"),
    ("[opcua]\nendpoint = 'http://x:1/'\n", "opcua.endpoint", "not an opc.tcp"),
    ("[[robots]\nname = 'x'\n", "", "TOML syntax error"),
])
def test_a_bad_config_is_refused_with_file_key_and_reason(tmp_path, text, key, reason):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    result = run("--config", str(path))
    assert result.returncode == 2, result.stderr
    assert str(path) in result.stderr
    assert key in result.stderr and reason in result.stderr
    assert "Traceback" not in result.stderr


def test_a_missing_config_file_is_refused(tmp_path):
    result = run("--config", str(tmp_path / "nope.toml"))
    assert result.returncode == 2
    assert "nope.toml" in result.stderr and "cannot read" in result.stderr


def test_detector_parameters_the_method_does_not_know_are_refused(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[detector.params]\nwindow_length = 3\n", encoding="utf-8")
    result = run("--config", str(path))
    assert result.returncode == 2
    assert f"{path}: detector:" in result.stderr and "window_length" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_taken_opcua_port_stops_the_start_with_exit_1(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.104", 0))
        taken.listen()
        port = taken.getsockname()[1]
        path = tmp_path / "gw.toml"
        path.write_text(f"""
[opcua]
endpoint = "opc.tcp://127.0.0.104:{port}/cdpr-gateway"
allow_insecure_read = true
security_policies = []
[metrics]
enabled = false
""", encoding="utf-8")
        result = run("--config", str(path))
    assert result.returncode == 1, result.stderr
    assert "event=start_failed" in result.stderr and str(port) in result.stderr
