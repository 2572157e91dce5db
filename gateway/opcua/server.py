"""The gateway's OPC-UA flag server: detector verdicts for HMIs and SCADA (docs/INTERFACES.md §4).

One asyncua server; the runtime runs it in a process of its own
(:mod:`gateway.opcua.process`), so no client can delay the PLC writes. For each robot it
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

Access control is in :mod:`gateway.opcua.security`, certificates in
:mod:`gateway.opcua.pki`. Errors: :class:`~gateway.errors.FlagServerError` (bad PKI or
user setup, cannot bind, unknown robot); ``on_recalibrate`` raises
:class:`~gateway.errors.RecalibrationRefused` to refuse a call.
"""

from __future__ import annotations

import datetime
import logging
import math
import os
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import TYPE_CHECKING, Any

from asyncua import Server, ua
from asyncua.common.callback import CallbackType
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

from gateway.config import OpcUaConfig
from gateway.errors import FlagServerError, RecalibrationRefused
from gateway.opcua import uatypes
from gateway.opcua.limits import advertise_operation_limits
from gateway.opcua.logins import LoginGuard
from gateway.opcua.pki import ensure_server_certificate, load_trust_store, refuse_every_certificate
from gateway.opcua.security import (
    CALLER,
    ConfigUserManager,
    LockedDownServer,
    RoleRuleset,
    user_attributes,
)
from gateway.status import RobotStatus

if TYPE_CHECKING:
    from gateway.runtime.metrics import GatewayMetrics

__all__ = ["NAMESPACE_URI", "VARIABLES", "FlagServer", "node_id_string"]

_logger = logging.getLogger("gateway.opcua_server")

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
#: Client certificates: in the trust store, not revoked, in date, URI matching the
#: client's description, key usage for signing/encryption, extended key usage clientAuth.
_VALIDATION = (
    CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_CLIENT
)


def node_id_string(robot_name: str, name: str = "") -> str:
    """The string part of a node id: ``CDPR.<robot>.Detector[.<name>]``."""
    base = f"CDPR.{robot_name}.Detector"
    return f"{base}.{name}" if name else base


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
    "accepted") or raises :class:`RecalibrationRefused` (BadInvalidState).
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
        self._server: LockedDownServer | None = None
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
            trust_store = await load_trust_store(config.trusted_dir)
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
        server = LockedDownServer(config, ConfigUserManager(config, trust_store, guard))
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
        server.set_security_policy(policies, permission_ruleset=RoleRuleset(  # type: ignore[arg-type]
            read_only=False, max_items=config.max_nodes_per_request))
        server.set_identity_tokens(tokens)
        if secure:
            ensure_server_certificate(config)
            await server.load_certificate(str(config.certificate))
            await server.load_private_key(str(config.private_key))
            # asyncua's validator skips the trust check without a store: refuse outright then.
            server.set_certificate_validator(
                CertificateValidator(_VALIDATION, trust_store)
                if trust_store is not None
                else refuse_every_certificate
            )

        await advertise_operation_limits(server, config.max_nodes_per_request)
        server.subscribe_server_callback(CallbackType.PostRead, user_attributes)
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
            # Reached only by operators on a secure channel (see RoleRuleset).
            user = CALLER.get()
            try:
                text = (self._on_recalibrate(robot, user) if self._on_recalibrate else None) \
                    or "accepted"
            except RecalibrationRefused as error:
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
