"""OPC-UA lock-down of the flag server, with the production config (config/gateway.toml).

What an attacker on the plant network could try, each against the real
asyncua server over loopback TCP: no security, deprecated policies, Sign
without Encrypt, untrusted or expired client certificates, anonymous
logins, a viewer calling Recalibrate, anyone writing a flag or changing the
address space. ``tests/gateway/opcua/test_server.py`` covers the server's
own unit behaviour; this file checks the shipped configuration end to end.
"""

from __future__ import annotations

import logging
import math

import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import (
    SecurityPolicyAes256Sha256RsaPss,
    SecurityPolicyBasic128Rsa15,
    SecurityPolicyBasic256,
    SecurityPolicyBasic256Sha256,
)

from gateway.config import ConfigError, load_config
from gateway.opcua.server import VARIABLES
from gateway.status import DetectorState, RobotStatus
from tools.opcua_pki import (
    CLIENT_TIMEOUT_S,
    OPERATOR_PASSWORD,
    VIEWER_PASSWORD,
    Production,
    connected,
    detector_node,
    namespace,
)

pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(60)]

SAFE = RobotStatus(anomaly=False, safe_to_proceed=True, relative_distance=0.5,
                   state=DetectorState.MONITORING, heartbeat=41, stop_id=2,
                   motor_contribution=(0.25, 0.25, 0.25, 0.25))
UNSAFE = RobotStatus(anomaly=True, safe_to_proceed=False, relative_distance=1.5,
                     state=DetectorState.MONITORING, heartbeat=42, stop_id=2,
                     motor_contribution=(0.7, 0.1, 0.1, 0.1))
REFUSED = (ua.UaError, ConnectionError, TimeoutError, OSError)


async def test_the_production_file_offers_only_sign_and_encrypt_with_user_names(
        production: Production) -> None:
    client = Client(production.endpoint, timeout=CLIENT_TIMEOUT_S)
    endpoints = await client.connect_and_get_server_endpoints()
    offered = {(e.SecurityPolicyUri.rsplit("#", 1)[1], e.SecurityMode) for e in endpoints}
    assert offered == {("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt),
                       ("Aes256_Sha256_RsaPss", ua.MessageSecurityMode.SignAndEncrypt)}
    assert {t.TokenType for e in endpoints for t in e.UserIdentityTokens} == {
        ua.UserTokenType.UserName}


async def test_no_security_gets_no_session(production: Production) -> None:
    with pytest.raises(REFUSED):
        async with connected(production.endpoint):
            pass
    with pytest.raises(REFUSED):
        async with connected(production.endpoint, user="shift-lead",
                             password=OPERATOR_PASSWORD):
            pass


async def _login_ignoring_the_endpoint_list(production: Production, policy: type,
                                            mode: ua.MessageSecurityMode) -> None:
    """Open a channel with ``policy``/``mode`` and log in as the operator, skipping the
    client-side check against GetEndpoints (an attacker's client would): only the
    server can refuse. Raises whatever the server's refusal looks like to a client."""
    client = Client(production.endpoint, timeout=1.5)
    client.application_uri = production.trusted.application_uri
    await client.set_security(policy, str(production.trusted.certificate),
                              str(production.trusted.private_key),
                              server_certificate=str(production.config.opcua.certificate),
                              mode=mode)
    await client.connect_socket()
    try:
        await client.send_hello()
        await client.open_secure_channel()
        await client.create_session()
        await client.activate_session(username="shift-lead", password=OPERATOR_PASSWORD)
        idx = await namespace(client)
        await detector_node(client, idx).call_method(ua.QualifiedName("Recalibrate", idx))
    finally:
        client.disconnect_socket()


async def test_the_raw_login_path_works_with_the_configured_policy(
        production: Production) -> None:
    """Control for the refusals below: the same path succeeds when the policy is allowed."""
    await _login_ignoring_the_endpoint_list(production, SecurityPolicyBasic256Sha256,
                                            ua.MessageSecurityMode.SignAndEncrypt)
    assert production.recalibrations == ["cdpr1"]
    production.recalibrations.clear()


@pytest.mark.parametrize("policy,mode,refusal", [
    (SecurityPolicyBasic128Rsa15, ua.MessageSecurityMode.SignAndEncrypt,
     ua.uaerrors.BadSecurityPolicyRejected),
    (SecurityPolicyBasic256, ua.MessageSecurityMode.SignAndEncrypt,
     ua.uaerrors.BadSecurityPolicyRejected),
    (SecurityPolicyBasic256Sha256, ua.MessageSecurityMode.Sign,
     ua.uaerrors.BadSecurityModeRejected),
    (SecurityPolicyAes256Sha256RsaPss, ua.MessageSecurityMode.Sign,
     ua.uaerrors.BadSecurityModeRejected),
], ids=["Basic128Rsa15", "Basic256", "Basic256Sha256-Sign", "Aes256Sha256RsaPss-Sign"])
async def test_deprecated_policies_and_sign_only_are_refused_by_the_server(
        production: Production, policy: type, mode: ua.MessageSecurityMode, refusal: type,
        caplog: pytest.LogCaptureFixture) -> None:
    """Refused with an ERR carrying the status code (not left waiting: the client gives
    up after 1.5 s), one server log line and no traceback."""
    caplog.set_level(logging.WARNING)
    with pytest.raises(refusal):
        await _login_ignoring_the_endpoint_list(production, policy, mode)
    assert production.recalibrations == []
    server = [r.getMessage() for r in caplog.records
              if r.name.startswith(("gateway", "asyncua.server"))]
    assert len(server) == 1 and "OPC-UA: secure channel from" in server[0], server
    assert all(r.exc_info is None for r in caplog.records)


@pytest.mark.parametrize("policy", [SecurityPolicyBasic128Rsa15, SecurityPolicyBasic256],
                         ids=["Basic128Rsa15", "Basic256"])
async def test_a_stock_client_finds_no_deprecated_endpoint(production: Production,
                                                           policy: type) -> None:
    with pytest.raises(ua.UaError, match="No matching endpoints"):
        async with connected(production.endpoint, identity=production.trusted, policy=policy,
                             user="shift-lead", password=OPERATOR_PASSWORD):
            pass


@pytest.mark.parametrize("policies", [["Basic256"], ["Basic128Rsa15"],
                                      ["Basic256Sha256", "None"]])
async def test_the_config_refuses_deprecated_and_none_policies(tmp_path, policies) -> None:
    path = tmp_path / "gateway.toml"
    path.write_text(f"[opcua]\nsecurity_policies = {policies!r}\n".replace("'", '"'))
    with pytest.raises(ConfigError, match=r"opcua\.security_policies"):
        load_config(path)


async def test_an_expired_client_certificate_is_refused_even_when_trusted(
        production: Production) -> None:
    with pytest.raises(ua.uaerrors.BadCertificateTimeInvalid):
        async with connected(production.endpoint, identity=production.expired,
                             user="shift-lead", password=OPERATOR_PASSWORD):
            pass
    assert production.recalibrations == []


async def test_an_untrusted_client_certificate_is_refused(production: Production) -> None:
    with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
        async with connected(production.endpoint, identity=production.stranger,
                             user="shift-lead", password=OPERATOR_PASSWORD):
            pass


async def test_anonymous_is_refused_on_a_trusted_secure_channel(production: Production) -> None:
    with pytest.raises(ua.uaerrors.BadIdentityTokenRejected):
        async with connected(production.endpoint, identity=production.trusted):
            pass


async def test_a_viewer_reads_but_cannot_recalibrate(production: Production) -> None:
    await production.server.publish("cdpr1", SAFE)
    async with connected(production.endpoint, identity=production.trusted, user="hmi",
                         password=VIEWER_PASSWORD) as client:
        idx = await namespace(client)
        assert await detector_node(client, idx, "StopId").read_value() == 2
        method = ua.QualifiedName("Recalibrate", idx)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await detector_node(client, idx).call_method(method)
    assert production.recalibrations == []


def _forged(name: str, value):
    """A value of the variable's own type that differs from UNSAFE's (the strongest lie)."""
    field, vtype, length = VARIABLES[name]
    forged = {"Anomaly": False, "SafeToProceed": True, "RelativeDistance": 0.0,
              "State": "MONITORING", "ModelUpdates": 0, "Heartbeat": 7, "SamplesProcessed": 9,
              "SamplesLost": 0, "StopId": 3, "MotorContribution": [0.0, 0.0, 0.0, 1.0]}[name]
    return ua.DataValue(ua.Variant(forged, vtype))


@pytest.mark.parametrize("user,password", [("hmi", VIEWER_PASSWORD),
                                           ("shift-lead", OPERATOR_PASSWORD)])
async def test_nobody_can_write_a_flag_or_change_the_address_space(
        production: Production, user: str, password: str) -> None:
    await production.server.publish("cdpr1", UNSAFE)
    async with connected(production.endpoint, identity=production.trusted, user=user,
                         password=password) as client:
        idx = await namespace(client)
        for name in VARIABLES:
            node = detector_node(client, idx, name)
            before = await node.read_value()
            with pytest.raises((ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadNotWritable)):
                await node.write_attribute(ua.AttributeIds.Value, _forged(name, before))
            for attribute in (ua.AttributeIds.AccessLevel, ua.AttributeIds.UserAccessLevel):
                with pytest.raises((ua.uaerrors.BadUserAccessDenied,
                                    ua.uaerrors.BadNotWritable)):
                    await node.write_attribute(attribute, ua.DataValue(
                        ua.Variant(ua.AccessLevel.CurrentWrite.mask, ua.VariantType.Byte)))
            after = await node.read_value()
            if isinstance(before, float) and math.isnan(before):
                assert math.isnan(after), name
            else:
                assert after == before, name
        assert await detector_node(client, idx, "SafeToProceed").read_value() is False
        detector = detector_node(client, idx)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await detector.add_variable(ua.NodeId("CDPR.cdpr1.Detector.Forged", idx),
                                        ua.QualifiedName("Forged", idx), True)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await detector_node(client, idx, "SafeToProceed").delete()
    assert production.recalibrations == []
