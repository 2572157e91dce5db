"""The OPC-UA flag server against real asyncua clients over loopback TCP.

Two servers live for the whole module (asyncua takes 1-2 s to start): a
demo-style one (SecurityPolicy None, anonymous, read-only) and a secure one
(Basic256Sha256 + Aes256-Sha256-RsaPss, trust store, users). Certificates and
password hashes are made once per module.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import socket
import stat
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import pytest_asyncio
from asyncua import Client, ua
from asyncua.common.connection import MessageChunk
from asyncua.crypto.security_policies import (
    SecurityPolicyAes256Sha256RsaPss,
    SecurityPolicyBasic256Sha256,
)
from cryptography import x509

import gateway.opcua.server as opcua_server_module
from gateway.config import OpcUaConfig, OpcUaUser
from gateway.errors import FlagServerError, RecalibrationRefused
from gateway.opcua.passwords import hash_password
from gateway.opcua.pki import ensure_server_certificate
from gateway.opcua.server import (
    NAMESPACE_URI,
    VARIABLES,
    FlagServer,
    node_id_string,
)
from gateway.status import DetectorState, RobotStatus
from tools.addresses import free_port
from tools.opcua_pki import ClientIdentity, make_client_identity

pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(60)]

OPERATOR_PASSWORD = "op-secret"
VIEWER_PASSWORD = "view-secret"
CLIENT_TIMEOUT_S = 5.0

MONITORING = RobotStatus(
    anomaly=False,
    safe_to_proceed=True,
    relative_distance=0.625,
    state=DetectorState.MONITORING,
    model_updates=3,
    heartbeat=4_000_000_000,
    samples_processed=2**40 + 5,
    samples_lost=7,
    stop_id=12,
    motor_contribution=(0.125, 0.25, 0.5, 0.125),
)


@dataclass(frozen=True)
class Pki:
    folder: Path
    trusted_dir: Path
    trusted: ClientIdentity
    stranger: ClientIdentity
    users: tuple[OpcUaUser, ...]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    folder = tmp_path_factory.mktemp("pki")
    clients = folder / "clients"
    clients.mkdir()
    trusted_dir = folder / "trusted"
    trusted_dir.mkdir()
    trusted = make_client_identity(clients, "hmi")
    (trusted_dir / "hmi.der").write_bytes(trusted.certificate.read_bytes())
    stranger = make_client_identity(clients, "stranger")
    users = (
        OpcUaUser(name="op", role="operator", password_hash=hash_password(OPERATOR_PASSWORD)),
        OpcUaUser(name="view", role="viewer", password_hash=hash_password(VIEWER_PASSWORD)),
    )
    return Pki(folder, trusted_dir, trusted, stranger, users)


def secure_config(pki: Pki, **overrides) -> OpcUaConfig:
    values = dict(
        endpoint=f"opc.tcp://127.0.0.1:{free_port()}/cdpr-gateway",
        certificate=pki.folder / "server" / "server_cert.der",
        private_key=pki.folder / "server" / "server_key.pem",
        trusted_dir=pki.trusted_dir,
        users=pki.users,
    )
    values.update(overrides)
    return OpcUaConfig(**values)


@dataclass
class Running:
    server: FlagServer
    config: OpcUaConfig
    recalibrations: list[str]  # "<robot> by <user>", one per call that reached the runtime
    refusing: list[str] = dataclasses.field(default_factory=list)  # a reason: refuse calls


def recorder(calls: list[str], refusing: list[str]):
    """An ``on_recalibrate`` that records each call and answers as the runtime does."""

    def on_recalibrate(robot: str, user: str) -> str:
        calls.append(f"{robot} by {user}")
        if refusing:
            raise RecalibrationRefused(refusing[0])
        return f"deferred: stop 1 of {robot} is not calm"

    return on_recalibrate


async def serve(config: OpcUaConfig, robots: list[str]) -> AsyncIterator[Running]:
    calls: list[str] = []
    refusing: list[str] = []
    async with FlagServer(config, robots, on_recalibrate=recorder(calls, refusing)) as server:
        yield Running(server, config, calls, refusing)


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def insecure() -> AsyncIterator[Running]:
    config = OpcUaConfig(
        endpoint=f"opc.tcp://127.0.0.1:{free_port()}/cdpr-gateway",
        allow_insecure_read=True,
        security_policies=(),
        max_sessions=3,
        max_subscriptions=2,
    )
    async for running in serve(config, ["cdpr1", "cdpr2"]):
        yield running


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def secure(pki: Pki) -> AsyncIterator[Running]:
    async for running in serve(secure_config(pki), ["cdpr1"]):
        yield running


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def mixed(pki: Pki) -> AsyncIterator[Running]:
    """Secure endpoints plus the read-only None endpoint of allow_insecure_read."""
    async for running in serve(secure_config(pki, allow_insecure_read=True), ["cdpr1"]):
        yield running


@contextlib.asynccontextmanager
async def connected(
    url: str,
    *,
    identity: ClientIdentity | None = None,
    policy: type = SecurityPolicyBasic256Sha256,
    user: str | None = None,
    password: str | None = None,
) -> AsyncIterator[Client]:
    client = Client(url, timeout=CLIENT_TIMEOUT_S)
    if identity is not None:
        client.application_uri = identity.application_uri
        await client.set_security(
            policy,
            str(identity.certificate),
            str(identity.private_key),
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    async with client:
        yield client


def detector_node(client: Client, idx: int, robot: str, name: str = ""):
    return client.get_node(ua.NodeId(node_id_string(robot, name), idx))


async def user_executable(client: Client, robot: str = "cdpr1") -> bool:
    """Recalibrate's UserExecutable as this session reads it."""
    idx = await client.get_namespace_index(NAMESPACE_URI)
    node = detector_node(client, idx, robot, "Recalibrate")
    return (await node.read_attribute(ua.AttributeIds.UserExecutable)).Value.Value


async def call_recalibrate(client: Client, robot: str = "cdpr1") -> str:
    """Call Recalibrate; its Result (raises the call's Bad status)."""
    idx = await client.get_namespace_index(NAMESPACE_URI)
    return await detector_node(client, idx, robot).call_method(
        ua.QualifiedName("Recalibrate", idx))


# --------------------------------------------------------------------------- demo (None, anonymous)


async def test_browse_finds_every_variable_and_the_method(insecure: Running) -> None:
    async with connected(insecure.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        for robot in ("cdpr1", "cdpr2"):
            detector = await client.nodes.objects.get_child(
                [f"{idx}:CDPR", f"{idx}:{robot}", f"{idx}:Detector"]
            )
            assert detector.nodeid == ua.NodeId(f"CDPR.{robot}.Detector", idx)
            children = {}
            for child in await detector.get_children():
                children[(await child.read_browse_name()).Name] = child
            assert set(children) == set(VARIABLES) | {"Recalibrate"}
            for name, child in children.items():
                assert child.nodeid == ua.NodeId(f"CDPR.{robot}.Detector.{name}", idx)
            assert await children["Recalibrate"].read_node_class() == ua.NodeClass.Method


async def test_before_any_publish_the_flags_say_offline_and_not_safe(insecure: Running) -> None:
    async with connected(insecure.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        # cdpr2 is never published to in this module.
        assert await detector_node(client, idx, "cdpr2", "SafeToProceed").read_value() is False
        assert await detector_node(client, idx, "cdpr2", "State").read_value() == "OFFLINE"


async def test_published_values_arrive_with_their_variant_types(insecure: Running) -> None:
    await insecure.server.publish("cdpr1", MONITORING)
    expected = {
        "Anomaly": (False, ua.VariantType.Boolean),
        "SafeToProceed": (True, ua.VariantType.Boolean),
        "RelativeDistance": (0.625, ua.VariantType.Float),
        "State": ("MONITORING", ua.VariantType.String),
        "ModelUpdates": (3, ua.VariantType.UInt32),
        "Heartbeat": (4_000_000_000, ua.VariantType.UInt32),
        "SamplesProcessed": (2**40 + 5, ua.VariantType.UInt64),
        "SamplesLost": (7, ua.VariantType.UInt64),
        "StopId": (12, ua.VariantType.UInt16),
        "MotorContribution": ([0.125, 0.25, 0.5, 0.125], ua.VariantType.Float),
    }
    assert set(expected) == set(VARIABLES)
    async with connected(insecure.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        for name, (value, variant_type) in expected.items():
            node = detector_node(client, idx, "cdpr1", name)
            data = await node.read_data_value()
            assert data.Value.VariantType == variant_type, name
            assert data.Value.Value == value, name
            assert data.SourceTimestamp is not None
            assert await node.read_attribute(ua.AttributeIds.AccessLevel) is not None
            access = (await node.read_attribute(ua.AttributeIds.UserAccessLevel)).Value.Value
            assert access == ua.AccessLevel.CurrentRead.mask, name
        contribution = detector_node(client, idx, "cdpr1", "MotorContribution")
        assert await contribution.read_value_rank() == 1
        assert await contribution.read_array_dimensions() == [4]
        assert await detector_node(client, idx, "cdpr1", "Anomaly").read_value_rank() == -1


async def test_writes_are_refused_and_change_nothing(insecure: Running) -> None:
    await insecure.server.publish("cdpr1", RobotStatus(state=DetectorState.CALIBRATING))
    async with connected(insecure.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        safe = detector_node(client, idx, "cdpr1", "SafeToProceed")
        with pytest.raises((ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadNotWritable)):
            await safe.write_value(ua.Variant(True, ua.VariantType.Boolean))
        assert await safe.read_value() is False


async def test_anonymous_cannot_recalibrate(insecure: Running) -> None:
    async with connected(insecure.config.endpoint) as client:
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await call_recalibrate(client)
    assert insecure.recalibrations == []


async def test_subscribers_see_a_published_change(insecure: Running) -> None:
    changes: asyncio.Queue = asyncio.Queue()

    class Handler:
        def datachange_notification(self, node, value, data) -> None:
            changes.put_nowait(value)

    await insecure.server.publish("cdpr1", RobotStatus(state=DetectorState.CALIBRATING))
    async with connected(insecure.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        subscription = await client.create_subscription(20, Handler())
        await subscription.subscribe_data_change(detector_node(client, idx, "cdpr1", "Anomaly"))
        assert await asyncio.wait_for(changes.get(), CLIENT_TIMEOUT_S) is False  # initial value
        await insecure.server.publish(
            "cdpr1", RobotStatus(anomaly=True, state=DetectorState.MONITORING)
        )
        assert await asyncio.wait_for(changes.get(), CLIENT_TIMEOUT_S) is True
        await subscription.delete()


async def test_only_changed_variables_get_a_new_timestamp(insecure: Running) -> None:
    await insecure.server.publish("cdpr1", MONITORING)
    async with connected(insecure.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        safe = detector_node(client, idx, "cdpr1", "SafeToProceed")
        heartbeat = detector_node(client, idx, "cdpr1", "Heartbeat")
        safe_before = (await safe.read_data_value()).SourceTimestamp
        heartbeat_before = (await heartbeat.read_data_value()).SourceTimestamp
        await insecure.server.publish(
            "cdpr1", dataclasses.replace(MONITORING, heartbeat=MONITORING.heartbeat + 1)
        )
        assert (await safe.read_data_value()).SourceTimestamp == safe_before
        after = await heartbeat.read_data_value()
        assert after.Value.Value == MONITORING.heartbeat + 1
        assert after.SourceTimestamp > heartbeat_before


async def test_publishing_one_robot_leaves_the_other_alone(insecure: Running) -> None:
    await insecure.server.publish("cdpr1", MONITORING)
    async with connected(insecure.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        assert await detector_node(client, idx, "cdpr2", "Heartbeat").read_value() == 0
    with pytest.raises(FlagServerError, match="unknown robot 'cdpr9'"):
        await insecure.server.publish("cdpr9", MONITORING)


async def test_sessions_and_subscriptions_are_bounded(insecure: Running) -> None:
    # max_sessions = 3, max_subscriptions = 2 for this server.
    async with contextlib.AsyncExitStack() as stack:
        clients = [
            await stack.enter_async_context(connected(insecure.config.endpoint)) for _ in range(3)
        ]
        with pytest.raises((ConnectionError, asyncio.TimeoutError, ua.UaError, OSError)):
            async with connected(insecure.config.endpoint):
                pass
        await clients[0].create_subscription(100, None)
        await clients[1].create_subscription(100, None)
        with pytest.raises(ua.uaerrors.BadTooManySubscriptions):
            await clients[2].create_subscription(100, None)


async def test_user_logins_are_refused_on_a_none_only_server(insecure: Running) -> None:
    with pytest.raises(ua.uaerrors.BadIdentityTokenRejected):
        async with connected(insecure.config.endpoint, user="op", password=OPERATOR_PASSWORD):
            pass


# --------------------------------------------------------------------------- secure


async def test_only_sign_and_encrypt_endpoints_are_offered(secure: Running) -> None:
    client = Client(secure.config.endpoint, timeout=CLIENT_TIMEOUT_S)
    endpoints = await client.connect_and_get_server_endpoints()
    offered = {(e.SecurityPolicyUri.rsplit("#", 1)[1], e.SecurityMode) for e in endpoints}
    assert offered == {
        ("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt),
        ("Aes256_Sha256_RsaPss", ua.MessageSecurityMode.SignAndEncrypt),
    }
    for endpoint in endpoints:
        tokens = {t.TokenType for t in endpoint.UserIdentityTokens}
        assert tokens == {ua.UserTokenType.UserName}


@pytest.mark.parametrize(
    "policy",
    [SecurityPolicyBasic256Sha256, SecurityPolicyAes256Sha256RsaPss],
    ids=lambda p: p.__name__,
)
async def test_trusted_operator_can_recalibrate(secure: Running, pki: Pki, policy: type) -> None:
    before = len(secure.recalibrations)
    async with connected(
        secure.config.endpoint,
        identity=pki.trusted,
        policy=policy,
        user="op",
        password=OPERATOR_PASSWORD,
    ) as client:
        # the runtime's answer comes back as the call's Result; the caller is named
        assert await call_recalibrate(client) == "deferred: stop 1 of cdpr1 is not calm"
        idx = await client.get_namespace_index(NAMESPACE_URI)
        safe = detector_node(client, idx, "cdpr1", "SafeToProceed")
        with pytest.raises((ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadNotWritable)):
            await safe.write_value(ua.Variant(True, ua.VariantType.Boolean))
    assert secure.recalibrations[before:] == ["cdpr1 by op"]


async def test_a_recalibrate_the_runtime_refuses_is_bad_invalid_state(secure: Running,
                                                                      pki: Pki) -> None:
    secure.refusing.append("no stop visited yet")
    try:
        async with connected(secure.config.endpoint, identity=pki.trusted, user="op",
                             password=OPERATOR_PASSWORD) as client:
            with pytest.raises(ua.uaerrors.BadInvalidState):
                await call_recalibrate(client)
    finally:
        secure.refusing.clear()
    assert secure.recalibrations[-1] == "cdpr1 by op"


async def test_the_recalibrate_method_declares_its_result(secure: Running, pki: Pki) -> None:
    async with connected(secure.config.endpoint, identity=pki.trusted, user="view",
                         password=VIEWER_PASSWORD) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        method = detector_node(client, idx, "cdpr1", "Recalibrate")
        outputs = await method.get_child(["0:OutputArguments"])
        (argument,) = await outputs.read_value()
        assert argument.Name == "Result"
        assert argument.DataType == ua.NodeId(ua.ObjectIds.String)


async def test_viewer_reads_but_cannot_recalibrate(secure: Running, pki: Pki) -> None:
    await secure.server.publish("cdpr1", MONITORING)
    before = len(secure.recalibrations)
    async with connected(
        secure.config.endpoint, identity=pki.trusted, user="view", password=VIEWER_PASSWORD
    ) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        assert await detector_node(client, idx, "cdpr1", "StopId").read_value() == 12
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await call_recalibrate(client)
    assert len(secure.recalibrations) == before


async def test_anonymous_is_refused(secure: Running, pki: Pki) -> None:
    with pytest.raises(ua.uaerrors.BadIdentityTokenRejected):
        async with connected(secure.config.endpoint, identity=pki.trusted):
            pass


async def test_wrong_password_and_unknown_user_are_refused(secure: Running, pki: Pki) -> None:
    for user, password in (("op", VIEWER_PASSWORD), ("admin", "")):
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            async with connected(
                secure.config.endpoint, identity=pki.trusted, user=user, password=password
            ):
                pass


async def test_untrusted_client_certificate_is_refused(secure: Running, pki: Pki) -> None:
    with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
        async with connected(
            secure.config.endpoint, identity=pki.stranger, user="op", password=OPERATOR_PASSWORD
        ):
            pass


async def test_untrusted_channel_cannot_log_in_by_hiding_its_certificate(
    secure: Running, pki: Pki
) -> None:
    """CreateSession without a client certificate skips asyncua's certificate check;
    the login must still be refused because the channel's certificate is not trusted."""
    client = Client(secure.config.endpoint, timeout=CLIENT_TIMEOUT_S)
    client.application_uri = pki.stranger.application_uri
    await client.set_security(
        SecurityPolicyBasic256Sha256,
        str(pki.stranger.certificate),
        str(pki.stranger.private_key),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )
    await client.connect_socket()
    try:
        await client.send_hello()
        await client.open_secure_channel()
        send_create_session = client.uaclient.create_session

        async def create_session_without_certificate(params):
            params.ClientCertificate = None
            return await send_create_session(params)

        client.uaclient.create_session = create_session_without_certificate
        await client.create_session()
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await client.activate_session(username="op", password=OPERATOR_PASSWORD)
    finally:
        client.disconnect_socket()


async def test_none_security_is_refused(secure: Running) -> None:
    """A None channel opens (asyncua falls back to it for GetEndpoints) but no session activates."""
    client = Client(secure.config.endpoint, timeout=CLIENT_TIMEOUT_S)
    await client.connect_socket()
    try:
        await client.send_hello()
        await client.open_secure_channel()
        with pytest.raises(ua.UaError, match="No matching endpoints"):
            await client.create_session()  # the server offers no None endpoint
        for token in (
            ua.UserNameIdentityToken(
                PolicyId="username", UserName="op", Password=OPERATOR_PASSWORD.encode()
            ),
            ua.AnonymousIdentityToken(PolicyId="anonymous"),
        ):
            params = ua.ActivateSessionParameters(LocaleIds=["en"], UserIdentityToken=token)
            with pytest.raises(
                (ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadIdentityTokenRejected)
            ):
                await client.uaclient.activate_session(params)
        read = ua.ReadParameters(
            NodesToRead=[
                ua.ReadValueId(
                    NodeId=ua.NodeId(node_id_string("cdpr1", "SafeToProceed"), 2),
                    AttributeId=ua.AttributeIds.Value,
                )
            ]
        )
        with pytest.raises(ua.UaStatusCodeError):
            await client.uaclient.read(read)
    finally:
        client.disconnect_socket()


async def test_server_certificate_was_created_owner_only_for_the_application_uri(
    secure: Running,
) -> None:
    config = secure.config
    cert = x509.load_der_x509_certificate(config.certificate.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert config.application_uri in san.get_values_for_type(x509.UniformResourceIdentifier)
    assert cert.public_key().key_size >= 2048
    assert stat.S_IMODE(os.stat(config.private_key).st_mode) == 0o600


# ------------------------------------------------------------------- secure + None read-only


async def test_insecure_read_adds_an_anonymous_read_only_none_endpoint(mixed: Running) -> None:
    await mixed.server.publish("cdpr1", MONITORING)
    async with connected(mixed.config.endpoint) as client:
        idx = await client.get_namespace_index(NAMESPACE_URI)
        assert await detector_node(client, idx, "cdpr1", "Heartbeat").read_value() == 4_000_000_000
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await call_recalibrate(client)
    assert mixed.recalibrations == []


async def test_operator_password_on_the_none_channel_is_refused(mixed: Running) -> None:
    with pytest.raises(ua.uaerrors.BadUserAccessDenied):
        async with connected(mixed.config.endpoint, user="op", password=OPERATOR_PASSWORD):
            pass


async def test_none_channel_stays_read_only_even_with_a_borrowed_certificate(
    mixed: Running, pki: Pki, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On a None channel the sender certificate is unsigned, so anyone can present a
    trusted client's (public) certificate; a right password then logs in, but the
    channel still allows nothing beyond reading."""
    borrowed = pki.trusted.certificate.read_bytes()
    client = Client(mixed.config.endpoint, timeout=CLIENT_TIMEOUT_S)
    client.application_uri = pki.trusted.application_uri
    client.security_policy.host_certificate = borrowed  # CreateSession carries it
    client.uaclient.set_security(client.security_policy)  # ... and so does the channel
    build_chunks = MessageChunk.message_to_chunks

    def chunks_with_borrowed_certificate(security_policy, body, *args, **kwargs):
        chunks = build_chunks(security_policy, body, *args, **kwargs)
        # asyncua clients send no certificate on None; other stacks may.
        if security_policy is client.security_policy and kwargs.get("message_type") == (
            ua.MessageType.SecureOpen
        ):
            chunks[0].SecurityHeader.SenderCertificate = borrowed
        return chunks

    monkeypatch.setattr(
        MessageChunk, "message_to_chunks", staticmethod(chunks_with_borrowed_certificate)
    )
    client.set_user("op")
    client.set_password(OPERATOR_PASSWORD)
    async with client:
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await call_recalibrate(client)
        assert await user_executable(client) is False  # and the session is told so
    assert mixed.recalibrations == []
    async with connected(
        mixed.config.endpoint, identity=pki.trusted, user="op", password=OPERATOR_PASSWORD
    ) as client:
        await call_recalibrate(client)
    assert mixed.recalibrations == ["cdpr1 by op"]


# --------------------------------------------------------------------------- refusals at start


async def test_existing_certificate_is_reused(pki: Pki, tmp_path: Path) -> None:
    config = secure_config(pki, certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem")
    ensure_server_certificate(config)
    first = config.certificate.read_bytes(), config.private_key.read_bytes()
    ensure_server_certificate(config)
    assert (config.certificate.read_bytes(), config.private_key.read_bytes()) == first


async def test_half_a_key_pair_is_refused(pki: Pki, tmp_path: Path) -> None:
    config = secure_config(pki, certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem")
    ensure_server_certificate(config)
    config.private_key.unlink()
    with pytest.raises(FlagServerError, match="opcua.private_key .* is missing"):
        ensure_server_certificate(config)


async def test_foreign_key_is_refused(pki: Pki, tmp_path: Path) -> None:
    config = secure_config(pki, certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem")
    ensure_server_certificate(config)
    config.private_key.write_bytes(pki.stranger.private_key.read_bytes())
    with pytest.raises(FlagServerError, match="does not belong"):
        ensure_server_certificate(config)


async def test_empty_trust_store_refuses_to_start(pki: Pki, tmp_path: Path) -> None:
    (tmp_path / "trusted").mkdir()
    config = secure_config(pki, trusted_dir=tmp_path / "trusted")
    with pytest.raises(FlagServerError, match="holds no client certificate"):
        await FlagServer(config, ["cdpr1"]).start()


async def test_no_users_refuses_to_start(pki: Pki) -> None:
    with pytest.raises(FlagServerError, match="opcua.users is empty"):
        await FlagServer(secure_config(pki, users=()), ["cdpr1"]).start()


async def test_insecure_read_with_an_empty_trust_store_refuses_every_certificate(
    pki: Pki, tmp_path: Path
) -> None:
    (tmp_path / "trusted").mkdir()
    config = secure_config(pki, trusted_dir=tmp_path / "trusted", allow_insecure_read=True)
    async with FlagServer(config, ["cdpr1"]):
        with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
            async with connected(
                config.endpoint, identity=pki.trusted, user="op", password=OPERATOR_PASSWORD
            ):
                pass
        async with connected(config.endpoint) as client:  # None, anonymous: still reads
            idx = await client.get_namespace_index(NAMESPACE_URI)
            assert await detector_node(client, idx, "cdpr1", "State").read_value() == "OFFLINE"


async def test_certificate_for_another_application_uri_is_refused(pki: Pki, tmp_path: Path) -> None:
    config = secure_config(pki, certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem")
    ensure_server_certificate(config)
    moved = secure_config(
        pki,
        certificate=tmp_path / "c.der",
        private_key=tmp_path / "k.pem",
        application_uri="urn:cdpr-gateway:other",
    )
    with pytest.raises(FlagServerError, match="is not made for"):
        ensure_server_certificate(moved)


async def test_certificate_hosts_go_into_a_new_certificate(pki: Pki, tmp_path: Path) -> None:
    config = secure_config(pki, certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem",
                           certificate_hosts=("gw.plant.test", "192.0.2.7", "2001:db8::7"))
    ensure_server_certificate(config)
    cert = x509.load_der_x509_certificate(config.certificate.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "gw.plant.test" in san.get_values_for_type(x509.DNSName)
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} >= {
        "192.0.2.7", "2001:db8::7", "127.0.0.1"}  # and the endpoint's host
    assert socket.gethostname() in san.get_values_for_type(x509.DNSName)


async def test_a_certificate_without_a_configured_host_is_refused(pki: Pki,
                                                                  tmp_path: Path) -> None:
    config = secure_config(pki, certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem")
    ensure_server_certificate(config)
    moved = secure_config(pki, certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem",
                          certificate_hosts=("gw.plant.test",))
    with pytest.raises(FlagServerError, match=r"does not name gw\.plant\.test of "
                                              r"opcua\.certificate_hosts"):
        ensure_server_certificate(moved)


async def test_operators_see_recalibrate_executable_viewers_do_not(secure: Running,
                                                                   pki: Pki) -> None:
    async with connected(secure.config.endpoint, identity=pki.trusted, user="op",
                         password=OPERATOR_PASSWORD) as client:
        assert await user_executable(client) is True
    async with connected(secure.config.endpoint, identity=pki.trusted, user="view",
                         password=VIEWER_PASSWORD) as client:
        assert await user_executable(client) is False


async def test_a_taken_port_is_a_clear_error(insecure: Running) -> None:
    with pytest.raises(FlagServerError, match="cannot listen"):
        await FlagServer(insecure.config, ["cdpr1"]).start()


async def test_public_surface() -> None:
    import gateway.opcua.pki as pki_module
    import gateway.opcua.security as security_module
    import gateway.status as status_module

    for module in (opcua_server_module, security_module, pki_module, status_module):
        for name in module.__all__:
            assert hasattr(module, name), f"{module.__name__}.{name}"
