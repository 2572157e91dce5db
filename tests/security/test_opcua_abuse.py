"""What a logged-in OPC-UA client may cost the flag server, and what guessing passwords gets.

Real asyncua clients over loopback TCP against the flag server of
``config/gateway.toml`` (the shipped limits) and against one with tight
limits (so the caps are reached with few requests): too many items in one
request, a 1 ms publishing interval, too many subscriptions or monitored items
for one session, sessions left behind without their connection, one session
reaching for another's subscriptions, and a password guesser. Addresses
127.0.0.185..194.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import threading
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from prometheus_client import generate_latest

import gateway.opcua.security as opcua_security
from gateway.config import load_config
from gateway.opcua.logins import BACKOFF_FIRST_S
from gateway.opcua.server import FlagServer
from gateway.runtime.metrics import GatewayMetrics
from gateway.status import DetectorState, RobotStatus
from tools import addresses
from tools.addresses import free_port
from tools.opcua_pki import (
    OPERATOR_PASSWORD,
    VIEWER_PASSWORD,
    ClientIdentity,
    Production,
    connected,
    detector_node,
    make_client_identity,
    namespace,
    production_config_file,
)

pytestmark = [pytest.mark.slow, pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(120)]

_ADDRESSES = addresses.cycle(185, 194)
TIGHT = {"max_sessions": 4, "max_subscriptions_per_session": 2,
         "max_monitored_items_per_session": 15, "max_nodes_per_request": 10,
         "login_failures_before_lockout": 3, "login_lockout_s": 600.0}


class Tight:
    def __init__(self, server: FlagServer, trusted: ClientIdentity, other: ClientIdentity,
                 metrics: GatewayMetrics, folder: Path) -> None:
        self.server, self.trusted, self.other, self.metrics = server, trusted, other, metrics
        self.folder = folder
        self.endpoint = server.endpoint
        self.config = server.config


def tight_config(folder: Path, **overrides):
    """config/gateway.toml on a fresh loopback address, with TIGHT (and ``overrides``)."""
    ip = next(_ADDRESSES)
    (folder / "pki" / "trusted").mkdir(parents=True, exist_ok=True)
    config = load_config(production_config_file(folder, ip, free_port(ip)))
    return config.opcua.model_copy(update=TIGHT | overrides)


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def tight(tmp_path_factory: pytest.TempPathFactory) -> AsyncIterator[Tight]:
    folder = tmp_path_factory.mktemp("tight")
    clients = folder / "clients"
    clients.mkdir()
    trusted = make_client_identity(clients, "hmi")
    other = make_client_identity(clients, "scada")
    config = tight_config(folder)
    for identity in (trusted, other):
        (config.trusted_dir / identity.certificate.name).write_bytes(
            identity.certificate.read_bytes())
    metrics = GatewayMetrics()
    async with FlagServer(config, ["cdpr1"], metrics=metrics) as server:
        yield Tight(server, trusted, other, metrics, folder)


def viewer(target, identity: ClientIdentity | None = None, password: str = VIEWER_PASSWORD):
    return connected(target.endpoint, identity=identity or target.trusted, user="hmi",
                     password=password)


def subscription_parameters(interval_ms: float) -> ua.CreateSubscriptionParameters:
    params = ua.CreateSubscriptionParameters()
    params.RequestedPublishingInterval = interval_ms
    params.RequestedLifetimeCount = 100
    params.RequestedMaxKeepAliveCount = 10
    params.PublishingEnabled = True
    return params


async def subscribe(client: Client, interval_ms: float = 100.0) -> ua.CreateSubscriptionResult:
    return await client.uaclient.create_subscription(subscription_parameters(interval_ms),
                                                     lambda _result: None)


def item_requests(idx: int, count: int, sampling_ms: float = 0.0):
    items = []
    for handle in range(count):
        request = ua.MonitoredItemCreateRequest()
        request.ItemToMonitor.NodeId = ua.NodeId("CDPR.cdpr1.Detector.Heartbeat", idx)
        request.ItemToMonitor.AttributeId = ua.AttributeIds.Value
        request.MonitoringMode = ua.MonitoringMode.Reporting
        request.RequestedParameters.ClientHandle = handle + 1
        request.RequestedParameters.SamplingInterval = sampling_ms
        request.RequestedParameters.QueueSize = 1
        items.append(request)
    return items


async def monitor(client: Client, subscription_id: int, items) -> list:
    params = ua.CreateMonitoredItemsParameters()
    params.SubscriptionId = subscription_id
    params.ItemsToCreate = items
    params.TimestampsToReturn = ua.TimestampsToReturn.Both
    return await client.uaclient.create_monitored_items(params)


# --------------------------------------------------------------------------- operation limits


async def test_the_shipped_limits_are_advertised_and_enforced(production: Production) -> None:
    limit = production.config.opcua.max_nodes_per_request
    async with viewer(production) as client:
        idx = await namespace(client)
        advertised = client.get_node(ua.NodeId(
            ua.ObjectIds.Server_ServerCapabilities_OperationLimits_MaxNodesPerRead))
        assert await advertised.read_value() == limit
        heartbeat = ua.NodeId("CDPR.cdpr1.Detector.Heartbeat", idx)
        assert len(await client.uaclient.read_attributes([heartbeat] * limit,
                                                         ua.AttributeIds.Value)) == limit
        with pytest.raises(ua.uaerrors.BadTooManyOperations):
            await client.uaclient.read_attributes([heartbeat] * 50_000, ua.AttributeIds.Value)
        browse = ua.BrowseParameters()
        description = ua.BrowseDescription()
        description.NodeId = ua.NodeId(ua.ObjectIds.ObjectsFolder)
        browse.NodesToBrowse = [description] * 20_000
        with pytest.raises(ua.uaerrors.BadTooManyOperations):
            await client.uaclient.browse(browse)
        browse.NodesToBrowse = [description] * limit
        assert len(await client.uaclient.browse(browse)) == limit
        # The session survives its refusals.
        assert await detector_node(client, idx, "Heartbeat").read_value() is not None


async def test_every_list_carrying_request_is_limited(tight: Tight) -> None:
    limit = tight.config.max_nodes_per_request
    async with viewer(tight) as client:
        idx = await namespace(client)
        subscription = await subscribe(client)
        with pytest.raises(ua.uaerrors.BadTooManyOperations):
            await monitor(client, subscription.SubscriptionId, item_requests(idx, limit + 1))
        with pytest.raises(ua.uaerrors.BadTooManyOperations):
            await client.uaclient.delete_subscriptions([subscription.SubscriptionId] * (limit + 1))
        with pytest.raises(ua.uaerrors.BadTooManyOperations):
            await client.uaclient.register_nodes([ua.NodeId(idx)] * (limit + 1))
        await client.uaclient.delete_subscriptions([subscription.SubscriptionId])


# --------------------------------------------------------------------------- subscriptions


@pytest.mark.parametrize("requested,revised", [
    (0.001, 50.0), (0.0, 50.0), (-5.0, 50.0), (math.nan, 50.0), (math.inf, 3_600_000.0),
    (250.0, 250.0),
])
async def test_publishing_intervals_are_revised_into_range(tight: Tight, requested,
                                                           revised) -> None:
    assert tight.config.min_publishing_interval_ms == 50.0
    async with viewer(tight) as client:
        idx = await namespace(client)
        result = await subscribe(client, requested)
        assert result.RevisedPublishingInterval == revised
        # Sampling follows the subscription's interval, whatever the item asks for.
        created = await monitor(client, result.SubscriptionId, item_requests(idx, 1, 0.001))
        assert created[0].StatusCode.is_good()
        assert created[0].RevisedSamplingInterval == revised
        await client.uaclient.delete_subscriptions([result.SubscriptionId])


async def test_subscriptions_and_monitored_items_are_capped_per_session(tight: Tight) -> None:
    per_session = tight.config.max_subscriptions_per_session
    items = tight.config.max_monitored_items_per_session
    async with viewer(tight) as client:
        idx = await namespace(client)
        ids = [(await subscribe(client)).SubscriptionId for _ in range(per_session)]
        with pytest.raises(ua.uaerrors.BadTooManySubscriptions):
            await subscribe(client)
        # Items count over all the session's subscriptions.
        first = await monitor(client, ids[0], item_requests(idx, 10))
        second = await monitor(client, ids[1], item_requests(idx, 10))
        statuses = [r.StatusCode for r in first + second]
        assert sum(s.is_good() for s in statuses) == items
        assert [s.value for s in statuses[items:]] == [
            ua.StatusCodes.BadTooManyMonitoredItems] * (20 - items)
        async with connected(tight.endpoint, identity=tight.other, user="shift-lead",
                             password=OPERATOR_PASSWORD) as other:
            # Another session has its own allowance.
            other_id = (await subscribe(other)).SubscriptionId
            created = await monitor(other, other_id, item_requests(idx, 5))
            assert all(r.StatusCode.is_good() for r in created)
        await client.uaclient.delete_subscriptions(ids)


async def test_a_session_cannot_reach_another_sessions_subscriptions(tight: Tight) -> None:
    notifications: asyncio.Queue = asyncio.Queue()

    class Handler:
        def datachange_notification(self, node, value, data) -> None:
            notifications.put_nowait(value)

    async with viewer(tight) as owner, connected(
            tight.endpoint, identity=tight.other, user="shift-lead",
            password=OPERATOR_PASSWORD) as intruder:
        idx = await namespace(owner)
        subscription = await owner.create_subscription(50, Handler())
        await subscription.subscribe_data_change(detector_node(owner, idx, "Heartbeat"))
        await asyncio.wait_for(notifications.get(), 10)  # the initial value
        victim = subscription.subscription_id
        with pytest.raises(ua.uaerrors.BadSubscriptionIdInvalid):
            await intruder.uaclient.delete_subscriptions([victim])
        with pytest.raises(ua.uaerrors.BadSubscriptionIdInvalid):
            await monitor(intruder, victim, item_requests(idx, 1))
        transfer = ua.TransferSubscriptionsParameters(SubscriptionIds=[victim])
        results = await intruder.uaclient.transfer_subscriptions(transfer)
        assert results[0].StatusCode.value == ua.StatusCodes.BadUserAccessDenied
        # The owner's subscription still delivers.
        await tight.server.publish("cdpr1", RobotStatus(state=DetectorState.CALIBRATING,
                                                        heartbeat=777))
        assert await asyncio.wait_for(notifications.get(), 10) == 777
        await subscription.delete()


# --------------------------------------------------------------------------- logins


async def test_the_password_is_checked_outside_the_event_loop(tight: Tight,
                                                              monkeypatch) -> None:
    threads: list[str] = []
    check = opcua_security.verify_password

    def spy(password: str, password_hash: str) -> bool:
        threads.append(threading.current_thread().name)
        return check(password, password_hash)

    monkeypatch.setattr(opcua_security, "verify_password", spy)
    async with viewer(tight) as client:
        assert await namespace(client) > 0
    assert threads and threading.main_thread().name not in threads, threads


async def test_a_guesser_backs_off_then_is_locked_out_and_counted(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    clients = tmp_path / "clients"
    clients.mkdir()
    guesser = make_client_identity(clients, "guesser")
    config = tight_config(tmp_path)
    (config.trusted_dir / guesser.certificate.name).write_bytes(
        guesser.certificate.read_bytes())
    metrics = GatewayMetrics()
    caplog.set_level(logging.INFO, logger="gateway.opcua_server")
    async with FlagServer(config, ["cdpr1"], metrics=metrics):
        target = type("Target", (), {"endpoint": config.endpoint, "trusted": guesser})
        # 40 wrong passwords at up to 10 per second, then the right one.
        for _ in range(40):
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                async with viewer(target, password="guess"):
                    pass
            await asyncio.sleep(0.1)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            async with viewer(target):
                pass
    checked = [r for r in caplog.records if "wrong password" in r.getMessage()]
    lockouts = [r for r in caplog.records if "locked out" in r.getMessage()]
    # Back-off: only every so often a guess was checked at all, then none.
    assert len(checked) == config.login_failures_before_lockout, [r.getMessage()
                                                                  for r in checked]
    assert len(lockouts) == 1, [r.getMessage() for r in lockouts]
    assert re.search(r"address \S+ and certificate [0-9a-f]{64} locked out",
                     lockouts[0].getMessage())
    text = generate_latest(metrics.registry).decode()
    assert 'cdpr_opcua_login_lockouts_total{key="address"} 1.0' in text
    assert 'cdpr_opcua_login_lockouts_total{key="certificate"} 1.0' in text
    assert f"cdpr_opcua_login_failures_total {config.login_failures_before_lockout}.0" in text


async def test_a_mistyped_password_only_delays_the_next_try(tight: Tight) -> None:
    with pytest.raises(ua.uaerrors.BadUserAccessDenied):
        async with viewer(tight, identity=tight.other, password="typo"):
            pass
    await asyncio.sleep(BACKOFF_FIRST_S * 2)
    async with viewer(tight, identity=tight.other) as client:
        assert await namespace(client) > 0


# --------------------------------------------------------------------------- sessions


async def test_sessions_left_behind_by_their_connection_are_capped(tmp_path: Path) -> None:
    """A session with a subscription outlives its TCP connection (for reconnects); the
    session cap holds even when every connection is gone."""
    clients = tmp_path / "clients"
    clients.mkdir()
    identity = make_client_identity(clients, "leaver")
    config = tight_config(tmp_path, max_sessions=2)
    (config.trusted_dir / identity.certificate.name).write_bytes(
        identity.certificate.read_bytes())
    target = type("Target", (), {"endpoint": config.endpoint, "trusted": identity})
    async with FlagServer(config, ["cdpr1"]):
        for _ in range(config.max_sessions):
            client = Client(config.endpoint, timeout=5)
            client.application_uri = identity.application_uri
            await client.set_security(SecurityPolicyBasic256Sha256, str(identity.certificate),
                                      str(identity.private_key),
                                      mode=ua.MessageSecurityMode.SignAndEncrypt)
            client.set_user("hmi")
            client.set_password(VIEWER_PASSWORD)
            await client.connect()
            await subscribe(client)
            client.disconnect_socket()  # gone without closing its session
        await asyncio.sleep(0.5)
        with pytest.raises(ua.uaerrors.BadTooManySessions):
            async with viewer(target):
                pass
