"""Helpers of the OPC-UA lock-down tests: the production config on loopback, client PKI.

The server is built from ``config/gateway.toml`` itself: the file is copied
into a temporary folder with its relative ``pki/`` layout, only the endpoint
is moved to a loopback address of these tests (127.0.0.130..134), the state
directory into the temporary folder, and two users are appended; everything
else (policies, limits, certificate paths,
``allow_insecure_read = false``) is the shipped default.
"""

from __future__ import annotations

import contextlib
import datetime
import re
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto import cert_gen
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID

from gateway.config import GatewayConfig
from gateway.opcua.passwords import hash_password
from gateway.opcua.server import NAMESPACE_URI, FlagServer, node_id_string
from tools import REPO, addresses

PRODUCTION_CONFIG = REPO / "config" / "gateway.toml"
OPERATOR_PASSWORD = "shift-lead-secret"
VIEWER_PASSWORD = "hmi-secret"
CLIENT_TIMEOUT_S = 5.0
_ADDRESSES = addresses.cycle(130, 134)


def next_address() -> str:
    """A loopback address of the lock-down tests (127.0.0.130..134), round robin."""
    return next(_ADDRESSES)


@dataclass(frozen=True)
class ClientIdentity:
    application_uri: str
    certificate: Path
    private_key: Path


def make_client_identity(folder: Path, name: str, *, expired: bool = False) -> ClientIdentity:
    """A client certificate as an HMI would have; ``expired``: valid last year only."""
    uri = f"urn:cdpr-gateway-security-tests:{name}"
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key, name, {}, [x509.UniformResourceIdentifier(uri), x509.DNSName("localhost")],
        extended=[ExtendedKeyUsageOID.CLIENT_AUTH])
    if expired:
        # Same subject and extensions, validity moved into the past.
        now = datetime.datetime.now(datetime.UTC)
        builder = (x509.CertificateBuilder().subject_name(cert.subject)
                   .issuer_name(cert.issuer).public_key(key.public_key())
                   .serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(days=400))
                   .not_valid_after(now - datetime.timedelta(days=35)))
        for extension in cert.extensions:
            builder = builder.add_extension(extension.value, extension.critical)
        cert = builder.sign(key, hashes.SHA256())
    cert_path, key_path = folder / f"{name}.der", folder / f"{name}.pem"
    cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    key_path.write_bytes(cert_gen.dump_private_key_as_pem(key))
    return ClientIdentity(uri, cert_path, key_path)


@dataclass(frozen=True)
class Production:
    """A running flag server made from config/gateway.toml."""

    server: FlagServer
    config: GatewayConfig
    endpoint: str
    ip: str
    port: int
    trusted: ClientIdentity  # in the trust store
    expired: ClientIdentity  # in the trust store, but out of date
    stranger: ClientIdentity  # not in the trust store
    recalibrations: list[str]


def production_config_file(folder: Path, ip: str, port: int) -> Path:
    """config/gateway.toml, moved to ``ip:port`` on loopback, with a viewer and an operator."""
    text = PRODUCTION_CONFIG.read_text(encoding="utf-8")
    text, n = re.subn(r'^endpoint = ".*"$', f'endpoint = "opc.tcp://{ip}:{port}/cdpr-gateway"',
                      text, flags=re.M)
    assert n == 1, "config/gateway.toml has no single [opcua] endpoint line any more"
    # The state directory (models, the server's key pair) moves into the folder.
    text = text.replace('"/var/lib/cdpr-gateway/', '"state/')
    text += f"""
[[opcua.users]]
name = "hmi"
role = "viewer"
password_hash = "{hash_password(VIEWER_PASSWORD)}"

[[opcua.users]]
name = "shift-lead"
role = "operator"
password_hash = "{hash_password(OPERATOR_PASSWORD)}"
"""
    path = folder / "gateway.toml"
    path.write_text(text, encoding="utf-8")
    return path


@contextlib.asynccontextmanager
async def connected(url: str, *, identity: ClientIdentity | None = None,
                    policy: type = SecurityPolicyBasic256Sha256,
                    mode: ua.MessageSecurityMode = ua.MessageSecurityMode.SignAndEncrypt,
                    user: str | None = None, password: str | None = None,
                    ) -> AsyncIterator[Client]:
    client = Client(url, timeout=CLIENT_TIMEOUT_S)
    if identity is not None:
        client.application_uri = identity.application_uri
        await client.set_security(policy, str(identity.certificate), str(identity.private_key),
                                  mode=mode)
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    async with client:
        yield client


def detector_node(client: Client, idx: int, name: str = "", robot: str = "cdpr1"):
    return client.get_node(ua.NodeId(node_id_string(robot, name), idx))


async def namespace(client: Client) -> int:
    return await client.get_namespace_index(NAMESPACE_URI)
