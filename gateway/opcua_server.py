"""The gateway's OPC-UA flag server: detector verdicts for HMIs and SCADA (docs/INTERFACES.md §4).

One asyncua server; the runtime runs it in a process of its own
(:mod:`gateway.opcua_process`), so no client can delay the PLC writes. For each robot it
holds ``Objects/CDPR/<robot>/Detector/`` with the variables of
:data:`VARIABLES` and a ``Recalibrate`` method, under namespace
``urn:cdpr-gateway`` with string node ids ``CDPR.<robot>.Detector.<Name>``.
The runtime pushes a :class:`~gateway.status.RobotStatus` with
:meth:`FlagServer.publish`; clients only ever read.

Security (asyncua's own defaults are open, so each is set explicitly):

- endpoints: the configured policies (Basic256Sha256, Aes256_Sha256_RsaPss)
  with SignAndEncrypt only; SecurityPolicy None only when
  ``allow_insecure_read`` is set, and on that channel nobody may do more
  than read, browse and subscribe, whatever user they log in as;
- the server certificate and key are created on first start if both are
  missing (RSA 2048, self-signed, application URI in the subjectAltName)
  and reused afterwards;
- a client certificate must be in the trust store (``trusted_dir``) both
  to open a session and to log in with a user name;
- users come from the config with salted password hashes, checked in a
  worker thread; failed logins back off and lock out per client address and
  certificate (:mod:`gateway.opcua.logins`); ``viewer`` may read,
  ``operator`` may also call Recalibrate; anonymous is refused unless
  ``allow_insecure_read``; no user ever gets asyncua's Admin role;
- nobody may write (Write service refused, AccessLevel CurrentRead), and
  UserAccessLevel, UserWriteMask and UserExecutable as read by a client say
  what that client's session may do;
- a client asking for a policy or mode not offered gets an ERR at once;
- TCP connections, sessions, subscriptions and monitored items per session,
  items per request, publishing intervals and session timeouts are bounded
  (:mod:`gateway.opcua.limits`).

Exceptions::

    RuntimeError
     └── FlagServerError   (bad PKI or user setup, cannot bind, unknown robot)
"""

from __future__ import annotations

import asyncio
import contextvars
import datetime
import hashlib
import ipaddress
import logging
import math
import os
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any
from urllib.parse import urlparse

from asyncua import Server, ua
from asyncua.common.callback import CallbackType, ServerItemCallback
from asyncua.common.utils import ServiceError
from asyncua.crypto import cert_gen, uacrypto
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.crypto.security_policies import SecurityPolicyNone
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID

from gateway.config import OpcUaConfig, exposed_secret, hash_password, verify_password
from gateway.opcua import uatypes
from gateway.opcua.limits import (
    LOGIN_ATTEMPT,
    GuardedBinaryServer,
    GuardedInternalServer,
    advertise_operation_limits,
    operation_count,
)
from gateway.opcua.logins import LoginGuard, LoginKey
from gateway.status import RobotStatus

if TYPE_CHECKING:
    from gateway.runtime.metrics import GatewayMetrics

__all__ = ["NAMESPACE_URI", "VARIABLES", "FlagServer", "FlagServerError", "RecalibrateRefused",
           "node_id_string"]

_logger = logging.getLogger(__name__)

NAMESPACE_URI = "urn:cdpr-gateway"

#: Browse name -> (RobotStatus field, variant type, array length or None).
VARIABLES: dict[str, tuple[str, ua.VariantType, int | None]] = {
    "Anomaly": ("anomaly", ua.VariantType.Boolean, None),
    "SafeToProceed": ("safe_to_proceed", ua.VariantType.Boolean, None),
    # PLC REAL: a Python float would become a Double variant.
    "RelativeDistance": ("relative_distance", ua.VariantType.Float, None),
    "State": ("state", ua.VariantType.String, None),
    "ModelUpdates": ("model_updates", ua.VariantType.UInt32, None),
    "Heartbeat": ("heartbeat", ua.VariantType.UInt32, None),
    "SamplesProcessed": ("samples_processed", ua.VariantType.UInt64, None),
    "SamplesLost": ("samples_lost", ua.VariantType.UInt64, None),
    "StopId": ("stop_id", ua.VariantType.UInt16, None),
    "MotorContribution": ("motor_contribution", ua.VariantType.Float, 4),
}

_POLICY_TYPES = {
    "Basic256Sha256": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    "Aes256_Sha256_RsaPss": ua.SecurityPolicyType.Aes256Sha256RsaPss_SignAndEncrypt,
    "Aes128_Sha256_RsaOaep": ua.SecurityPolicyType.Aes128Sha256RsaOaep_SignAndEncrypt,
}

#: A connection that has not activated a session by then is closed (asyncua: 30 s).
_ACTIVATION_GRACE_S = 10.0
_CERT_VALID_DAYS = 5 * 365
#: Client certificates: in the trust store, not revoked, in date, URI matching the
#: client's description, key usage for signing/encryption, extended key usage clientAuth.
_VALIDATION = (
    CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_CLIENT
)


class FlagServerError(RuntimeError):
    """The flag server cannot start or was asked something impossible; the message says why."""


def node_id_string(robot_name: str, name: str = "") -> str:
    """The string part of a node id: ``CDPR.<robot>.Detector[.<name>]``."""
    base = f"CDPR.{robot_name}.Detector"
    return f"{base}.{name}" if name else base


# --------------------------------------------------------------------------- access control


def _request_ids(*object_ids: int) -> frozenset[ua.NodeId]:
    return frozenset(uatypes.node_id(i) for i in object_ids)


_WRITE_AND_CALL = _request_ids(
    ua.ObjectIds.WriteRequest_Encoding_DefaultBinary,
    ua.ObjectIds.CallRequest_Encoding_DefaultBinary,
    ua.ObjectIds.HistoryReadRequest_Encoding_DefaultBinary,
)
#: Session handling, read, browse and subscribe; asyncua's "user" set minus writes and calls.
_VIEWER_REQUESTS = frozenset(uatypes.node_id(i) for i in USER_TYPES) - _WRITE_AND_CALL
_CALL_REQUEST = _request_ids(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)
_OPERATOR_REQUESTS = _VIEWER_REQUESTS | _CALL_REQUEST


#: The user of the session whose Call request is being served (set when its rights
#: are checked, read by the Recalibrate handler: the same request's task and context).
_CALLER: contextvars.ContextVar[str] = contextvars.ContextVar("opcua_caller", default="unknown")


class RecalibrateRefused(Exception):
    """Raised by ``on_recalibrate`` when the recalibration cannot be done at all; the
    call then returns BadInvalidState with the message as its Result."""


@dataclass
class _GatewayUser(User):
    """asyncua's User plus our role; asyncua's own role stays User (never Admin)."""

    gateway_role: str = "viewer"
    #: Logged in on a SignAndEncrypt channel (a None channel never allows more than reading).
    secure_channel: bool = False

    @property
    def may_call(self) -> bool:
        return self.gateway_role == "operator" and self.secure_channel


class _RoleRuleset(PermissionRuleset):
    """Which services each gateway role may use, and how many items one request may carry.

    Write and node management are in no role's set. A request with more items than
    ``max_items`` gets BadTooManyOperations before asyncua decodes them.
    """

    def __init__(self, *, read_only: bool, max_items: int) -> None:
        self._read_only = read_only
        self._max_items = max_items

    def check_validity(self, user: User, action_type_id: ua.NodeId, body: Any) -> bool:
        role = getattr(user, "gateway_role", None)
        if role == "operator" and not self._read_only:
            allowed = action_type_id in _OPERATOR_REQUESTS
            if action_type_id in _CALL_REQUEST:
                _CALLER.set(getattr(user, "name", None) or "anonymous")
        elif role in ("viewer", "operator"):
            allowed = action_type_id in _VIEWER_REQUESTS
        else:
            return False  # not (yet) logged in through our user manager
        if allowed:
            count = operation_count(action_type_id, body)
            if count is not None and count > self._max_items:
                _logger.warning("OPC-UA: request of %r with %d items refused: more than %d",
                                getattr(user, "name", None), count, self._max_items)
                raise ServiceError(ua.StatusCodes.BadTooManyOperations)
        return allowed


def _user_attributes(event: ServerItemCallback, _service: Any) -> None:
    """PostRead: UserAccessLevel, UserWriteMask and UserExecutable as this session has them.

    asyncua returns the stored attributes (a method's UserExecutable is true for
    everyone); nobody may write, and only operators on a secure channel may call.
    """
    if not event.is_external:
        return
    may_call = bool(getattr(event.user, "may_call", False))
    results = event.response_params
    for index, item in enumerate(event.request_params.NodesToRead):
        result = results[index]
        if not result.StatusCode.is_good() or result.Value is None:
            continue
        if item.AttributeId == ua.AttributeIds.UserExecutable and not may_call:
            revised = ua.Variant(False, ua.VariantType.Boolean)
        elif item.AttributeId == ua.AttributeIds.UserAccessLevel:
            revised = ua.Variant(int(result.Value.Value or 0) & _READ_ONLY_ACCESS,
                                 ua.VariantType.Byte)
        elif item.AttributeId == ua.AttributeIds.UserWriteMask:
            revised = ua.Variant(0, ua.VariantType.UInt32)
        else:
            continue
        results[index] = ua.DataValue(revised, SourceTimestamp=result.SourceTimestamp,
                                      ServerTimestamp=result.ServerTimestamp)


#: The UserAccessLevel bits a client may keep: reading the current value (no history
#: reads: HistoryRead is refused too).
_READ_ONLY_ACCESS = ua.AccessLevel.CurrentRead.mask


def _thumbprint(certificate: bytes) -> str:
    return hashlib.sha256(certificate).hexdigest()


class _ConfigUserManager:
    """Checks logins against the config's users; see the module docstring for the rules.

    :meth:`login` (async, called by the connection before asyncua handles
    ActivateSession) makes the decision, hashing in a worker thread;
    :meth:`get_user` (asyncua's synchronous hook) hands it over.
    """

    def __init__(self, config: OpcUaConfig, trust_store: TrustStore | None,
                 guard: LoginGuard) -> None:
        self._users = {user.name: user for user in config.users}
        # Checked for unknown names too, so a login takes as long either way.
        self._dummy_hash = hash_password(os.urandom(16).hex())
        self._anonymous_ok = config.allow_insecure_read
        self._trust_store = trust_store
        self._guard = guard

    async def login(self, address: str, username: str, password: str,
                    certificate: bytes | None, secure_channel: bool) -> _GatewayUser | None:
        # Trust is checked before the (costly) password hash, so untrusted peers cost nothing.
        if not certificate or self._trust_store is None:
            _logger.warning("OPC-UA: login of %r refused: needs a secure channel", username)
            return None
        if not self._trust_store.validate(x509.load_der_x509_certificate(certificate)):
            _logger.warning("OPC-UA: login of %r refused: client certificate not trusted", username)
            return None
        keys: list[LoginKey] = [("address", address), ("certificate", _thumbprint(certificate))]
        held_off = self._guard.refusal(keys)
        if held_off is not None:
            _logger.debug("OPC-UA: login of %r refused unchecked: %s", username, held_off)
            return None
        user = self._users.get(username)
        matches = await asyncio.get_running_loop().run_in_executor(
            None, verify_password, password or "",
            user.password_hash if user else self._dummy_hash)
        if user is None or not matches:
            _logger.warning("OPC-UA: login of %r from %s refused: unknown user or wrong "
                            "password", username, address)
            self._guard.failed(keys, username)
            return None
        self._guard.succeeded(keys)
        _logger.info("OPC-UA: %r logged in as %s", username, user.role)
        return _GatewayUser(role=UserRole.User, name=username, gateway_role=user.role,
                            secure_channel=secure_channel)

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: bytes | None = None,
    ) -> User | None:
        if username is None:
            if self._anonymous_ok:
                return _GatewayUser(
                    role=UserRole.Anonymous, name="anonymous", gateway_role="viewer"
                )
            _logger.warning("OPC-UA: anonymous login refused")
            return None
        attempt = LOGIN_ATTEMPT.get()
        if attempt is None or (attempt.username, attempt.password) != (username, password):
            return None  # not judged by login(): refuse (fail safe)
        return attempt.user


class _LockedDownServer(Server):
    """asyncua Server with the guarded transport; its None endpoint is read-only for all."""

    def __init__(self, config: OpcUaConfig, user_manager: _ConfigUserManager) -> None:
        super().__init__(iserver=GuardedInternalServer(config, user_manager))
        self._max_items = config.max_nodes_per_request
        self._user_manager = user_manager

    async def _setup_server_nodes(self) -> None:
        # asyncua gives all endpoints one permission ruleset; the None channel is
        # unauthenticated, so it gets the read-only one whatever the user.
        await super()._setup_server_nodes()
        for factory in self._policies:
            if factory.cls is SecurityPolicyNone:
                factory.permission_ruleset = _RoleRuleset(read_only=True,
                                                          max_items=self._max_items)

    async def start(self) -> None:
        # asyncua's Server.start with GuardedBinaryServer in place of BinaryServer.
        if self.iserver.certificate is not None:
            uacrypto.check_certificate(self.iserver.certificate, self._application_uri,
                                       socket.gethostname())
        await self._setup_server_nodes()
        await self.iserver.start()
        try:
            host, port = self._get_bind_socket_info()
            self.bserver = GuardedBinaryServer(self.iserver, host, port, self.limits,
                                               login=self._user_manager.login)
            self.bserver.set_policies(self._policies)
            await self.bserver.start()
        except Exception:
            await self.iserver.stop()
            raise


# --------------------------------------------------------------------------- PKI


def _endpoint_host(endpoint: str) -> str:
    return urlparse(endpoint).hostname or "localhost"


def _is_address(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _ensure_server_certificate(config: OpcUaConfig) -> None:
    """Create the key and self-signed certificate if both are missing; check them otherwise."""
    cert_path, key_path = config.certificate, config.private_key
    if not cert_path.exists() and not key_path.exists():
        _create_server_certificate(config)
        return
    for path, key in ((cert_path, "opcua.certificate"), (key_path, "opcua.private_key")):
        if not path.is_file():
            raise FlagServerError(
                f"{key} = {path} is missing while its partner exists; restore it, or delete both "
                "to have a new certificate made (clients must then trust the new one)"
            )
    # Refused, not warned: whoever can read the key can pose as the gateway to every HMI.
    exposed = exposed_secret(key_path)
    if exposed:
        raise FlagServerError(f"opcua.private_key {key_path}: {exposed}")
    try:
        cert = x509.load_der_x509_certificate(cert_path.read_bytes())
        private_key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise FlagServerError(
            f"cannot load the server certificate or key ({cert_path}, {key_path}): {exc}"
        ) from exc
    if cert.public_key().public_numbers() != private_key.public_key().public_numbers():  # type: ignore[union-attr]
        raise FlagServerError(
            f"opcua.private_key {key_path} does not belong to opcua.certificate {cert_path}"
        )
    if cert.not_valid_after_utc < datetime.datetime.now(datetime.UTC):
        raise FlagServerError(
            f"opcua.certificate {cert_path} expired on {cert.not_valid_after_utc:%Y-%m-%d}"
        )
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        san = x509.SubjectAlternativeName([])
    if config.application_uri not in san.get_values_for_type(x509.UniformResourceIdentifier):
        raise FlagServerError(
            f"opcua.certificate {cert_path} is not made for "
            f"opcua.application_uri {config.application_uri!r}"
        )
    missing = [host for host in config.certificate_hosts if _host_name(host) not in san]
    if missing:
        raise FlagServerError(
            f"opcua.certificate {cert_path} does not name {', '.join(missing)} of "
            "opcua.certificate_hosts in its subjectAltName; delete it and opcua.private_key to "
            "have a new pair made (clients must then trust the new certificate)"
        )


def _host_name(host: str) -> x509.GeneralName:
    """A subjectAltName entry for a host: IPAddress for an address, DNSName otherwise."""
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _create_server_certificate(config: OpcUaConfig) -> None:
    alt_names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(config.application_uri)]
    endpoint_host = _endpoint_host(config.endpoint)
    hosts = [socket.gethostname(), *config.certificate_hosts]
    if not (_is_address(endpoint_host) and ipaddress.ip_address(endpoint_host).is_unspecified):
        hosts.append(endpoint_host)  # 0.0.0.0 names no host
    for host in hosts:
        name = _host_name(host)
        if name not in alt_names:
            alt_names.append(name)
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key,
        "cdpr-gateway",
        {"organizationName": "cdpr-gateway"},
        alt_names,
        extended=[ExtendedKeyUsageOID.SERVER_AUTH],
        days=_CERT_VALID_DAYS,
    )
    config.private_key.parent.mkdir(parents=True, exist_ok=True)
    config.certificate.parent.mkdir(parents=True, exist_ok=True)
    # The key is written owner-only from the first byte.
    fd = os.open(config.private_key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as key_file:
        key_file.write(cert_gen.dump_private_key_as_pem(key))
    config.certificate.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    _logger.info(
        "OPC-UA: created server certificate %s for %s", config.certificate, config.application_uri
    )


async def _load_trust_store(trusted_dir: Path) -> TrustStore | None:
    """The client certificates in ``trusted_dir``, or None when it holds none."""
    if not trusted_dir.is_dir() or not any(
        p.suffix.lower() in (".der", ".pem") for p in trusted_dir.iterdir()
    ):
        return None
    store = TrustStore([trusted_dir], [])
    try:
        await store.load()
    except ValueError as exc:
        raise FlagServerError(
            f"opcua.trusted_dir {trusted_dir}: unreadable certificate ({exc})"
        ) from exc
    return store


async def _refuse_every_certificate(cert: x509.Certificate, app: ua.ApplicationDescription) -> None:
    raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)


# --------------------------------------------------------------------------- server

_RECALIBRATE_RESULT = ua.Argument(
    Name="Result", DataType=uatypes.node_id(ua.ObjectIds.String), ValueRank=-1,
    Description=ua.LocalizedText("accepted: ..., deferred: ... (Good) or refused: ... (Bad)"))


def _same(a: Any, b: Any) -> bool:
    """Equal as published; NaN equals NaN (an unevaluated distance stays unevaluated)."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


class FlagServer:
    """The OPC-UA flag server for a set of robots.

    ``on_recalibrate(robot_name, user)`` is called (in the event loop, so keep
    it short: set a flag, queue a request) when an operator calls a robot's
    Recalibrate method; ``user`` is the session's user name. It returns the
    text of the call's Result ("accepted: ...", "deferred: ..."; None gives
    "accepted") or raises :class:`RecalibrateRefused` (BadInvalidState).
    ``metrics`` (optional) counts login failures and lock-outs
    (``cdpr_opcua_login_failures_total``, ``cdpr_opcua_login_lockouts_total``).
    Use as ``async with FlagServer(...) as server:`` or call :meth:`start` and :meth:`stop`.
    """

    def __init__(
        self,
        config: OpcUaConfig,
        robot_names: Sequence[str],
        on_recalibrate: Callable[[str, str], str | None] | None = None,
        *,
        metrics: GatewayMetrics | None = None,
    ) -> None:
        if len(set(robot_names)) != len(robot_names) or not robot_names:
            raise FlagServerError(
                f"robot names must be distinct and at least one: {list(robot_names)}"
            )
        self.config = config
        self.robot_names = tuple(robot_names)
        self._on_recalibrate = on_recalibrate
        self._metrics = metrics
        self._server: _LockedDownServer | None = None
        self._namespace_index = 0
        # robot -> [(node id, RobotStatus field, variant type)], built at start.
        self._writes: dict[str, list[tuple[ua.NodeId, str, ua.VariantType]]] = {}
        self._published: dict[str, RobotStatus] = {}

    @property
    def namespace_index(self) -> int:
        """Index of ``urn:cdpr-gateway`` in the server's namespace array (valid after start)."""
        return self._namespace_index

    @property
    def endpoint(self) -> str:
        return self.config.endpoint

    async def __aenter__(self) -> FlagServer:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.stop()

    async def start(self) -> None:
        """Build the address space, apply the security settings and listen.

        Raises :class:`FlagServerError` when the secure setup is incomplete
        (empty trust store or no users without ``allow_insecure_read``, a
        broken certificate/key pair) or the endpoint cannot be bound.
        """
        if self._server is not None:
            raise FlagServerError("the flag server is already running")
        config = self.config
        secure = bool(config.security_policies)
        trust_store: TrustStore | None = None
        if secure:
            trust_store = await _load_trust_store(config.trusted_dir)
            if trust_store is None:
                message = (
                    f"opcua.trusted_dir {config.trusted_dir} holds no client certificate "
                    "(.der/.pem): "
                    "no client could use the secure endpoints; copy each client's certificate there"
                )
                if not config.allow_insecure_read:
                    raise FlagServerError(message)
                _logger.warning("OPC-UA: %s", message)
            if not config.users and not config.allow_insecure_read:
                raise FlagServerError(
                    "opcua.users is empty: nobody could log in to the secure endpoints"
                )
            if os.access(config.trusted_dir, os.W_OK):
                _logger.warning(
                    "OPC-UA: opcua.trusted_dir %s is writable by this process: it could trust "
                    "any client it likes; make it root-owned and read-only to the service "
                    "(docs/DEPLOY.md)", config.trusted_dir)

        guard = LoginGuard(config.login_failures_before_lockout, config.login_lockout_s,
                           on_lockout=self._count_lockout,
                           on_failure=self._count_failure)
        server = _LockedDownServer(config, _ConfigUserManager(config, trust_store, guard))
        await server.init()
        server.set_endpoint(config.endpoint)
        server.set_server_name("cdpr-gateway")
        server.product_uri = NAMESPACE_URI
        server.application_type = ua.ApplicationType.Server
        await server.set_application_uri(config.application_uri)
        server.allow_remote_admin(False)
        self._bound_limits(server)

        policies = [_POLICY_TYPES[name] for name in config.security_policies]
        tokens: list[type] = [ua.UserNameIdentityToken] if secure else []
        if config.allow_insecure_read:
            policies.append(ua.SecurityPolicyType.NoSecurity)
            tokens.append(ua.AnonymousIdentityToken)
        # asyncua annotates permission_ruleset as its SimpleRoleRuleset; it takes any
        # PermissionRuleset (the base class it calls)
        server.set_security_policy(policies, permission_ruleset=_RoleRuleset(  # type: ignore[arg-type]
            read_only=False, max_items=config.max_nodes_per_request))
        server.set_identity_tokens(tokens)
        if secure:
            _ensure_server_certificate(config)
            await server.load_certificate(str(config.certificate))
            await server.load_private_key(str(config.private_key))
            # asyncua's validator skips the trust check without a store: refuse outright then.
            server.set_certificate_validator(
                CertificateValidator(_VALIDATION, trust_store)
                if trust_store is not None
                else _refuse_every_certificate
            )

        await advertise_operation_limits(server, config.max_nodes_per_request)
        server.subscribe_server_callback(CallbackType.PostRead, _user_attributes)
        self._namespace_index = await server.register_namespace(NAMESPACE_URI)
        await self._build_address_space(server)
        try:
            await server.start()
        except OSError as exc:
            raise FlagServerError(
                f"opcua.endpoint {config.endpoint}: cannot listen ({exc.strerror or exc})"
            ) from exc
        self._server = server
        for robot in self.robot_names:
            await self.publish(robot, RobotStatus())
        _logger.info(
            "OPC-UA flag server on %s (policies: %s%s)",
            config.endpoint,
            ", ".join(config.security_policies) or "-",
            ", None read-only" if config.allow_insecure_read else "",
        )

    def _count_lockout(self, key: str) -> None:
        if self._metrics is not None:
            self._metrics.opcua_login_lockouts.labels(key).inc()

    def _count_failure(self) -> None:
        if self._metrics is not None:
            self._metrics.opcua_login_failures.inc()

    def _bound_limits(self, server: Server) -> None:
        iserver = server.iserver
        # One session per TCP connection is how clients work; the connection cap is per server
        # (asyncua's own session counter is process-wide, so it is left alone).
        iserver.max_connections = self.config.max_sessions
        iserver.max_subscriptions = self.config.max_subscriptions
        iserver.max_session_timeout_ms = self.config.session_timeout_s * 1000.0
        iserver.max_pending_activation_seconds = _ACTIVATION_GRACE_S

    async def _build_address_space(self, server: Server) -> None:
        idx = self._namespace_index
        root = await server.nodes.objects.add_folder(
            uatypes.node_id("CDPR", idx), ua.QualifiedName("CDPR", idx)
        )
        for robot in self.robot_names:
            robot_node = await root.add_object(
                uatypes.node_id(f"CDPR.{robot}", idx), ua.QualifiedName(robot, idx)
            )
            detector = await robot_node.add_object(
                uatypes.node_id(node_id_string(robot), idx), ua.QualifiedName("Detector", idx)
            )
            writes = []
            initial = RobotStatus()
            for name, (field, vtype, length) in VARIABLES.items():
                node_id = uatypes.node_id(node_id_string(robot, name), idx)
                await detector.add_variable(
                    node_id, ua.QualifiedName(name, idx), self._value(initial, field), vtype
                )
                if length is not None:  # declare the fixed array shape for clients
                    for attr, variant in (
                        (ua.AttributeIds.ValueRank, ua.Variant(1, ua.VariantType.Int32)),
                        (
                            ua.AttributeIds.ArrayDimensions,
                            ua.Variant([length], ua.VariantType.UInt32),
                        ),
                    ):
                        await server.write_attribute_value(node_id, ua.DataValue(variant), attr)
                writes.append((node_id, field, vtype))
            self._writes[robot] = writes
            await detector.add_method(
                uatypes.node_id(node_id_string(robot, "Recalibrate"), idx),
                ua.QualifiedName("Recalibrate", idx),
                self._recalibrate_handler(robot),
                [],
                [_RECALIBRATE_RESULT],
            )

    def _recalibrate_handler(self, robot: str) -> Callable[..., Any]:
        async def recalibrate(parent: ua.NodeId) -> list[ua.Variant] | ua.CallMethodResult:
            # Reached only by operators on a secure channel (see _RoleRuleset).
            user = _CALLER.get()
            try:
                text = (self._on_recalibrate(robot, user) if self._on_recalibrate else None) \
                    or "accepted"
            except RecalibrateRefused as error:
                _logger.warning("OPC-UA: Recalibrate of %s by user %s refused: %s", robot, user,
                                error)
                return ua.CallMethodResult(
                    StatusCode=uatypes.status_code(ua.StatusCodes.BadInvalidState),
                    OutputArguments=[ua.Variant(f"refused: {error}", ua.VariantType.String)])
            _logger.warning("OPC-UA: Recalibrate of %s by user %s: %s", robot, user, text)
            return [ua.Variant(text, ua.VariantType.String)]

        return recalibrate

    @staticmethod
    def _value(status: RobotStatus, field: str) -> Any:
        value = getattr(status, field)
        if field == "state":
            return value.name
        if field == "motor_contribution":
            return list(value)
        return value

    async def publish(self, robot_name: str, status: RobotStatus) -> None:
        """Write one robot's variables from ``status`` (typed variants, one timestamp).

        Only the variables whose value changed since the last publish are
        written, so each variable's SourceTimestamp says when it last changed
        and subscribers get no empty notifications; ``Heartbeat`` changes on
        every PLC write and is the liveness signal. Writes go straight into
        the address space (no client round trip). Raises
        :class:`FlagServerError` for an unknown robot or when the server is
        not running.
        """
        if self._server is None:
            raise FlagServerError("publish before start (or after stop)")
        writes = self._writes.get(robot_name)
        if writes is None:
            raise FlagServerError(
                f"unknown robot {robot_name!r}; known: {', '.join(self.robot_names)}"
            )
        previous = self._published.get(robot_name)
        now = datetime.datetime.now(datetime.UTC)
        aspace = self._server.iserver.aspace
        for node_id, field, vtype in writes:
            value = self._value(status, field)
            if previous is not None and _same(value, self._value(previous, field)):
                continue
            # asyncua annotates the time stamps with its wire type ua.DateTime; it takes a datetime
            data = ua.DataValue(ua.Variant(value, vtype),
                                SourceTimestamp=now, ServerTimestamp=now)  # type: ignore[arg-type]
            result = await aspace.write_attribute_value(node_id, ua.AttributeIds.Value, data)
            if not result.is_good():  # a type slip here is a bug, not a runtime condition
                raise FlagServerError(f"publishing {node_id.to_string()} failed: {result.name}")
        self._published[robot_name] = status

    async def stop(self) -> None:
        """Close every session and stop listening. Safe to call twice."""
        server, self._server = self._server, None
        self._published.clear()
        if server is not None:
            await server.stop()
