"""Config loading: defaults, every kind of bad input, the shipped files, password hashes."""

from __future__ import annotations

from pathlib import Path

import pytest

import gateway.config as config_module
from gateway.config import ConfigError, GatewayConfig, load_config
from gateway.opcua.passwords import hash_password, verify_password

REPO = Path(__file__).resolve().parents[2]

# One hash for the whole module: PBKDF2 is deliberately slow.
OPERATOR_HASH = hash_password("correct horse")


def write(tmp_path: Path, text: str, name: str = "gateway.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_public_surface() -> None:
    for name in config_module.__all__:
        assert hasattr(config_module, name), name


# --------------------------------------------------------------------------- defaults


def test_empty_file_gives_every_documented_default(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, ""))
    opcua = config.opcua
    assert opcua.endpoint == "opc.tcp://0.0.0.0:4840/cdpr-gateway"
    assert opcua.application_uri == "urn:cdpr-gateway:server"
    assert opcua.allow_insecure_read is False
    assert opcua.security_policies == ("Basic256Sha256", "Aes256_Sha256_RsaPss")
    assert opcua.certificate == tmp_path / "pki" / "server_cert.der"
    assert opcua.private_key == tmp_path / "pki" / "server_key.pem"
    assert opcua.trusted_dir == tmp_path / "pki" / "trusted"
    assert opcua.users == ()
    assert (opcua.max_sessions, opcua.max_subscriptions, opcua.session_timeout_s) == (10, 20, 120.0)

    detector = config.detector
    assert (detector.method, detector.M, detector.S, detector.gamma, detector.K_max) == (
        "adaptive",
        5,
        100,
        0.25,
        5,
    )
    assert detector.calibration_s == 10.0
    assert detector.params == {}

    assert len(config.robots) == 1
    robot = config.robots[0]
    assert (robot.name, robot.source, robot.ip, robot.ams_net_id, robot.ams_port) == (
        "cdpr1",
        "ads",
        "127.0.0.1",
        "127.0.0.1.1.1",
        851,
    )
    assert robot.opcua_endpoint is None
    assert (robot.poll_interval_s, robot.write_interval_s) == (0.05, 0.1)

    assert config.runtime.log_level == "INFO"
    assert (config.metrics.enabled, config.metrics.host, config.metrics.port) == (
        True,
        "127.0.0.1",
        9851,
    )
    assert config.models.directory == tmp_path / "models"


def test_ams_net_id_defaults_from_ip_and_relative_paths_follow_the_file(tmp_path: Path) -> None:
    sub = tmp_path / "etc"
    sub.mkdir()
    config = load_config(
        write(
            sub,
            '[opcua]\ntrusted_dir = "certs/ok"\ncertificate = "/abs/c.der"\n'
            '[models]\ndirectory = "../var/models"\n'
            '[[robots]]\nname = "a"\nip = "10.0.0.7"\n'
            '[[robots]]\nname = "b"\nip = "10.0.0.8"\nams_net_id = "5.1.2.3.1.1"\n',
        )
    )
    assert [r.ams_net_id for r in config.robots] == ["10.0.0.7.1.1", "5.1.2.3.1.1"]
    assert config.opcua.trusted_dir == sub / "certs" / "ok"
    assert config.opcua.certificate == Path("/abs/c.der")
    assert config.models.directory == sub / ".." / "var" / "models"


def test_integers_are_accepted_for_seconds_and_fractions(tmp_path: Path) -> None:
    config = load_config(
        write(
            tmp_path,
            "[opcua]\nsession_timeout_s = 60\n[detector]\ncalibration_s = 20\n"
            "[[robots]]\npoll_interval_s = 1\nwrite_interval_s = 1\n",
        )
    )
    assert config.opcua.session_timeout_s == 60.0
    assert isinstance(config.detector.calibration_s, float)
    assert (config.robots[0].poll_interval_s, config.robots[0].write_interval_s) == (1.0, 1.0)


def test_config_is_frozen(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, ""))
    with pytest.raises(ValueError):
        config.robots[0].ams_port = 852  # type: ignore[misc]
    assert isinstance(config, GatewayConfig)


def test_detector_params_and_users_are_accepted(tmp_path: Path) -> None:
    config = load_config(
        write(
            tmp_path,
            "[detector]\ncalibration_s = 12\n[detector.params]\nreg_covar = 1e-3\n"
            'random_state = 7\nbic_search = "full"\n'
            f'[[opcua.users]]\nname = "op"\nrole = "operator"\npassword_hash = "{OPERATOR_HASH}"\n',
        )
    )
    assert config.detector.params == {"reg_covar": 1e-3, "random_state": 7, "bic_search": "full"}
    assert config.detector.calibration_s == 12.0
    assert config.opcua.users[0].role == "operator"
    assert OPERATOR_HASH not in repr(config.opcua.users[0])


# --------------------------------------------------------------------------- bad input


BAD_INPUTS = [
    pytest.param(
        "[opcua]\nendpoint_url = 'x'\n", "opcua.endpoint_url", "unknown key", id="unknown-key"
    ),
    pytest.param("[plc]\nip = '1.2.3.4'\n", "plc", "unknown key", id="unknown-section"),
    pytest.param(
        "[[robots]]\nams_port = '851'\n", "robots[0].ams_port", "valid integer", id="wrong-type"
    ),
    pytest.param("[[robots]]\nams_port = 70000\n", "robots[0].ams_port", "65535", id="port-range"),
    pytest.param(
        "[[robots]]\nname = 'a'\n[[robots]]\nname = 'b'\nip = '192.168.1.300'\n",
        "robots[1].ip",
        "not an IPv4 address",
        id="bad-ip",
    ),
    pytest.param(
        "[[robots]]\nams_net_id = '1.2.3.4.1'\n",
        "robots[0].ams_net_id",
        "not an AMS Net ID",
        id="bad-net-id",
    ),
    pytest.param(
        "[[robots]]\nname = 'cdpr1'\n[[robots]]\nname = 'cdpr1'\nip = '127.0.0.2'\n",
        "robots",
        "cdpr1 appear more than once",
        id="duplicate-robot",
    ),
    pytest.param("robots = []\n", "robots", "at least one", id="no-robot"),
    pytest.param("[[robots]]\nname = 'cell.1'\n", "robots[0].name", "pattern", id="dotted-name"),
    pytest.param(
        "[[robots]]\nsource = 'opcua'\n", "robots[0]", "needs opcua_endpoint", id="opcua-no-url"
    ),
    pytest.param("[[robots]]\nsource = 'modbus'\n", "robots[0].source", "'ads'", id="bad-source"),
    pytest.param(
        "[[robots]]\npoll_interval_s = 6.0\n", "robots[0].poll_interval_s", "2.5", id="slow-poll"
    ),
    pytest.param("[detector]\ngamma = 1.5\n", "detector.gamma", "gamma must be < 1",
                 id="gamma-range"),
    pytest.param("[detector]\nM = 101\n", "detector.M", "M must be <= 100", id="M-range"),
    # What `run` would die on later is refused here: every bound is finite.
    pytest.param("[detector.params]\nguard_s = 1e308\n", "detector.params",
                 "guard_s must be <= 3600", id="huge-time"),
    pytest.param("[detector.params]\nrandom_state = -1\n", "detector.params",
                 "random_state must be >= 0", id="negative-seed"),
    pytest.param("[detector.params]\nfast_S = 2.5\n", "detector.params",
                 "fast_S must be an integer", id="float-for-int-param"),
    pytest.param("[detector.params]\nbic_search = 'best'\n", "detector.params",
                 "bic_search must be one of", id="bad-choice-param"),
    pytest.param("[detector.params]\nreg_scale = 1e-3\n", "detector.params",
                 "unknown detector parameter 'reg_scale'", id="unknown-param"),
    pytest.param("[detector]\nM = true\n", "detector.M", "valid integer", id="bool-for-int"),
    pytest.param(
        "[detector]\ncalibration_s = true\n",
        "detector.calibration_s",
        "valid number",
        id="bool-float",
    ),
    pytest.param(
        "[detector]\nmethod = 'magic'\n", "detector.method", "'adaptive'", id="bad-method"
    ),
    pytest.param("[detector]\ngamma = nan\n", "detector.gamma", "finite", id="nan"),
    pytest.param(
        "[detector.params]\nS = 50\n",
        "detector.params",
        "belong(s) in [detector]",
        id="shadow-param",
    ),
    pytest.param(
        "[detector.params]\nweights = [1, 2]\n",
        "detector.params.weights",
        "",
        id="param-not-scalar",
    ),
    pytest.param(
        "[opcua]\nsecurity_policies = ['Basic128Rsa15']\n",
        "opcua.security_policies[0]",
        "'Basic256Sha256'",
        id="deprecated-policy",
    ),
    pytest.param(
        "[opcua]\nsecurity_policies = []\n", "opcua", "would offer no endpoint", id="no-endpoint"
    ),
    pytest.param(
        "[opcua]\nendpoint = 'http://x:80/'\n", "opcua.endpoint", "opc.tcp://", id="bad-endpoint"
    ),
    pytest.param(
        "[opcua]\nendpoint = 'opc.tcp://host/x'\n", "opcua.endpoint", "explicit port", id="no-port"
    ),
    pytest.param(
        "[[opcua.users]]\nname = 'op'\nrole = 'operator'\npassword_hash = 'secret'\n",
        "opcua.users[0].password_hash",
        "plain-text passwords are not accepted",
        id="plain-password",
    ),
    pytest.param(
        f"[[opcua.users]]\nname = 'op'\nrole = 'admin'\npassword_hash = '{OPERATOR_HASH}'\n",
        "opcua.users[0].role",
        "'viewer' or 'operator'",
        id="admin-role",
    ),
    pytest.param(
        f"[[opcua.users]]\nname = 'op'\nrole = 'viewer'\npassword_hash = '{OPERATOR_HASH}'\n"
        f"[[opcua.users]]\nname = 'op'\nrole = 'operator'\npassword_hash = '{OPERATOR_HASH}'\n",
        "opcua.users",
        "op appear more than once",
        id="duplicate-user",
    ),
    pytest.param("[metrics]\nhost = 'localhost'\n", "metrics.host", "IPv4", id="metrics-host"),
    pytest.param("[runtime]\nlog_level = 'LOUD'\n", "runtime.log_level", "'INFO'", id="log-level"),
]


@pytest.mark.parametrize(("text", "key", "reason"), BAD_INPUTS)
def test_bad_input_names_file_key_and_reason(
    tmp_path: Path, text: str, key: str, reason: str
) -> None:
    path = write(tmp_path, text, name="cell-7.toml")
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    error = caught.value
    message = str(error).splitlines()[0]
    assert error.file == path
    assert error.key == key
    assert message.startswith(f"{path}: {key}: ")
    assert reason in error.reason
    assert "cell-7.toml" in message


def test_toml_syntax_error_names_file_line_and_column(tmp_path: Path) -> None:
    path = write(tmp_path, '[opcua]\nendpoint = "opc.tcp://x:1/"\nallow_insecure_read = \n')
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    message = str(caught.value)
    assert str(path) in message
    assert "TOML syntax error" in message
    assert "line 3" in message and "column" in message


def test_every_problem_is_listed(tmp_path: Path) -> None:
    path = write(tmp_path, "[detector]\nM = 0\nS = 'x'\n")
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    lines = str(caught.value).splitlines()
    assert [line.split(": ")[1] for line in lines] == ["detector.M", "detector.S"]


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read the file") as caught:
        load_config(tmp_path / "nope.toml")
    assert caught.value.file == tmp_path / "nope.toml"


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, ValueError)


# --------------------------------------------------------------------------- shipped files


def test_demo_config_loads_with_the_documented_values() -> None:
    config = load_config(REPO / "config" / "demo.toml")
    assert config.opcua.endpoint == "opc.tcp://127.0.0.1:4840/cdpr-gateway"
    assert config.opcua.allow_insecure_read is True
    assert [(r.name, r.ip, r.ams_net_id, r.ams_port) for r in config.robots] == [
        ("cdpr1", "127.0.0.1", "127.0.0.1.1.1", 851)
    ]


def test_production_config_loads_secure_only() -> None:
    config = load_config(REPO / "config" / "gateway.toml")
    assert config.opcua.allow_insecure_read is False
    assert config.opcua.security_policies == ("Basic256Sha256", "Aes256_Sha256_RsaPss")
    assert config.opcua.trusted_dir == REPO / "config" / "pki" / "trusted"


# --------------------------------------------------------------------------- passwords


def test_password_hash_round_trip_and_salt() -> None:
    assert verify_password("correct horse", OPERATOR_HASH)
    assert not verify_password("correct horse ", OPERATOR_HASH)
    assert not verify_password("correct horse", "garbage")
    assert hash_password("correct horse") != OPERATOR_HASH  # salted
    with pytest.raises(ValueError):
        hash_password("")


def test_check_command_reports_the_shipped_and_a_broken_file(tmp_path: Path) -> None:
    import subprocess
    import sys

    ok = subprocess.run(
        [sys.executable, "-m", "gateway.config", "check", str(REPO / "config" / "demo.toml")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    broken = write(tmp_path, "[[robots]]\nams_port = 0\n")
    bad = subprocess.run(
        [sys.executable, "-m", "gateway.config", "check", str(broken)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 1
    assert f"{broken}: robots[0].ams_port: " in bad.stderr


def test_local_ams_net_id_is_optional_and_checked(tmp_path):
    from gateway.config import ConfigError, load_config

    good = tmp_path / "good.toml"
    good.write_text('[runtime]\nlocal_ams_net_id = "192.168.10.5.1.1"\n', encoding="utf-8")
    assert load_config(good).runtime.local_ams_net_id == "192.168.10.5.1.1"
    bad = tmp_path / "bad.toml"
    bad.write_text('[runtime]\nlocal_ams_net_id = "192.168.10.5"\n', encoding="utf-8")
    with pytest.raises(ConfigError) as caught:
        load_config(bad)
    assert "bad.toml" in str(caught.value) and "runtime.local_ams_net_id" in str(caught.value)


def test_hash_password_command_asks_twice_and_prints_a_hash_the_server_accepts() -> None:
    from click.testing import CliRunner

    from gateway.config import config_command

    # a mismatch asks again; then the line printed is a hash of the password given
    result = CliRunner().invoke(config_command, ["hash-password"],
                                input="s3cret-one\nother\ns3cret-one\ns3cret-one\n")
    assert result.exit_code == 0, result.output
    line = result.stdout.strip().splitlines()[-1]
    assert line.startswith("pbkdf2_sha256$")
    assert verify_password("s3cret-one", line) and not verify_password("other", line)
