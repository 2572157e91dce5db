"""Fault: a bad configuration. ``cdpr-gateway run`` refuses it at start, naming file, key
and reason (exit 2), and a secure setup that cannot work stops the start (exit 1).

A few cases through the real command line (each costs a process start); the loader's
own cases are in tests/gateway/test_config.py and fuzzed in tests/fuzz."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(60)]


def run(config) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "from gateway.cli import main; main()", "run",
                           "--config", str(config)], capture_output=True, text=True, timeout=50)


@pytest.mark.parametrize("text,key,reason", [
    ("[[robots]]\nams_port = 70000\n", "robots[0].ams_port", "less than or equal to 65535"),
    ("[opcua]\nsecurity_policies = [\"Basic128Rsa15\"]\n", "opcua.security_policies",
     "Basic256Sha256"),
    ("[opcua\nendpoint = 1\n", "", "TOML syntax error"),
])
def test_a_bad_config_is_refused_naming_file_key_and_reason(tmp_path, text, key, reason) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(text, encoding="utf-8")
    result = run(config)
    assert result.returncode == 2, result.stderr
    assert str(config) in result.stderr and key in result.stderr and reason in result.stderr
    assert "Traceback" not in result.stderr


def test_a_secure_setup_without_trusted_clients_stops_the_start(tmp_path, next_ip) -> None:
    ip = next_ip()
    (tmp_path / "pki" / "trusted").mkdir(parents=True)
    config = tmp_path / "gateway.toml"
    config.write_text(f"""
[opcua]
endpoint = "opc.tcp://{ip}:48401/cdpr-gateway"

[[opcua.users]]
name = "hmi"
role = "viewer"
password_hash = "pbkdf2_sha256$100000$c2FsdHNhbHRzYWx0$q83vEjMrwXy9SW6wPVVDfXTFiOq3rDn9kOSC0dmtYcU="

[[robots]]
ip = "{ip}"

[metrics]
enabled = false

[models]
directory = "models"
""", encoding="utf-8")
    result = run(config)
    assert result.returncode == 1, result.stderr
    assert "holds no client certificate" in result.stderr
    assert "level=ERROR" in result.stderr and "OPC-UA server" in result.stderr
    assert "Traceback" not in result.stderr
