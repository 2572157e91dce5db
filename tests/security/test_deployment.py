"""The shipped deployment holds: unit file, docs/DEPLOY.md and the file-mode checks agree.

Without root, what can be checked is checked: the unit's directives (and
``systemd-analyze verify`` where installed), that the unit's install comment
and DEPLOY.md give the same commands, that the production config writes only
inside the unit's writable paths, and how the gateway treats a private key or
a config with password hashes that other users can read (temporary files).
"""

from __future__ import annotations

import logging
import re
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from gateway.config import OpcUaConfig, load_config
from gateway.errors import FlagServerError
from gateway.opcua.pki import ensure_server_certificate

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "config" / "systemd" / "cdpr-gateway.service"
DEPLOY = REPO / "docs" / "DEPLOY.md"
PRODUCTION = REPO / "config" / "gateway.toml"
STATE_DIR = Path("/var/lib/cdpr-gateway")
CONFIG_DIR = Path("/etc/cdpr-gateway")


def unit_directives(text: str) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values (systemd allows a key more than once)."""
    sections: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    section = ""
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        sections[section][key].append(value)
    return sections


def test_the_unit_runs_unprivileged_and_locked_down() -> None:
    service = unit_directives(UNIT.read_text())["Service"]
    assert service["User"] == ["cdpr-gateway"] and service["Group"] == ["cdpr-gateway"]
    for key, value in {"NoNewPrivileges": "true", "ProtectSystem": "strict",
                       "ProtectHome": "true", "PrivateTmp": "true", "PrivateDevices": "true",
                       "CapabilityBoundingSet": "", "AmbientCapabilities": "",
                       "StateDirectory": "cdpr-gateway", "RestrictSUIDSGID": "true"}.items():
        assert service[key] == [value], key
    families = service["RestrictAddressFamilies"][0].split()
    assert set(families) <= {"AF_INET", "AF_INET6", "AF_UNIX"}, families
    assert service["ReadWritePaths"] == [str(STATE_DIR)]


def test_the_production_config_writes_only_into_the_state_directory() -> None:
    service = unit_directives(UNIT.read_text())["Service"]
    config_file = Path(re.search(r"--config (\S+)", service["ExecStart"][0]).group(1))
    assert config_file.parent == CONFIG_DIR
    # As installed: relative paths are taken from /etc/cdpr-gateway.
    installed = CONFIG_DIR / "gateway.toml"
    config = load_config(PRODUCTION)
    relative_to_etc = {
        name: (CONFIG_DIR / path.relative_to(PRODUCTION.parent)
               if path.is_relative_to(PRODUCTION.parent) else path)
        for name, path in (("models", config.models.directory),
                           ("certificate", config.opcua.certificate),
                           ("private_key", config.opcua.private_key),
                           ("trusted_dir", config.opcua.trusted_dir))}
    writable = [Path(p) for p in service["ReadWritePaths"]]
    for name in ("models", "certificate", "private_key"):
        assert any(relative_to_etc[name].is_relative_to(w) for w in writable), name
    # The trust store and the config stay outside: the service cannot change them.
    for path in (relative_to_etc["trusted_dir"], installed):
        assert not any(path.is_relative_to(w) for w in writable), path


def test_the_unit_comment_and_deploy_md_give_the_same_install_commands() -> None:
    unit_commands = [line.lstrip("# ").strip() for line in UNIT.read_text().splitlines()
                     if line.startswith("#   sudo ")]
    deploy = DEPLOY.read_text()
    assert unit_commands, "the unit's comment lists no install commands"
    deploy_commands = [line.strip() for line in deploy.splitlines()
                       if line.strip().startswith("sudo ")]
    for command in unit_commands:
        assert command in deploy_commands, command
    # DEPLOY.md must not hand the service its own trust store or config.
    assert not re.search(r"chown\s+cdpr-gateway\S*\s+/etc/", deploy)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed")
def test_systemd_analyze_verifies_the_unit(tmp_path: Path) -> None:
    # The executables as this checkout has them (/opt/cdpr-gateway is not installed here).
    venv_bin = Path(sys.executable).parent
    if not (venv_bin / "cdpr-gateway").exists():
        pytest.skip(f"{venv_bin}/cdpr-gateway is not installed")
    unit = tmp_path / "cdpr-gateway.service"
    unit.write_text(UNIT.read_text().replace("/opt/cdpr-gateway/bin/", f"{venv_bin}/"))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "cdpr-gateway.service" not in result.stderr, result.stderr


# --------------------------------------------------------------------------- file modes


def key_pair(tmp_path: Path) -> OpcUaConfig:
    config = OpcUaConfig(certificate=tmp_path / "pki" / "c.der",
                         private_key=tmp_path / "pki" / "k.pem")
    ensure_server_certificate(config)  # made: key 0600
    return config


@pytest.mark.parametrize("mode", [0o600, 0o400, 0o640])
def test_a_private_key_only_its_owner_and_group_can_read_is_used(tmp_path: Path,
                                                                 mode: int) -> None:
    config = key_pair(tmp_path)
    config.private_key.chmod(mode)
    ensure_server_certificate(config)


@pytest.mark.parametrize("mode", [0o644, 0o604, 0o660, 0o666])
def test_a_private_key_others_can_read_or_change_is_refused(tmp_path: Path, mode: int) -> None:
    config = key_pair(tmp_path)
    config.private_key.chmod(mode)
    with pytest.raises(FlagServerError, match=rf"opcua\.private_key .*k\.pem: mode 0{mode:o}"):
        ensure_server_certificate(config)


def test_a_generated_key_is_owner_only(tmp_path: Path) -> None:
    config = key_pair(tmp_path)
    assert config.private_key.stat().st_mode & 0o777 == 0o600


USERS = """
[opcua]
allow_insecure_read = true
security_policies = []

[[opcua.users]]
name = "op"
role = "operator"
password_hash = "pbkdf2_sha256$100000$c2FsdHNhbHRzYWx0$q83vEjMrwXy9SW6wPVVDfXTFiOq3rDn9kOSC0dmtYcU="
"""


@pytest.mark.parametrize("mode,warned", [(0o640, False), (0o600, False), (0o644, True),
                                         (0o664, True)])
def test_a_config_with_password_hashes_others_can_read_is_warned_about(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, mode: int, warned: bool) -> None:
    path = tmp_path / "gateway.toml"
    path.write_text(USERS)
    path.chmod(mode)
    with caplog.at_level(logging.WARNING, logger="gateway.config"):
        load_config(path)
    messages = [r.getMessage() for r in caplog.records if r.name == "gateway.config"]
    assert bool(messages) is warned, messages
    if warned:
        assert messages == [f"{path}: holds OPC-UA password hashes and mode 0{mode:o} lets "
                            f"other users read or change it; `chmod 640 {path}` (owner rw, "
                            "group at most r)"]
