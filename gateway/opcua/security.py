"""Who may do what on the gateway's OPC-UA server (the rules are in :mod:`gateway.opcua.server`).

- :class:`ConfigUserManager` checks logins against the config's users (trust first,
  then the password hash in a worker thread, with the back-off of
  :mod:`gateway.opcua.logins`); no user ever gets asyncua's Admin role;
- :class:`RoleRuleset` says which services each role may use (viewer: read, browse,
  subscribe; operator on a secure channel: also Call) and bounds the items per request;
- :func:`user_attributes` makes UserAccessLevel, UserWriteMask and UserExecutable say
  what the reading session may do;
- :class:`LockedDownServer` is asyncua's Server with the guarded transport of
  :mod:`gateway.opcua.limits`, whose None endpoint is read-only for everyone.
"""

from __future__ import annotations

import asyncio
import contextvars
import hashlib
import logging
import os
import socket
from dataclasses import dataclass
from typing import Any

from asyncua import Server, ua
from asyncua.common.callback import ServerItemCallback
from asyncua.common.utils import ServiceError
from asyncua.crypto import uacrypto
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.crypto.security_policies import SecurityPolicyNone
from asyncua.crypto.truststore import TrustStore
from cryptography import x509

from gateway.config import OpcUaConfig
from gateway.opcua import uatypes
from gateway.opcua.limits import (
    LOGIN_ATTEMPT,
    GuardedBinaryServer,
    GuardedInternalServer,
    operation_count,
)
from gateway.opcua.logins import LoginGuard, LoginKey
from gateway.opcua.passwords import hash_password, verify_password

__all__ = ["CALLER", "ConfigUserManager", "LockedDownServer", "RoleRuleset", "user_attributes"]

_logger = logging.getLogger("gateway.opcua_server")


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
CALLER: contextvars.ContextVar[str] = contextvars.ContextVar("opcua_caller", default="unknown")


@dataclass
class _GatewayUser(User):
    """asyncua's User plus our role; asyncua's own role stays User (never Admin)."""

    gateway_role: str = "viewer"
    #: Logged in on a SignAndEncrypt channel (a None channel never allows more than reading).
    secure_channel: bool = False

    @property
    def may_call(self) -> bool:
        return self.gateway_role == "operator" and self.secure_channel


class RoleRuleset(PermissionRuleset):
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
                CALLER.set(getattr(user, "name", None) or "anonymous")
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


def user_attributes(event: ServerItemCallback, _service: Any) -> None:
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


class ConfigUserManager:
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


class LockedDownServer(Server):
    """asyncua Server with the guarded transport; its None endpoint is read-only for all."""

    def __init__(self, config: OpcUaConfig, user_manager: ConfigUserManager) -> None:
        super().__init__(iserver=GuardedInternalServer(config, user_manager))
        self._max_items = config.max_nodes_per_request
        self._user_manager = user_manager

    async def _setup_server_nodes(self) -> None:
        # asyncua gives all endpoints one permission ruleset; the None channel is
        # unauthenticated, so it gets the read-only one whatever the user.
        await super()._setup_server_nodes()
        for factory in self._policies:
            if factory.cls is SecurityPolicyNone:
                factory.permission_ruleset = RoleRuleset(read_only=True,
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

