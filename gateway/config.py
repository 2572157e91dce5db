"""The gateway's configuration: one TOML file, validated once at start.

``load_config(path)`` reads the file, checks every key and value with
pydantic and returns a frozen :class:`GatewayConfig`. Anything wrong (a TOML
syntax error, an unknown key, a value of the wrong type or out of range, a
duplicate robot name) raises one exception, :class:`ConfigError`, whose
message names the file, the key as a dotted path (``robots[0].ams_port``)
and the reason. Omitted keys take the defaults documented in
``docs/CONFIG.md`` and on the fields below.

Relative paths in the file (certificates, trust store, model directory)
resolve against the folder that holds the config file, so a config and its
``pki/`` folder can be moved together.

OPC-UA user passwords are stored only as salted PBKDF2-SHA256 hashes,
made with :func:`gateway.opcua.passwords.hash_password`
(``cdpr-gateway config hash-password``). ``cdpr-gateway config check FILE``
(also ``python -m gateway.config check FILE``, which the systemd unit runs before
start) validates a file as ``run`` would.

Exceptions::

    GatewayError, ValueError
     └── ConfigError      (file, key, reason)
"""

from __future__ import annotations

import ipaddress
import logging
import math
import os
import re
import stat
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, get_args
from urllib.parse import urlparse

import click
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import ErrorDetails

from gateway.detector.params import DEFAULT_METHOD, METHODS, DetectorParams, check_value
from gateway.errors import GatewayError
from gateway.opcua.passwords import check_password_hash, hash_password

__all__ = [
    "ConfigError",
    "DetectorConfig",
    "GatewayConfig",
    "MetricsConfig",
    "ModelsConfig",
    "OpcUaConfig",
    "OpcUaUser",
    "RobotConfig",
    "RuntimeConfig",
    "SECURITY_POLICIES",
    "config_command",
    "exposed_secret",
    "load_config",
]

#: OPC-UA security policies the gateway may offer, always with SignAndEncrypt.
#: Basic128Rsa15 and Basic256 are deprecated by the OPC Foundation and refused.
SecurityPolicy = Literal["Basic256Sha256", "Aes256_Sha256_RsaPss", "Aes128_Sha256_RsaOaep"]
SECURITY_POLICIES: tuple[str, ...] = get_args(SecurityPolicy)

_logger = logging.getLogger(__name__)


class ConfigError(GatewayError, ValueError):
    """A config file that cannot be used: names the file, the key and the reason."""

    def __init__(self, file: Path | str, key: str, reason: str) -> None:
        self.file = Path(file)
        self.key = key
        self.reason = reason
        where = f"{self.file}: {key}" if key else f"{self.file}"
        super().__init__(f"{where}: {reason}")


# --------------------------------------------------------------------------- file modes


def exposed_secret(path: Path) -> str | None:
    """Why ``path`` (a private key, a config with password hashes) is exposed, or None.

    Exposed means: other users may read or write it, or its group may write it.
    Group read stays allowed, since the service reads root-owned files through its
    group (docs/DEPLOY.md).
    """
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        return None  # a missing file is reported by whoever needs it
    if mode & (stat.S_IRWXO | stat.S_IWGRP):
        return (
            f"mode {mode:04o} lets other users read or change it; "
            f"`chmod {mode & 0o740 & ~stat.S_IWGRP:o} {path}` (owner rw, group at most r)"
        )
    return None


# --------------------------------------------------------------------------- field helpers


def _resolve_path(value: Path, info: ValidationInfo) -> Path:
    """Relative paths are taken from the config file's folder (passed as validation context)."""
    base_dir = (info.context or {}).get("base_dir")
    path = value.expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    return path


def _check_ipv4(value: str) -> str:
    try:
        ipaddress.IPv4Address(value)
    except ValueError:
        raise ValueError(f"{value!r} is not an IPv4 address (four dotted numbers 0-255)") from None
    return value


def _check_ams_net_id(value: str) -> str:
    parts = value.split(".")
    if len(parts) != 6 or not all(
        p.isdigit() and int(p) <= 255 and str(int(p)) == p for p in parts
    ):
        raise ValueError(
            f"{value!r} is not an AMS Net ID (six dotted numbers 0-255, e.g. 5.12.34.56.1.1)"
        )
    return value


def _check_opc_tcp_url(value: str) -> str:
    url = urlparse(value)
    if url.scheme != "opc.tcp" or not url.hostname:
        raise ValueError(f"{value!r} is not an opc.tcp://HOST:PORT/PATH endpoint")
    try:
        port = url.port
    except ValueError:
        raise ValueError(f"{value!r} has an invalid port") from None
    if port is None:
        raise ValueError(f"{value!r} needs an explicit port (OPC-UA's usual one is 4840)")
    return value


def _check_finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number")
    return value


_DNS_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def _check_certificate_host(value: str) -> str:
    try:
        address = ipaddress.ip_address(value)
    except ValueError:
        if len(value) > 253 or not all(_DNS_LABEL.match(label) for label in value.split(".")):
            raise ValueError(
                f"{value!r} is neither an IP address nor a DNS name (labels of letters, "
                "digits and '-', dot-separated)"
            ) from None
        return value
    if address.is_unspecified:
        raise ValueError(f"{value!r} names no host (use the address clients connect to)")
    return value


IPv4 = Annotated[str, AfterValidator(_check_ipv4)]
CertificateHost = Annotated[str, AfterValidator(_check_certificate_host)]
AmsNetId = Annotated[str, AfterValidator(_check_ams_net_id)]
OpcTcpUrl = Annotated[str, AfterValidator(_check_opc_tcp_url)]


def _int_to_float(value: Any) -> Any:
    # `calibration_s = 10` is a TOML integer; strict mode would refuse it (bool stays refused).
    return float(value) if isinstance(value, int) and not isinstance(value, bool) else value


FiniteFloat = Annotated[float, BeforeValidator(_int_to_float), AfterValidator(_check_finite)]


def _check_param_value(value: Any) -> bool | int | float | str:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("must be a finite number")
    if not isinstance(value, bool | int | float | str):
        raise ValueError(f"must be a number, a boolean or a string, not {type(value).__name__}")
    return value


#: One value of ``[detector.params]``: a scalar (one error message, not one per union member).
ParamValue = Annotated[Any, AfterValidator(_check_param_value)]
#: Robot names become OPC-UA node ids (``CDPR.<robot>.Detector...``) and metric
#: labels, so no dots, spaces or quotes.
RobotName = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")]
Port = Annotated[int, Field(ge=1, le=65535)]


class _Section(BaseModel):
    # validate_default: default paths must be resolved against the file's folder too.
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, validate_default=True)


# --------------------------------------------------------------------------- sections


class OpcUaUser(_Section):
    """One OPC-UA login: ``viewer`` reads and subscribes; ``operator`` may also Recalibrate."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.@-]{1,64}$")]
    role: Literal["viewer", "operator"]
    password_hash: Annotated[str, AfterValidator(check_password_hash)]

    def __repr__(self) -> str:  # keep hashes out of logs
        return f"OpcUaUser(name={self.name!r}, role={self.role!r})"

    __str__ = __repr__


class OpcUaConfig(_Section):
    """``[opcua]``: the gateway's own OPC-UA flag server (docs/INTERFACES.md section 4)."""

    endpoint: OpcTcpUrl = "opc.tcp://0.0.0.0:4840/cdpr-gateway"
    #: Must appear in the server certificate's subjectAltName; clients check it.
    application_uri: Annotated[str, Field(pattern=r"^urn:\S+$")] = "urn:cdpr-gateway:server"
    #: true: also offer SecurityPolicy None with anonymous, read-only access (demo/tests only).
    allow_insecure_read: bool = False
    security_policies: tuple[SecurityPolicy, ...] = (
        "Basic256Sha256",
        "Aes256_Sha256_RsaPss",
    )
    certificate: Annotated[Path, AfterValidator(_resolve_path)] = Path("pki/server_cert.der")
    private_key: Annotated[Path, AfterValidator(_resolve_path)] = Path("pki/server_key.pem")
    trusted_dir: Annotated[Path, AfterValidator(_resolve_path)] = Path("pki/trusted")
    users: tuple[OpcUaUser, ...] = ()
    #: Host names and IP addresses clients reach the server by, written into the
    #: subjectAltName of a generated certificate (and required in an existing one).
    certificate_hosts: tuple[CertificateHost, ...] = ()
    max_sessions: Annotated[int, Field(ge=1, le=100)] = 10
    max_subscriptions: Annotated[int, Field(ge=1, le=1000)] = 20
    max_subscriptions_per_session: Annotated[int, Field(ge=1, le=100)] = 5
    max_monitored_items_per_session: Annotated[int, Field(ge=1, le=100_000)] = 1000
    #: Most nodes (or items) one request may carry: advertised as every OperationLimits
    #: MaxNodesPer... and MaxMonitoredItemsPerCall; a larger request gets BadTooManyOperations.
    max_nodes_per_request: Annotated[int, Field(ge=10, le=10_000)] = 1000
    #: Publishing (and so sampling) intervals below this are revised up to it.
    min_publishing_interval_ms: Annotated[FiniteFloat, Field(ge=10.0, le=10_000.0)] = 50.0
    session_timeout_s: Annotated[FiniteFloat, Field(ge=5.0, le=3600.0)] = 120.0
    #: Failed logins from one client address, or with one client certificate, before
    #: logins from it are refused for ``login_lockout_s``.
    login_failures_before_lockout: Annotated[int, Field(ge=1, le=100)] = 5
    login_lockout_s: Annotated[FiniteFloat, Field(ge=1.0, le=86_400.0)] = 300.0

    @field_validator("certificate", "private_key", "trusted_dir", mode="before")
    @classmethod
    def _path_from_string(cls, value: Any) -> Any:
        # TOML has no path type; strict mode would refuse the plain string.
        return Path(value) if isinstance(value, str) else value

    @field_validator("security_policies", mode="before")
    @classmethod
    def _policies_from_list(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value

    @field_validator("users", "certificate_hosts", mode="before")
    @classmethod
    def _tuple_from_list(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value

    @field_validator("security_policies")
    @classmethod
    def _unique_policies(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(value)) != len(value):
            raise ValueError("each security policy may be listed once")
        return value

    @field_validator("users")
    @classmethod
    def _unique_users(cls, value: tuple[OpcUaUser, ...]) -> tuple[OpcUaUser, ...]:
        names = [user.name for user in value]
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise ValueError(f"user name(s) {', '.join(duplicates)} appear more than once")
        return value

    @model_validator(mode="after")
    def _some_endpoint(self) -> OpcUaConfig:
        if not self.security_policies and not self.allow_insecure_read:
            raise ValueError(
                "security_policies is empty and allow_insecure_read is false: "
                "the server would offer no endpoint"
            )
        return self


class DetectorConfig(_Section):
    """``[detector]``: the method and its parameters (paper section 4; docs/INTERFACES.md
    section 5). Names, defaults and bounds are the detector's own
    (:class:`gateway.detector.DetectorParams`); this only says where they go in the file."""

    method: Literal[METHODS] = DEFAULT_METHOD  # type: ignore[valid-type]
    M: int = DetectorParams.M
    S: int = DetectorParams.S
    gamma: FiniteFloat = DetectorParams.gamma
    K_max: int = DetectorParams.K_max
    #: C of the paper, in seconds of anomaly-free data at a stop never seen before.
    calibration_s: FiniteFloat = DetectorParams.calibration_s
    #: The other parameters of the chosen method (``[detector.params]``), each checked
    #: here against the detector's table: name, type and bounds.
    params: dict[Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")], ParamValue] = {}

    @field_validator("M", "S", "gamma", "K_max", "calibration_s")
    @classmethod
    def _in_bounds(cls, value: Any, info: ValidationInfo) -> Any:
        assert info.field_name is not None  # set for a field validator
        check_value(info.field_name, value)
        return value

    @field_validator("params")
    @classmethod
    def _known_and_in_bounds(cls, value: dict[str, Any]) -> dict[str, Any]:
        shadowed = sorted(value.keys() & (cls.model_fields.keys() - {"params"}))
        if shadowed:
            raise ValueError(
                f"{', '.join(shadowed)} belong(s) in [detector] itself, not in [detector.params]"
            )
        for name, item in value.items():
            check_value(name, item)
        return value


class RobotConfig(_Section):
    """``[[robots]]``: one robot and the PLC link that feeds it."""

    name: RobotName = "cdpr1"
    source: Literal["ads", "opcua"] = "ads"
    ip: IPv4 = "127.0.0.1"
    #: Defaults to ``<ip>.1.1``, TwinCAT's usual choice.
    ams_net_id: AmsNetId | None = None
    ams_port: Port = 851
    #: The PLC's TF6100 OPC-UA server; needed when ``source = "opcua"``.
    opcua_endpoint: OpcTcpUrl | None = None
    #: How often the ring buffer is read; must stay well under its 512 samples (5.12 s).
    poll_interval_s: Annotated[FiniteFloat, Field(gt=0.0, le=2.5)] = 0.05
    #: How often ST_GatewayStatus is written; the PLC trips after a few missed heartbeats.
    write_interval_s: Annotated[FiniteFloat, Field(gt=0.0, le=1.0)] = 0.1

    @model_validator(mode="after")
    def _defaults_and_source(self) -> RobotConfig:
        if self.ams_net_id is None:
            object.__setattr__(self, "ams_net_id", f"{self.ip}.1.1")
        if self.source == "opcua" and self.opcua_endpoint is None:
            raise ValueError("source = 'opcua' needs opcua_endpoint (the PLC's OPC-UA server)")
        return self


class RuntimeConfig(_Section):
    """``[runtime]``: process-wide settings."""

    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    #: The gateway's own AMS Net ID, the one the PLC's route points back to
    #: (docs/DEPLOY.md). None: AdsLib's default (127.0.0.1.1.1), enough for a
    #: mock PLC on loopback. The environment variable CDPR_GATEWAY_AMS_NET_ID
    #: overrides it.
    local_ams_net_id: AmsNetId | None = None


class MetricsConfig(_Section):
    """``[metrics]``: the Prometheus endpoint."""

    enabled: bool = True
    host: IPv4 = "127.0.0.1"
    port: Port = 9851


class ModelsConfig(_Section):
    """``[models]``: where per-robot, per-stop detector models are persisted."""

    directory: Annotated[Path, AfterValidator(_resolve_path)] = Path("models")

    @field_validator("directory", mode="before")
    @classmethod
    def _path_from_string(cls, value: Any) -> Any:
        return Path(value) if isinstance(value, str) else value


class GatewayConfig(_Section):
    """The whole file: one field per TOML section."""

    opcua: OpcUaConfig = OpcUaConfig()
    detector: DetectorConfig = DetectorConfig()
    robots: tuple[RobotConfig, ...] = (RobotConfig(),)
    runtime: RuntimeConfig = RuntimeConfig()
    metrics: MetricsConfig = MetricsConfig()
    models: ModelsConfig = ModelsConfig()

    @model_validator(mode="before")
    @classmethod
    def _omitted_sections(cls, data: Any) -> Any:
        # An omitted section is validated as an empty table, so that its defaults
        # see the validation context (the config file's folder) like given keys do.
        if isinstance(data, dict):
            data = {
                section: {} for section in ("opcua", "detector", "runtime", "metrics", "models")
            } | data
            data.setdefault("robots", [{}])
        return data

    @field_validator("robots", mode="before")
    @classmethod
    def _robots_from_list(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value

    @field_validator("robots")
    @classmethod
    def _robots_unique(cls, value: tuple[RobotConfig, ...]) -> tuple[RobotConfig, ...]:
        if not value:
            raise ValueError("at least one [[robots]] entry is needed")
        names = [robot.name for robot in value]
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise ValueError(f"robot name(s) {', '.join(duplicates)} appear more than once")
        return value


# --------------------------------------------------------------------------- loading


def _dotted(loc: tuple[int | str, ...]) -> str:
    """pydantic's ``('robots', 0, 'ams_port')`` as ``robots[0].ams_port``."""
    key = ""
    for part in loc:
        if isinstance(part, int):
            key += f"[{part}]"
        elif not key:
            key = str(part)
        else:
            key += f".{part}"
    return key


def _reason(error: ErrorDetails) -> str:
    if error["type"] == "extra_forbidden":
        return "unknown key (see docs/CONFIG.md for the keys this section takes)"
    message = str(error["msg"])
    message = message.removeprefix("Value error, ")
    if error["type"] not in {"value_error", "assertion_error"} and "input" in error:
        message += f" (got {error['input']!r})"
    return message


def load_config(path: str | os.PathLike[str]) -> GatewayConfig:
    """Read and validate a gateway config file.

    Raises :class:`ConfigError` (naming the file, the dotted key and the reason)
    when the file is missing or unreadable, is not valid TOML, has an unknown
    key, or a value of the wrong type or out of range. With several problems,
    the message lists them all, one per line.
    """
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(file, "", f"cannot read the file ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(file, "", f"not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        # Python 3.11 folds "(at line L, column C)" into the message; 3.14 adds attributes.
        raise ConfigError(file, "", f"TOML syntax error: {exc}") from exc
    try:
        config = GatewayConfig.model_validate(data, context={"base_dir": file.resolve().parent})
    except ValidationError as exc:
        errors = exc.errors()
        first = errors[0]
        error = ConfigError(file, _dotted(first["loc"]), _reason(first))
        if len(errors) > 1:
            more = "\n".join(f"{file}: {_dotted(e['loc'])}: {_reason(e)}" for e in errors[1:])
            error.args = (f"{error.args[0]}\n{more}",)
        raise error from None
    # Warned, not refused: the hashes are salted PBKDF2 (a leak costs an attacker an
    # offline search per user), and test and demo files are made with the umask's mode.
    exposed = exposed_secret(file) if config.opcua.users else None
    if exposed:
        _logger.warning("%s: holds OPC-UA password hashes and %s", file, exposed)
    return config


@click.group("config", context_settings={"help_option_names": ["-h", "--help"]})
def config_command() -> None:
    """Check a gateway config file, or make an OPC-UA password hash for one."""


@config_command.command("check")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
def check_command(file: Path) -> None:
    """Validate FILE as `run` would load it; exit 1 with one line naming the key if not."""
    try:
        load_config(file)
    except ConfigError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{file}: ok")


@config_command.command("hash-password")
def hash_password_command() -> None:
    """Ask for a password twice and print its hash line for [[opcua.users]] password_hash."""
    password = click.prompt("password", hide_input=True, confirmation_prompt="again",
                            err=True)
    try:
        click.echo(hash_password(password))
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None


if __name__ == "__main__":
    config_command(prog_name="python -m gateway.config")
