"""``cdpr-gateway run``: refused configs name the file, the key and the reason.

The command runs in-process (click's runner: the same code path as the
console script) except the port test, which starts the real OPC-UA server.
"""

from __future__ import annotations

import socket

import pytest
from click.testing import CliRunner

from gateway.cli import main

pytestmark = pytest.mark.slow  # real time against subprocesses and servers


def run(*args: str):
    return CliRunner().invoke(main, ["run", *args])


@pytest.mark.parametrize(("text", "key", "reason"), [
    ("[[robots]]\nname = 'cdpr1'\nams_port = 70000\n", "robots[0].ams_port", "less than or equal"),
    ("[detector]\nmethod = 'adaptive'\nwindow = 5\n", "detector.window", "unknown key"),
    ("[opcua]\nendpoint = 'http://x:1/'\n", "opcua.endpoint", "not an opc.tcp"),
    ("[[robots]\nname = 'x'\n", "", "TOML syntax error"),
    ("[detector.params]\nwindow_length = 3\n", "detector", "window_length"),
])
def test_a_bad_config_is_refused_with_file_key_and_reason(tmp_path, text, key, reason):
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    result = run("--config", str(path))
    assert result.exit_code == 2, result.output
    assert f"Error: {path}: {key}" in result.output and reason in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)


def test_a_missing_config_file_is_refused(tmp_path):
    result = run("--config", str(tmp_path / "nope.toml"))
    assert result.exit_code == 2
    assert "nope.toml" in result.output and "cannot read" in result.output


def test_a_taken_opcua_port_stops_the_start_with_exit_1(tmp_path):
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
    assert result.exit_code == 1, result.output
    assert "Error: OPC-UA server" in result.output and str(port) in result.output
