"""What one OPC-UA client may cost the flag server, on top of asyncua.

asyncua advertises OperationLimits of 10 000 but enforces none, takes any
publishing interval, lets any session touch any subscription, and leaves a
client that asks for a policy it does not offer waiting without an answer.
These parts close that:

- :func:`operation_count` reads how many items a request carries from its
  first bytes (before asyncua decodes the lot); the role ruleset refuses more
  than ``max_nodes_per_request`` with BadTooManyOperations, and
  :func:`advertise_operation_limits` publishes that number as every
  ``OperationLimits`` value;
- :class:`BoundedSubscriptionService`: publishing intervals revised into
  [``min_publishing_interval_ms``, 1 h] (sampling follows the publishing
  interval in asyncua), at most ``max_subscriptions_per_session`` and
  ``max_monitored_items_per_session`` per session, and a session may only use,
  delete or take over (TransferSubscriptions) subscriptions of its own user;
- :class:`GuardedInternalServer`: at most ``max_sessions`` sessions (they may
  outlive their TCP connection while they hold subscriptions);
- :class:`GuardedBinaryServer`: each connection's processor answers an
  OpenSecureChannel for a policy or mode the server does not offer with an
  ERR message (BadSecurityPolicyRejected / BadSecurityModeRejected), one log
  line, and closes the connection; and it checks user-name logins
  asynchronously (``login``, password hashing in a worker thread) before
  asyncua's synchronous ActivateSession handling asks the user manager.
"""

from __future__ import annotations

import contextvars
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from asyncua import ua
from asyncua.common.utils import Buffer, NotEnoughData, ServiceError
from asyncua.server.binary_server_asyncio import BinaryServer, OPCUAProtocol
from asyncua.server.internal_server import InternalServer
from asyncua.server.internal_session import InternalSession
from asyncua.server.subscription_service import SubscriptionService
from asyncua.server.uaprocessor import UaProcessor
from asyncua.ua.ua_binary import Primitives, nodeid_from_binary, struct_from_binary, uatcp_to_binary

from gateway.config import OpcUaConfig
from gateway.opcua import uatypes

__all__ = [
    "LOGIN_ATTEMPT",
    "MAX_PUBLISHING_INTERVAL_MS",
    "BoundedSubscriptionService",
    "GuardedBinaryServer",
    "GuardedInternalServer",
    "LoginAttempt",
    "advertise_operation_limits",
    "operation_count",
]

_logger = logging.getLogger("gateway.opcua_server")

#: Longer publishing intervals are revised down to this (asyncio sleeps must stay finite).
MAX_PUBLISHING_INTERVAL_MS = 3_600_000.0


def _request(name: str) -> ua.NodeId:
    return ua.NodeId(getattr(ua.ObjectIds, f"{name}Request_Encoding_DefaultBinary"))


def _skip(size: int) -> Callable[[Buffer], None]:
    return lambda body: body.skip(size)


def _skip_view(body: Buffer) -> None:
    struct_from_binary(ua.ViewDescription, body)
    body.skip(4)  # RequestedMaxReferencesPerNode


#: Request -> how to step over the fields before its one (first) array of items.
_ITEMS_AFTER: dict[ua.NodeId, Callable[[Buffer], None]] = {
    _request("Read"): _skip(8 + 4),  # MaxAge, TimestampsToReturn
    _request("Write"): _skip(0),
    _request("Browse"): _skip_view,
    _request("TranslateBrowsePathsToNodeIds"): _skip(0),
    _request("Call"): _skip(0),
    _request("RegisterNodes"): _skip(0),
    _request("UnregisterNodes"): _skip(0),
    _request("CreateMonitoredItems"): _skip(4 + 4),  # SubscriptionId, TimestampsToReturn
    _request("ModifyMonitoredItems"): _skip(4 + 4),
    _request("DeleteMonitoredItems"): _skip(4),
    _request("SetMonitoringMode"): _skip(4 + 4),  # SubscriptionId, MonitoringMode
    _request("DeleteSubscriptions"): _skip(0),
    _request("SetPublishingMode"): _skip(1),  # PublishingEnabled
    _request("Publish"): _skip(0),  # SubscriptionAcknowledgements
    _request("TransferSubscriptions"): _skip(0),
}

#: The OperationLimits properties asyncua fills with 10 000; each gets max_nodes_per_request.
_OPERATION_LIMITS = [
    getattr(ua.ObjectIds, f"Server_ServerCapabilities_OperationLimits_{name}")
    for name in (
        "MaxNodesPerRead", "MaxNodesPerHistoryReadData", "MaxNodesPerHistoryReadEvents",
        "MaxNodesPerWrite", "MaxNodesPerHistoryUpdateData", "MaxNodesPerHistoryUpdateEvents",
        "MaxNodesPerMethodCall", "MaxNodesPerBrowse", "MaxNodesPerRegisterNodes",
        "MaxNodesPerTranslateBrowsePathsToNodeIds", "MaxNodesPerNodeManagement",
        "MaxMonitoredItemsPerCall",
    )
]


def operation_count(request: ua.NodeId, body: Buffer) -> int | None:
    """Items in the request's list (nodes to read, items to create, ...), read from its
    first bytes without decoding the list; None for requests without one (or too short
    to tell: asyncua's own decoding then refuses them). ``body`` is left untouched."""
    step_over = _ITEMS_AFTER.get(request)
    if step_over is None:
        return None
    peek = body.copy()
    try:
        step_over(peek)
        return max(0, Primitives.Int32.unpack(peek))  # -1: a null array
    except (NotEnoughData, ValueError, ua.UaError):
        return None


async def advertise_operation_limits(server: Any, max_nodes_per_request: int) -> None:
    """Publish ``max_nodes_per_request`` as every OperationLimits value of ``server``."""
    value = ua.DataValue(ua.Variant(max_nodes_per_request, ua.VariantType.UInt32))
    for object_id in _OPERATION_LIMITS:
        await server.write_attribute_value(ua.NodeId(object_id), value)


class BoundedSubscriptionService(SubscriptionService):
    """asyncua's subscription service with per-session caps, an interval floor and owners."""

    def __init__(self, iserver: GuardedInternalServer, config: OpcUaConfig) -> None:
        super().__init__(iserver.aspace, iserver=iserver)
        self._config = config
        self._sessions = iserver.sessions_by_id

    def _of_session(self, session_id: ua.NodeId) -> list[Any]:
        return [s for s in self.subscriptions.values() if s.session_id == session_id]

    def _revised_interval(self, requested: float) -> float:
        if not requested >= self._config.min_publishing_interval_ms:  # NaN too
            return self._config.min_publishing_interval_ms
        return min(requested, MAX_PUBLISHING_INTERVAL_MS)

    async def create_subscription(
        self,
        params: ua.CreateSubscriptionParameters,
        callback: Callable[..., Any],
        session_id: ua.NodeId,
        request_callback: Callable[..., Any] | None = None,
    ) -> ua.CreateSubscriptionResult:
        if len(self._of_session(session_id)) >= self._config.max_subscriptions_per_session:
            _logger.warning("OPC-UA: subscription refused: session at "
                            "max_subscriptions_per_session=%d",
                            self._config.max_subscriptions_per_session)
            raise ServiceError(ua.StatusCodes.BadTooManySubscriptions)
        params.RequestedPublishingInterval = self._revised_interval(
            params.RequestedPublishingInterval)
        return await super().create_subscription(params, callback, session_id, request_callback)

    async def create_monitored_items(
        self, params: ua.CreateMonitoredItemsParameters
    ) -> list[ua.MonitoredItemCreateResult]:
        subscription = self.subscriptions.get(params.SubscriptionId)
        if subscription is None:
            return await super().create_monitored_items(params)
        held = sum(len(s.monitored_item_srv._monitored_items)
                   for s in self._of_session(subscription.session_id))
        room = max(0, self._config.max_monitored_items_per_session - held)
        items = params.ItemsToCreate
        params.ItemsToCreate = items[:room]
        results = await super().create_monitored_items(params) if params.ItemsToCreate else []
        refused = uatypes.status_code(ua.StatusCodes.BadTooManyMonitoredItems)
        return results + [ua.MonitoredItemCreateResult(StatusCode=refused)
                          for _ in items[room:]]

    def modify_monitored_items(
        self, params: ua.ModifyMonitoredItemsParameters
    ) -> list[ua.MonitoredItemModifyResult]:
        # asyncua reports the requested sampling interval back as revised; keep it honest.
        for item in params.ItemsToModify:
            item.RequestedParameters.SamplingInterval = self._revised_interval(
                item.RequestedParameters.SamplingInterval)
        return super().modify_monitored_items(params)

    async def transfer_subscriptions(
        self,
        params: ua.TransferSubscriptionsParameters,
        session_id: ua.NodeId,
        callback: Callable[..., Any],
    ) -> list[ua.TransferResult]:
        # OPC-UA Part 4 5.13.7: only to a session of the same user (asyncua allows any).
        taker = self._sessions().get(session_id)
        results: list[ua.TransferResult] = []
        for subscription_id in params.SubscriptionIds:
            subscription = self.subscriptions.get(int(subscription_id))
            owner = self._sessions().get(subscription.session_id) if subscription else None
            if owner is None or taker is None or not _same_user(owner, taker) or len(
                    self._of_session(session_id)) >= self._config.max_subscriptions_per_session:
                results.append(ua.TransferResult(
                    StatusCode=uatypes.status_code(ua.StatusCodes.BadUserAccessDenied
                                             if subscription else
                                             ua.StatusCodes.BadSubscriptionIdInvalid)))
                continue
            one = ua.TransferSubscriptionsParameters(SubscriptionIds=[subscription_id],
                                                     SendInitialValues=params.SendInitialValues)
            results += await super().transfer_subscriptions(one, session_id, callback)
        return results


def _same_user(a: InternalSession, b: InternalSession) -> bool:
    name_a, name_b = getattr(a.user, "name", None), getattr(b.user, "name", None)
    return name_a is not None and name_a == name_b


class GuardedInternalServer(InternalServer):
    """asyncua's InternalServer with a session cap and the bounded subscription service."""

    def __init__(self, config: OpcUaConfig, user_manager: Any) -> None:
        super().__init__(user_manager=user_manager)
        self._config = config
        # Swapped before anything but the internal session holds the original.
        self.subscription_service = BoundedSubscriptionService(self, config)
        self.isession.subscription_service = self.subscription_service

    def sessions_by_id(self) -> dict[ua.NodeId, InternalSession]:
        return {s.session_id: s for s in self._external_sessions.values()}

    def create_session(self, name: str, user: Any = None, external: bool = False) -> Any:
        if external and len(self._external_sessions) >= self._config.max_sessions:
            _logger.warning("OPC-UA: session from %s refused: at max_sessions=%d", name,
                            self._config.max_sessions)
            raise ServiceError(ua.StatusCodes.BadTooManySessions)
        if user is None:
            return super().create_session(name, external=external)
        return super().create_session(name, user=user, external=external)

    def subscription_owner(self, subscription_id: int) -> ua.NodeId | None:
        subscription = self.subscription_service.subscriptions.get(subscription_id)
        return subscription.session_id if subscription is not None else None


# --------------------------------------------------------------------------- per connection


@dataclass(frozen=True)
class LoginAttempt:
    """A user-name login judged before asyncua's ActivateSession handling asks for it."""

    username: str
    password: str
    user: Any  # the user manager's user, or None: refused
    secure_channel: bool


#: Set by the connection's processor around the ActivateSession it serves (same task).
LOGIN_ATTEMPT: contextvars.ContextVar[LoginAttempt | None] = contextvars.ContextVar(
    "opcua_login_attempt", default=None)

#: login(peer address, user name, password, channel certificate, secure channel) -> user | None
Login = Callable[[str, str, str, bytes | None, bool], Awaitable[Any]]

_ACTIVATE = _request("ActivateSession")
#: Requests whose first field is one SubscriptionId, and those with a list of them first.
_ONE_SUBSCRIPTION = {_request(n) for n in (
    "CreateMonitoredItems", "ModifyMonitoredItems", "DeleteMonitoredItems",
    "SetMonitoringMode", "ModifySubscription", "Republish")}
_SUBSCRIPTION_LIST = {_request("DeleteSubscriptions"): _skip(0),
                      _request("SetPublishingMode"): _skip(1)}


class _ChannelRefused(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class _GuardedProcessor(UaProcessor):
    """One connection's request processor; see the module docstring."""

    def __init__(self, iserver: GuardedInternalServer, transport: Any, limits: Any,
                 login: Login) -> None:
        super().__init__(iserver, transport, limits)
        self._login = login
        self._guarded_iserver = iserver

    async def process(self, header: Any, body: Buffer) -> bool:
        try:
            if header.MessageType == ua.MessageType.SecureOpen and not self._connection.is_open():
                self._check_policy(header, body)
            return await super().process(header, body)
        except _ChannelRefused as refusal:
            _logger.warning("OPC-UA: secure channel from %s refused: %s (%s)", self._peer(),
                            refusal.reason, uatypes.status_code(refusal.code).name)
            # asyncua annotates Reason with its wire type ua.String, and the message type
            # with the class ua.MessageType whose members are bytes; it takes both as given
            error = ua.ErrorMessage(uatypes.status_code(refusal.code),
                                    refusal.reason)  # type: ignore[arg-type]
            self._transport.write(
                uatcp_to_binary(ua.MessageType.Error, error))  # type: ignore[arg-type]
            return False  # the protocol closes the connection

    def _check_policy(self, header: Any, body: Buffer) -> None:
        algorithm = struct_from_binary(ua.AsymmetricAlgorithmHeader, body.copy(header.body_size))
        uri = algorithm.SecurityPolicyURI
        if not self._offered(uri):
            raise _ChannelRefused(ua.StatusCodes.BadSecurityPolicyRejected,
                                  f"security policy {uri.rsplit('#', 1)[-1]!r} is not offered")

    def open_secure_channel(self, algohdr: Any, seqhdr: Any, body: Buffer) -> None:
        if not self._connection.is_open():
            request = struct_from_binary(ua.OpenSecureChannelRequest, body.copy())
            mode = request.Parameters.SecurityMode
            uri = algohdr.SecurityPolicyURI
            if not self._offered(uri, mode):
                raise _ChannelRefused(
                    ua.StatusCodes.BadSecurityModeRejected,
                    f"security mode {mode.name} is not offered with {uri.rsplit('#', 1)[-1]}")
        super().open_secure_channel(algohdr, seqhdr, body)

    def _offered(self, uri: str, mode: ua.MessageSecurityMode | None = None) -> bool:
        # As asyncua's select_policy: a configured policy, or the connection's current
        # one (before the first OPN that is None, which asyncua always opens: clients
        # use it for GetEndpoints).
        current = self._connection.security_policy
        return any(factory.matches(uri, mode) for factory in self._connection._policies) or (
            current.URI == uri and (mode is None or current.Mode == mode))

    def _peer(self) -> str:
        return str(self.name[0]) if isinstance(self.name, tuple) else str(self.name)

    async def process_message(self, seqhdr: Any, body: Buffer) -> Any:
        peek = body.copy()
        try:
            request = nodeid_from_binary(peek)
            header = struct_from_binary(ua.RequestHeader, peek)
        except (NotEnoughData, ValueError, ua.UaError):
            return await super().process_message(seqhdr, body)
        if request == _ACTIVATE:
            attempt = await self._judge_login(header, peek)
            token = LOGIN_ATTEMPT.set(attempt)
            try:
                return await super().process_message(seqhdr, body)
            finally:
                LOGIN_ATTEMPT.reset(token)
        foreign = self._foreign_subscription(request, peek)
        if foreign is not None:
            _logger.warning("OPC-UA: %s from %s refused: subscription %d belongs to another "
                            "session", request.to_string(), self._peer(), foreign)
            response = ua.ServiceFault()
            response.ResponseHeader.ServiceResult = uatypes.status_code(
                ua.StatusCodes.BadSubscriptionIdInvalid)
            self.send_response(header.RequestHandle, seqhdr, response)
            return True
        return await super().process_message(seqhdr, body)

    async def _judge_login(self, header: ua.RequestHeader, body: Buffer) -> LoginAttempt | None:
        session = self.session or self._guarded_iserver.lookup_external_session(
            header.AuthenticationToken)
        if session is None:
            return None
        try:
            params = struct_from_binary(ua.ActivateSessionParameters, body)
            token = params.UserIdentityToken
            if not isinstance(token, ua.UserNameIdentityToken):
                return None
            username, password = self._guarded_iserver.decrypt_user_token(session, token)
        except Exception:  # noqa: BLE001 - asyncua's own handling then refuses the token
            return None
        policy = self._connection.security_policy
        secure = policy.Mode == ua.MessageSecurityMode.SignAndEncrypt
        user = await self._login(self._peer(), username, password, policy.peer_certificate,
                                 secure)
        return LoginAttempt(username, password, user, secure)

    def _foreign_subscription(self, request: ua.NodeId, body: Buffer) -> int | None:
        """A subscription id in the request that another session owns, or None."""
        if self.session is None:
            return None
        try:
            if request in _ONE_SUBSCRIPTION:
                ids = [Primitives.UInt32.unpack(body)]
            elif request in _SUBSCRIPTION_LIST:
                _SUBSCRIPTION_LIST[request](body)
                count = Primitives.Int32.unpack(body)
                ids = [Primitives.UInt32.unpack(body) for _ in range(max(0, count))]
            else:
                return None
        except (NotEnoughData, ValueError):
            return None  # asyncua's decoding refuses it
        for subscription_id in ids:
            owner = self._guarded_iserver.subscription_owner(subscription_id)
            if owner is not None and owner != self.session.session_id:
                return subscription_id
        return None


class _GuardedProtocol(OPCUAProtocol):
    def __init__(self, *args: Any, login: Login, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._login = login

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        if self.processor is not None:  # None: refused at max_connections
            assert isinstance(self.iserver, GuardedInternalServer)  # GuardedBinaryServer's
            self.processor = _GuardedProcessor(self.iserver, self.transport, self.limits,
                                               self._login)
            self.processor.set_policies(self.policies)


class GuardedBinaryServer(BinaryServer):
    """asyncua's TCP server whose connections use the guarded processor."""

    def __init__(self, *args: Any, login: Login, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._login = login

    def _make_protocol(self) -> OPCUAProtocol:
        return _GuardedProtocol(
            iserver=self.iserver, policies=self._policies, clients=self.clients,
            closing_tasks=self.closing_tasks, limits=self.limits, login=self._login)
